//! The checks of a manifest that need a whole object, so the fragment id is known for every
//! message: the top-level fields, then each fragment and its fracture lines, in the order a
//! client reads them (which fixes which fault is reported first).

use super::visitors::{
    quote, FragmentsField, KeyNotes, Leaf, LinesField, PointProblem, RawFragment, RawLine,
    RawPoints, RawTop,
};
use super::{
    check_id, check_mesh_name, check_volume_name, FractureLineSpec, FragmentSpec, Manifest,
    CASE_FORMAT, CASE_UNITS, MAX_NAME_CHARS,
};
use crate::error::CaseError;
use crate::json::json_kind;
use crate::limits::{MAX_COORDINATE_MM, MIN_LINE_POINTS};
use boneset_engine::{Params, Role};
use serde_json::{Map, Value};
use std::collections::HashMap;

/// The keys a manifest's top level may have.
const TOP_KEYS: &[&str] = &[
    "format",
    "units",
    "case_id",
    "name",
    "fragments",
    "parameters",
    "study",
    "volume",
];
/// The keys a fragment object may have.
const FRAGMENT_KEYS: &[&str] = &["id", "mesh", "label", "role", "fracture_lines"];
/// The keys a fracture line object may have.
const LINE_KEYS: &[&str] = &["points", "closed"];

/// The checks that need a whole object (so the fragment id is known for every message).
pub(super) fn validate(raw: RawTop) -> Result<Manifest, CaseError> {
    check_keys(raw.keys, String::new(), None, TOP_KEYS)?;
    let format = format_tag(raw.format)?;
    let units = units_tag(raw.units)?;
    let case_id = case_id(raw.case_id)?;
    let name = case_name(raw.name)?;
    let volume = volume_name(raw.volume)?;
    let fragments = fragments(raw.fragments, volume.is_some())?;
    let parameters = parameters(raw.parameters)?;
    let study = raw.study.map(crate::study::parse_study).transpose()?;
    Ok(Manifest {
        format,
        units,
        case_id,
        name,
        volume,
        fragments,
        parameters,
        study,
    })
}

/// An object's duplicate key, then its unknown key, refused at `path`: the same two faults,
/// in the same order, at every level of the manifest.
fn check_keys(
    keys: KeyNotes,
    path: String,
    fragment: Option<String>,
    expected: &'static [&'static str],
) -> Result<(), CaseError> {
    if let Some(key) = keys.duplicate {
        return Err(CaseError::BadManifest {
            path,
            message: format!("the key `{key}` appears twice"),
        });
    }
    if let Some(key) = keys.unknown {
        return Err(CaseError::UnknownKey {
            path,
            fragment,
            key,
            expected,
        });
    }
    Ok(())
}

/// A top-level field every manifest must have.
fn missing(key: &'static str) -> CaseError {
    CaseError::MissingField {
        path: String::new(),
        fragment: None,
        key,
    }
}

/// The `format` tag, which must be this reader's.
fn format_tag(format: Option<Leaf>) -> Result<String, CaseError> {
    match format {
        None => Err(missing("format")),
        Some(Leaf::Str(s)) if s == CASE_FORMAT => Ok(s),
        Some(other) => Err(CaseError::BadFormat {
            found: other.describe(),
        }),
    }
}

/// The `units`, which must be mm.
fn units_tag(units: Option<Leaf>) -> Result<String, CaseError> {
    match units {
        None => Err(missing("units")),
        Some(Leaf::Str(s)) if s == CASE_UNITS => Ok(s),
        Some(other) => Err(CaseError::BadUnits {
            found: other.describe(),
        }),
    }
}

/// The optional client-chosen `case_id`, under the rules of fragment ids.
fn case_id(case_id: Option<Leaf>) -> Result<Option<String>, CaseError> {
    match case_id {
        None => Ok(None),
        Some(Leaf::Str(s)) => {
            check_id(&s).map_err(|reason| CaseError::BadId {
                path: "case_id".into(),
                found: quote(&s),
                reason,
            })?;
            Ok(Some(s))
        }
        Some(other) => Err(CaseError::BadValue {
            path: "case_id".into(),
            fragment: None,
            expected: "a string".into(),
            found: other.describe(),
        }),
    }
}

/// The optional free-text `name`; a refused one is described by its length, never quoted
/// (it may hold patient data).
fn case_name(name: Option<Leaf>) -> Result<Option<String>, CaseError> {
    match name {
        None => Ok(None),
        Some(Leaf::Str(s))
            if s.chars().count() <= MAX_NAME_CHARS && !s.chars().any(char::is_control) =>
        {
            Ok(Some(s))
        }
        Some(other) => Err(CaseError::BadValue {
            path: "name".into(),
            fragment: None,
            expected: format!(
                "a string of at most {MAX_NAME_CHARS} characters without control characters"
            ),
            found: match other {
                Leaf::Str(s) => format!("a string of {} characters", s.chars().count()),
                o => o.describe(),
            },
        }),
    }
}

/// The optional `volume` file name, which makes the case's fragments the volume's labels.
fn volume_name(volume: Option<Leaf>) -> Result<Option<String>, CaseError> {
    match volume {
        None => Ok(None),
        Some(Leaf::Str(s)) => {
            check_volume_name(&s).map_err(|reason| CaseError::BadVolumeName {
                path: "volume".into(),
                found: quote(&s),
                reason,
            })?;
            Ok(Some(s))
        }
        Some(other) => Err(CaseError::BadVolumeName {
            path: "volume".into(),
            found: other.describe(),
            reason: "is not a string; give the volume's file name".into(),
        }),
    }
}

/// The fragments, each checked against those before it (ids, mesh names, labels).
fn fragments(raw: Option<FragmentsField>, volume: bool) -> Result<Vec<FragmentSpec>, CaseError> {
    let raw_fragments = match raw {
        // A volume alone: every label is a fragment.
        None if volume => Vec::new(),
        None => return Err(missing("fragments")),
        Some(Err(found)) => {
            return Err(CaseError::BadValue {
                path: "fragments".into(),
                fragment: None,
                expected: "an array of fragment objects".into(),
                found: found.into(),
            })
        }
        Some(Ok(v)) if v.is_empty() => return Err(CaseError::NoFragments),
        Some(Ok(v)) => v,
    };
    let mut fragments = Vec::with_capacity(raw_fragments.len());
    let mut ids: HashMap<String, usize> = HashMap::new();
    let mut meshes: HashMap<String, String> = HashMap::new();
    let mut labels: HashMap<u16, String> = HashMap::new();
    for (i, rf) in raw_fragments.into_iter().enumerate() {
        let seen = Seen {
            ids: &mut ids,
            meshes: &mut meshes,
            labels: &mut labels,
        };
        fragments.push(validate_fragment(i, rf, volume, seen)?);
    }
    Ok(fragments)
}

/// The optional `parameters`, checked now against the engine's parameters so that a bad
/// override is refused at upload rather than when the job runs.
fn parameters(parameters: Option<Value>) -> Result<Option<Map<String, Value>>, CaseError> {
    match parameters {
        None => Ok(None),
        Some(Value::Object(m)) => {
            let v = Value::Object(m);
            Params::default()
                .with_overrides(&v)
                .map_err(|message| CaseError::BadParameters { message })?;
            match v {
                Value::Object(m) => Ok(Some(m)),
                _ => Ok(None),
            }
        }
        Some(other) => Err(CaseError::BadParameters {
            message: format!(
                "must be a JSON object of parameter overrides, found {}",
                json_kind(&other)
            ),
        }),
    }
}

/// What earlier fragments used: ids (to their index), mesh names (lower case) and labels (to
/// their fragment).
struct Seen<'a> {
    ids: &'a mut HashMap<String, usize>,
    meshes: &'a mut HashMap<String, String>,
    labels: &'a mut HashMap<u16, String>,
}

/// One fragment: of a mesh case (`id`, `mesh`), or of a volume case (`label`, optional
/// `id`, no `mesh`).
fn validate_fragment(
    i: usize,
    rf: Result<RawFragment, &'static str>,
    volume: bool,
    seen: Seen<'_>,
) -> Result<FragmentSpec, CaseError> {
    let here = format!("fragments[{i}]");
    let rf = rf.map_err(|found| CaseError::BadValue {
        path: here.clone(),
        fragment: None,
        expected: "a fragment object".into(),
        found: found.into(),
    })?;
    // The id as far as it is usable, so every later message can name the fragment.
    let known = match &rf.id {
        Some(Leaf::Str(s)) if check_id(s).is_ok() => Some(s.clone()),
        _ => None,
    };
    check_keys(rf.keys, here.clone(), known, FRAGMENT_KEYS)?;
    let id = fragment_id(&here, rf.id, volume)?;
    if let Some(&first) = seen.ids.get(&id) {
        return Err(CaseError::DuplicateId {
            path: format!("{here}.id"),
            id,
            first,
        });
    }
    if !id.is_empty() {
        seen.ids.insert(id.clone(), i);
    }
    let fragment = (!id.is_empty()).then(|| id.clone());
    let label = fragment_label(&here, rf.label, volume, &fragment)?;
    if let Some(l) = label {
        claim_label(&here, i, l, &id, seen.labels)?;
    }
    let mesh = fragment_mesh(&here, rf.mesh, volume, &fragment)?;
    if let Some(mesh) = &mesh {
        claim_mesh(&here, mesh, &id, &fragment, seen.meshes)?;
    }
    let role = fragment_role(&here, rf.role, &fragment)?;
    let fracture_lines = fracture_lines(&here, rf.lines, volume, &id, &fragment)?;
    Ok(FragmentSpec {
        id,
        mesh,
        label,
        role,
        fracture_lines,
    })
}

/// A fragment's `id`; empty for a volume fragment without one, which case assembly names
/// from the volume.
fn fragment_id(here: &str, id: Option<Leaf>, volume: bool) -> Result<String, CaseError> {
    match id {
        // Named from the volume at assembly.
        None if volume => Ok(String::new()),
        None => Err(CaseError::MissingField {
            path: here.to_string(),
            fragment: None,
            key: "id",
        }),
        Some(Leaf::Str(s)) => {
            check_id(&s).map_err(|reason| CaseError::BadId {
                path: format!("{here}.id"),
                found: quote(&s),
                reason,
            })?;
            Ok(s)
        }
        Some(other) => Err(CaseError::BadId {
            path: format!("{here}.id"),
            found: other.describe(),
            reason: "it is not a string".into(),
        }),
    }
}

/// A fragment's `label`: required in a volume case (its voxel value), refused in a case of
/// meshes.
fn fragment_label(
    here: &str,
    label: Option<Leaf>,
    volume: bool,
    fragment: &Option<String>,
) -> Result<Option<u16>, CaseError> {
    match (volume, label) {
        (false, None) => Ok(None),
        (false, Some(_)) => Err(CaseError::BadValue {
            path: format!("{here}.label"),
            fragment: fragment.clone(),
            expected: "no `label` in a case of meshes (a label names a voxel value of the case's `volume`)".into(),
            found: "a `label`".into(),
        }),
        (true, None) => Err(CaseError::MissingField {
            path: here.to_string(),
            fragment: fragment.clone(),
            key: "label",
        }),
        (true, Some(Leaf::Num(n)))
            if n.fract() == 0.0 && (1.0..=f64::from(crate::volume::MAX_LABEL_VALUE)).contains(&n) =>
        {
            Ok(Some(n as u16))
        }
        (true, Some(other)) => Err(CaseError::BadValue {
            path: format!("{here}.label"),
            fragment: fragment.clone(),
            expected: format!(
                "a whole number 1 to {} (the fragment's voxel value in the volume; 0 is the background)",
                crate::volume::MAX_LABEL_VALUE
            ),
            found: other.describe(),
        }),
    }
}

/// Records fragment `i`'s label, refusing one an earlier fragment has: two fragments cannot
/// be the same voxels.
fn claim_label(
    here: &str,
    i: usize,
    label: u16,
    id: &str,
    labels: &mut HashMap<u16, String>,
) -> Result<(), CaseError> {
    if let Some(other) = labels.get(&label) {
        return Err(CaseError::DuplicateLabel {
            path: format!("{here}.label"),
            fragment: if id.is_empty() {
                format!("label-{label}")
            } else {
                id.to_string()
            },
            label,
            other: other.clone(),
        });
    }
    labels.insert(
        label,
        if id.is_empty() {
            format!("fragments[{i}]")
        } else {
            id.to_string()
        },
    );
    Ok(())
}

/// A fragment's `mesh` file name: required in a case of meshes, refused in a volume case.
fn fragment_mesh(
    here: &str,
    mesh: Option<Leaf>,
    volume: bool,
    fragment: &Option<String>,
) -> Result<Option<String>, CaseError> {
    match mesh {
        None if volume => Ok(None),
        Some(_) if volume => Err(CaseError::BadValue {
            path: format!("{here}.mesh"),
            fragment: fragment.clone(),
            expected:
                "no `mesh` in a volume case (its fragments are the volume's labels: give `label`)"
                    .into(),
            found: "a `mesh`".into(),
        }),
        None => Err(CaseError::MissingField {
            path: here.to_string(),
            fragment: fragment.clone(),
            key: "mesh",
        }),
        Some(Leaf::Str(s)) => Ok(Some(s)),
        Some(other) => Err(CaseError::BadMeshName {
            path: format!("{here}.mesh"),
            fragment: fragment.clone(),
            found: other.describe(),
            reason: "is not a string; give the mesh's file name".into(),
        }),
    }
}

/// Checks a fragment's mesh name and records it, refusing one an earlier fragment uses
/// (compared case-insensitively, as file systems may).
fn claim_mesh(
    here: &str,
    mesh: &str,
    id: &str,
    fragment: &Option<String>,
    meshes: &mut HashMap<String, String>,
) -> Result<(), CaseError> {
    check_mesh_name(mesh).map_err(|reason| CaseError::BadMeshName {
        path: format!("{here}.mesh"),
        fragment: fragment.clone(),
        found: quote(mesh),
        reason,
    })?;
    if let Some(other) = meshes.get(&mesh.to_lowercase()) {
        return Err(CaseError::DuplicateMesh {
            path: format!("{here}.mesh"),
            fragment: id.to_string(),
            mesh: mesh.to_string(),
            other: other.clone(),
        });
    }
    meshes.insert(mesh.to_lowercase(), id.to_string());
    Ok(())
}

/// A fragment's optional anatomical `role`.
fn fragment_role(
    here: &str,
    role: Option<Leaf>,
    fragment: &Option<String>,
) -> Result<Option<Role>, CaseError> {
    match role {
        None => Ok(None),
        Some(Leaf::Str(s)) if s == "shaft" => Ok(Some(Role::Shaft)),
        Some(Leaf::Str(s)) if s == "head" => Ok(Some(Role::Head)),
        Some(Leaf::Str(s)) if s == "other" => Ok(Some(Role::Other)),
        Some(Leaf::Str(s)) if s == "greater_tuberosity" => Ok(Some(Role::GreaterTuberosity)),
        Some(Leaf::Str(s)) if s == "lesser_tuberosity" => Ok(Some(Role::LesserTuberosity)),
        Some(other) => Err(CaseError::BadValue {
            path: format!("{here}.role"),
            fragment: fragment.clone(),
            expected:
                "one of \"shaft\", \"head\", \"greater_tuberosity\", \"lesser_tuberosity\", \"other\" (or no `role` to let the engine infer it)"
                    .into(),
            found: other.describe(),
        }),
    }
}

/// A fragment's annotated fracture lines; none when the engine is to find them. An empty
/// list is refused in a case of meshes: leaving `fracture_lines` out is how a case asks the
/// engine to find them.
fn fracture_lines(
    here: &str,
    lines: Option<LinesField>,
    volume: bool,
    id: &str,
    fragment: &Option<String>,
) -> Result<Vec<FractureLineSpec>, CaseError> {
    let lines_path = format!("{here}.fracture_lines");
    let raw_lines = match lines {
        // No annotation: the engine finds the fragment's fracture lines on its mesh.
        None => Vec::new(),
        Some(Err(found)) => {
            return Err(CaseError::BadValue {
                path: lines_path,
                fragment: fragment.clone(),
                expected: "an array of fracture line objects".into(),
                found: found.into(),
            })
        }
        Some(Ok(v)) if v.is_empty() && !volume => {
            return Err(CaseError::NoFractureLines {
                path: lines_path,
                fragment: id.to_string(),
            })
        }
        Some(Ok(v)) => v,
    };
    let mut fracture_lines = Vec::with_capacity(raw_lines.len());
    for (j, rl) in raw_lines.into_iter().enumerate() {
        let here = format!("{lines_path}[{j}]");
        fracture_lines.push(fracture_line(&here, rl, id, fragment)?);
    }
    Ok(fracture_lines)
}

/// One fracture line: its keys, its points (each valid, enough of them) and `closed`.
fn fracture_line(
    here: &str,
    rl: Result<RawLine, &'static str>,
    id: &str,
    fragment: &Option<String>,
) -> Result<FractureLineSpec, CaseError> {
    let rl = rl.map_err(|found| CaseError::BadValue {
        path: here.to_string(),
        fragment: fragment.clone(),
        expected: "a fracture line object {\"points\": [...], \"closed\": true}".into(),
        found: found.into(),
    })?;
    check_keys(rl.keys, here.to_string(), fragment.clone(), LINE_KEYS)?;
    let points = line_points(here, rl.points, fragment)?;
    if let Some((k, problem)) = points.first_bad {
        let path = format!("{here}.points[{k}]");
        return Err(point_error(path, fragment.clone(), problem));
    }
    if points.count < MIN_LINE_POINTS {
        return Err(CaseError::TooFewPoints {
            path: format!("{here}.points"),
            fragment: id.to_string(),
            count: points.count,
            min: MIN_LINE_POINTS,
        });
    }
    let closed = match rl.closed {
        None => true,
        Some(Leaf::Bool(b)) => b,
        Some(other) => {
            return Err(CaseError::BadValue {
                path: format!("{here}.closed"),
                fragment: fragment.clone(),
                expected: "`true` or `false`".into(),
                found: other.describe(),
            })
        }
    };
    Ok(FractureLineSpec {
        points: points.points,
        closed,
    })
}

/// A line's required `points`, as parsed (their faults are judged by the caller).
fn line_points(
    here: &str,
    points: Option<Result<RawPoints, &'static str>>,
    fragment: &Option<String>,
) -> Result<RawPoints, CaseError> {
    match points {
        None => Err(CaseError::MissingField {
            path: here.to_string(),
            fragment: fragment.clone(),
            key: "points",
        }),
        Some(Err(found)) => Err(CaseError::BadValue {
            path: format!("{here}.points"),
            fragment: fragment.clone(),
            expected: "an array of points [x, y, z]".into(),
            found: found.into(),
        }),
        Some(Ok(p)) => Ok(p),
    }
}

/// The error for a line's first bad point, at `path`.
fn point_error(path: String, fragment: Option<String>, problem: PointProblem) -> CaseError {
    match problem {
        PointProblem::NotArray(found) => CaseError::BadPoint {
            path,
            fragment,
            reason: format!("found {found}"),
        },
        PointProblem::Arity(n) => CaseError::BadPoint {
            path,
            fragment,
            reason: format!("found {n} numbers"),
        },
        PointProblem::NotNumber(a, found) => CaseError::BadPoint {
            path,
            fragment,
            reason: format!("element {a} is {found}"),
        },
        PointProblem::NonFinite(a, v) => CaseError::NonFinite {
            path,
            fragment,
            reason: format!("element {a} is {v}, beyond ±{} mm", MAX_COORDINATE_MM),
        },
    }
}
