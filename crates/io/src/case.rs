//! Assembling a validated [`boneset_engine::Case`] from a manifest and its meshes, from memory
//! (the HTTP upload) or from a case directory (the command line), and writing case directories.

use crate::bounded::{read_bounded, ReadError};
use crate::error::{limit_detail, CaseError};
use crate::limits::{LimitName, Limits};
use crate::manifest::{parse_manifest, write_manifest, Manifest, MANIFEST_FILE};
use crate::mesh::read_mesh;
use crate::study::StudyContext;
use crate::volume::{label_meshes, read_volume, LabelVolume, VolumeError, VolumeErrorKind};
use crate::volume::{VolumeFormat, WorldFrame};
use boneset_engine::{Case, CoordinateFrame, FractureLineInput, Fragment, FrameSource, Mesh, Role};
use nalgebra::Point3;
use rayon::prelude::*;
use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// How far (mm) a fracture line point may lie outside its mesh's bounding box. Generous: it
/// only has to catch lines given in another frame or other units, not annotation noise.
pub const LINE_TOLERANCE_MM: f64 = 10.0;

/// A case ready for the engine, with what the manifest said.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadedCase {
    /// The engine's input.
    pub case: Case,
    /// The manifest's `parameters` overrides (an empty object when absent), for
    /// [`boneset_engine::Params::with_overrides`]; already checked to apply cleanly.
    pub parameters: serde_json::Value,
    /// The parsed manifest. For a volume case its fragments are the ones assembled: named
    /// (from the volume's segment names, else `label-<value>`), and every label of the
    /// volume listed when case.json lists none.
    pub manifest: Manifest,
    /// What the volume was, for a volume case.
    pub volume: Option<VolumeSummary>,
}

impl LoadedCase {
    /// The frame of the case's coordinates, for the result document: a volume case's world
    /// frame (its axes and file), or the uploaded meshes' own coordinates; with the Frame of
    /// Reference UID of the manifest's `study` when given.
    pub fn frame(&self) -> CoordinateFrame {
        let frame_of_reference_uid = self
            .manifest
            .study
            .as_ref()
            .and_then(|s| s.frame_of_reference_uid.clone());
        match &self.volume {
            Some(v) => CoordinateFrame {
                source: FrameSource::Volume,
                axes: v.frame.as_str().to_string(),
                units: "mm".into(),
                frame_of_reference_uid,
                volume: Some(v.file.clone()),
            },
            None => CoordinateFrame {
                source: FrameSource::Meshes,
                axes: WorldFrame::Unspecified.as_str().to_string(),
                units: "mm".into(),
                frame_of_reference_uid,
                volume: None,
            },
        }
    }
}

/// The labelled volume a case was made from.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeSummary {
    /// Its file name.
    pub file: String,
    /// Its format.
    pub format: VolumeFormat,
    /// The world frame the fragment meshes (and so the reconstruction) are in.
    pub frame: WorldFrame,
    /// Voxels along i, j, k.
    pub dims: [usize; 3],
    /// Voxel spacing along i, j, k, mm.
    pub spacing: [f64; 3],
}

/// Build a case from the bytes of `case.json` and its meshes (file name -> bytes), as uploaded.
///
/// Besides every manifest and mesh check, it rejects a fragment whose mesh was not supplied
/// (`missing_mesh`), a supplied mesh no fragment names (`extra_part`), a case over
/// `max_total_triangles`, and a fracture line lying more than [`LINE_TOLERANCE_MM`] outside its
/// mesh's bounding box (`line_off_mesh`).
///
/// The case id is the manifest's `case_id` when given; otherwise [`content_case_id`] of the
/// manifest and meshes, so the same upload always gets the same id.
pub fn build_case(
    manifest_bytes: &[u8],
    meshes: &BTreeMap<String, Vec<u8>>,
    limits: &Limits,
) -> Result<LoadedCase, CaseError> {
    let manifest = parse_manifest(manifest_bytes, limits)?;
    if let Some(volume) = manifest.volume.clone() {
        check_volume_parts(&volume, meshes.keys().map(String::as_str))?;
        let bytes = meshes.get(&volume).ok_or_else(|| CaseError::Io {
            path: volume.clone(),
            message: "volume vanished".into(),
        })?;
        return assemble_volume(manifest_bytes, manifest, limits, bytes);
    }
    check_parts(&manifest, meshes.keys().map(String::as_str))?;
    assemble(manifest_bytes, manifest, limits, |name| {
        // check_parts guarantees presence; keep the lookup total anyway.
        meshes
            .get(name)
            .map(|b| Cow::Borrowed(b.as_slice()))
            .ok_or_else(|| CaseError::Io {
                path: name.to_string(),
                message: "mesh vanished".into(),
            })
    })
}

/// Load a case directory: `case.json` and the mesh files it names (see [`build_case`]).
///
/// Unlike an upload, other files in the directory are allowed and ignored. Sizes are checked
/// against the limits before reading; the meshes are read and parsed in parallel, each file's
/// bytes dropped once parsed (kept until hashed when the manifest has no `case_id`).
pub fn load_case_dir(dir: &Path, limits: &Limits) -> Result<LoadedCase, CaseError> {
    limits.validate()?;
    let manifest_bytes = read_manifest_file(dir, limits)?;
    let manifest = parse_manifest(&manifest_bytes, limits)?;
    if let Some(volume) = manifest.volume.clone() {
        let bytes = read_volume_file(dir, &volume, limits)?;
        return assemble_volume(&manifest_bytes, manifest, limits, &bytes);
    }
    let fragment_of: BTreeMap<String, String> = manifest
        .fragments
        .iter()
        .map(|f| (mesh_name(f).to_string(), f.id.clone()))
        .collect();
    assemble(&manifest_bytes, manifest, limits, |name| {
        let fragment = fragment_of.get(name).cloned().unwrap_or_default();
        read_mesh_part(dir, name, fragment, limits).map(Cow::Owned)
    })
}

/// The directory's `case.json`, within the manifest size limit.
fn read_manifest_file(dir: &Path, limits: &Limits) -> Result<Vec<u8>, CaseError> {
    let manifest_path = dir.join(MANIFEST_FILE);
    read_bounded(&manifest_path, limits.max_manifest_bytes).map_err(|e| match e {
        ReadError::Io(e) if e.kind() == std::io::ErrorKind::NotFound => {
            CaseError::MissingManifest {
                path: manifest_path.display().to_string(),
            }
        }
        ReadError::Io(e) => io_error(&manifest_path, &e),
        ReadError::TooLarge(len) => crate::manifest::manifest_too_large(len, limits),
    })
}

/// The volume file the manifest names, beside it, within the file size limit.
fn read_volume_file(dir: &Path, volume: &str, limits: &Limits) -> Result<Vec<u8>, CaseError> {
    let path = dir.join(volume);
    read_bounded(&path, limits.max_mesh_bytes).map_err(|e| match e {
        ReadError::Io(e) if e.kind() == std::io::ErrorKind::NotFound => CaseError::MissingVolume {
            volume: volume.to_string(),
            where_: format!("does not exist at `{}`", path.display()),
            hint: "put the volume file beside case.json, or correct the name".into(),
        },
        ReadError::Io(e) => io_error(&path, &e),
        ReadError::TooLarge(len) => file_too_large(len, limits, None, volume),
    })
}

/// A mesh file the manifest names (for `fragment`), beside it, within the file size limit.
fn read_mesh_part(
    dir: &Path,
    name: &str,
    fragment: String,
    limits: &Limits,
) -> Result<Vec<u8>, CaseError> {
    let path = dir.join(name);
    read_bounded(&path, limits.max_mesh_bytes).map_err(|e| match e {
        ReadError::Io(e) if e.kind() == std::io::ErrorKind::NotFound => CaseError::MissingMesh {
            fragment,
            mesh: name.to_string(),
            where_: format!("does not exist at `{}`", path.display()),
            hint: "put the mesh file beside case.json, or correct the name".into(),
        },
        ReadError::Io(e) => io_error(&path, &e),
        ReadError::TooLarge(len) => file_too_large(len, limits, Some(fragment), name),
    })
}

/// A mesh or volume file of `len` bytes over the file size limit.
fn file_too_large(len: u64, limits: &Limits, fragment: Option<String>, part: &str) -> CaseError {
    CaseError::LimitExceeded {
        limit: LimitName::MaxMeshBytes,
        max: limits.max_mesh_bytes,
        detail: limit_detail(
            format!("a file of {len} bytes"),
            LimitName::MaxMeshBytes,
            limits.max_mesh_bytes,
            crate::error::LIMIT_ADVICE_MESH,
        ),
        fragment,
        part: Some(part.to_string()),
        place: String::new(),
    }
}

/// Write a case directory: the meshes (file name -> bytes, e.g. from
/// [`crate::encode_mesh`]) and then `case.json`, creating `dir` if needed.
///
/// The manifest is checked first (as the reader would, without size limits) and must name
/// exactly the given meshes, so what is written can be loaded back; the meshes' content is
/// not checked.
pub fn write_case_dir(
    dir: &Path,
    manifest: &Manifest,
    meshes: &BTreeMap<String, Vec<u8>>,
) -> Result<(), CaseError> {
    let bytes = write_manifest(manifest)?;
    let unbounded = Limits {
        max_fragments: usize::MAX,
        max_triangles_per_mesh: (u32::MAX / 3) as usize,
        max_total_triangles: usize::MAX,
        max_points_per_line: usize::MAX,
        max_total_points: usize::MAX,
        max_mesh_bytes: u64::MAX,
        max_manifest_bytes: u64::MAX,
        max_volume_voxels: 1 << 36,
    };
    let checked = parse_manifest(&bytes, &unbounded)?;
    match &checked.volume {
        Some(v) => check_volume_parts(v, meshes.keys().map(String::as_str))?,
        None => check_parts(&checked, meshes.keys().map(String::as_str))?,
    }
    std::fs::create_dir_all(dir).map_err(|e| io_error(dir, &e))?;
    for (name, data) in meshes {
        let path = dir.join(name);
        std::fs::write(&path, data).map_err(|e| io_error(&path, &e))?;
    }
    // Last, so an interrupted write leaves no loadable half-case.
    let path = dir.join(MANIFEST_FILE);
    std::fs::write(&path, bytes).map_err(|e| io_error(&path, &e))
}

/// The case id used when the manifest has no `case_id`: 16 hex digits of the 64-bit FNV-1a
/// hash of the manifest bytes followed by each fragment's mesh name and bytes (manifest order,
/// each length-prefixed). Stable across runs and machines, and the same for the command line
/// and the HTTP upload of one case.
///
/// FNV rather than SHA-256 keeps the crate free of extra dependencies; the id identifies a
/// case, it is not a security boundary (the service keeps its own storage ids).
pub fn content_case_id<'a>(
    manifest_bytes: &[u8],
    meshes: impl IntoIterator<Item = (&'a str, &'a [u8])>,
) -> String {
    let mut h = Fnv::new();
    h.part(manifest_bytes);
    for (name, bytes) in meshes {
        h.part(name.as_bytes());
        h.part(bytes);
    }
    format!("{:016x}", h.0)
}

struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    /// Length-prefixed, so (name, bytes) boundaries cannot shift.
    fn part(&mut self, bytes: &[u8]) {
        self.write(&(bytes.len() as u64).to_le_bytes());
        self.write(bytes);
    }
}

/// A mesh case's fragment's mesh name (always present once parsed).
fn mesh_name(f: &crate::manifest::FragmentSpec) -> &str {
    f.mesh.as_deref().unwrap_or_default()
}

/// The volume supplied, nothing else supplied.
fn check_volume_parts<'a>(
    volume: &str,
    supplied: impl Iterator<Item = &'a str> + Clone,
) -> Result<(), CaseError> {
    if !supplied.clone().any(|p| p == volume) {
        let others: Vec<&str> = supplied.clone().collect();
        return Err(CaseError::MissingVolume {
            volume: volume.to_string(),
            where_: "was not uploaded".into(),
            hint: if others.is_empty() {
                "upload a part with exactly this name".into()
            } else {
                format!(
                    "uploaded parts: {} (names are case-sensitive)",
                    others.join(", ")
                )
            },
        });
    }
    if let Some(part) = supplied.into_iter().find(|p| *p != volume) {
        return Err(CaseError::ExtraPart {
            part: part.to_string(),
            named: volume.to_string(),
        });
    }
    Ok(())
}

/// Every fragment's mesh supplied, nothing else supplied.
fn check_parts<'a>(
    manifest: &Manifest,
    supplied: impl Iterator<Item = &'a str> + Clone,
) -> Result<(), CaseError> {
    let named: BTreeSet<&str> = manifest.fragments.iter().map(mesh_name).collect();
    let unused: Vec<&str> = supplied.clone().filter(|p| !named.contains(p)).collect();
    let supplied: BTreeSet<&str> = supplied.collect();
    for f in &manifest.fragments {
        if !supplied.contains(mesh_name(f)) {
            let hint = if unused.is_empty() {
                "upload a part with exactly this name".to_string()
            } else {
                format!(
                    "uploaded parts that no fragment names: {} (names are case-sensitive)",
                    unused.join(", ")
                )
            };
            return Err(CaseError::MissingMesh {
                fragment: f.id.clone(),
                mesh: mesh_name(f).to_string(),
                where_: "was not uploaded".into(),
                hint,
            });
        }
    }
    if let Some(part) = unused.first() {
        return Err(CaseError::ExtraPart {
            part: part.to_string(),
            named: named.into_iter().collect::<Vec<_>>().join(", "),
        });
    }
    Ok(())
}

/// A fragment's parsed mesh, with its bytes when they are still to be hashed.
type ReadMesh<'m> = (Mesh, Option<Cow<'m, [u8]>>);

fn assemble<'m>(
    manifest_bytes: &[u8],
    manifest: Manifest,
    limits: &Limits,
    mesh_bytes: impl Fn(&str) -> Result<Cow<'m, [u8]>, CaseError> + Sync,
) -> Result<LoadedCase, CaseError> {
    // The meshes are read and parsed in parallel (parsing is most of a small case's fixed
    // cost), then checked in manifest order, so the error reported is the one a reading in
    // order meets first. The content hash is only needed without a `case_id`; then each
    // mesh's bytes are kept until they are hashed, in order (FNV is sequential).
    let need_hash = manifest.case_id.is_none();
    let read: Vec<Result<ReadMesh<'m>, CaseError>> = manifest
        .fragments
        .par_iter()
        .map(|spec| {
            let bytes = mesh_bytes(mesh_name(spec))?;
            let mesh = read_mesh(mesh_name(spec), &bytes, limits)
                .map_err(|e| CaseError::from_mesh(&spec.id, e))?;
            Ok((mesh, need_hash.then_some(bytes)))
        })
        .collect();
    let mut hash = Fnv::new();
    hash.part(manifest_bytes);
    let mut total_triangles = 0usize;
    let mut fragments = Vec::with_capacity(manifest.fragments.len());
    for (spec, read) in manifest.fragments.iter().zip(read) {
        let (mesh, bytes) = read?;
        if let Some(bytes) = bytes {
            hash.part(mesh_name(spec).as_bytes());
            hash.part(&bytes);
        }
        total_triangles += mesh.triangles.len();
        if total_triangles > limits.max_total_triangles {
            return Err(CaseError::LimitExceeded {
                limit: LimitName::MaxTotalTriangles,
                max: limits.max_total_triangles as u64,
                detail: limit_detail(
                    format!("{total_triangles} triangles up to this fragment"),
                    LimitName::MaxTotalTriangles,
                    limits.max_total_triangles as u64,
                    crate::error::LIMIT_ADVICE_MESH,
                ),
                fragment: Some(spec.id.clone()),
                part: Some(mesh_name(spec).to_string()),
                place: String::new(),
            });
        }
        let i = fragments.len();
        check_lines_near_mesh(i, spec, mesh_name(spec), &mesh)?;
        fragments.push(engine_fragment(spec, mesh));
    }
    let id = manifest
        .case_id
        .clone()
        .unwrap_or_else(|| format!("{:016x}", hash.0));
    let parameters = serde_json::Value::Object(manifest.parameters.clone().unwrap_or_default());
    Ok(LoadedCase {
        case: Case { id, fragments },
        parameters,
        manifest,
        volume: None,
    })
}

/// The engine's fragment of a validated spec and its mesh.
fn engine_fragment(spec: &crate::manifest::FragmentSpec, mesh: Mesh) -> Fragment {
    Fragment {
        id: spec.id.clone(),
        role: spec.role,
        mesh,
        fracture_lines: spec
            .fracture_lines
            .iter()
            .map(|l| FractureLineInput {
                points: l
                    .points
                    .iter()
                    .map(|p| Point3::new(p[0], p[1], p[2]))
                    .collect(),
                closed: l.closed,
            })
            .collect(),
    }
}

/// A volume case: the volume read, its fragments named and meshed (in parallel), each
/// checked like an uploaded mesh. The content id hashes the manifest and the volume.
fn assemble_volume(
    manifest_bytes: &[u8],
    mut manifest: Manifest,
    limits: &Limits,
    bytes: &[u8],
) -> Result<LoadedCase, CaseError> {
    let file = manifest.volume.clone().unwrap_or_default();
    let volume = read_volume(&file, bytes, limits).map_err(CaseError::from_volume)?;
    if let Some(from_volume) = &volume.study {
        // A SEG knows its CT's study; what case.json states explicitly wins, field by field.
        manifest.study = Some(merge_study(manifest.study.take(), from_volume));
    }
    let listed = !manifest.fragments.is_empty();
    if !listed {
        manifest.fragments = volume_fragments(&file, &volume, limits)?;
    }
    name_fragments(&mut manifest.fragments, &volume);
    let wanted: Vec<u16> = manifest
        .fragments
        .iter()
        .map(|f| f.label.unwrap_or_default())
        .collect();
    let meshes = label_meshes(&volume, &wanted);
    let mut total_triangles = 0usize;
    let mut fragments = Vec::with_capacity(meshes.len());
    for (i, (spec, mesh)) in manifest.fragments.iter().zip(meshes).enumerate() {
        let (mesh, _stats) = mesh.map_err(|fault| CaseError::BadLabel {
            path: if listed {
                format!("fragments[{i}].label")
            } else {
                String::new()
            },
            fragment: spec.id.clone(),
            volume: file.clone(),
            fault,
        })?;
        let n = mesh.triangles.len();
        total_triangles += n;
        check_label_triangles(limits, n, total_triangles, wanted[i], &spec.id, &file)?;
        check_lines_near_mesh(i, spec, &file, &mesh)?;
        fragments.push(engine_fragment(spec, mesh));
    }
    let id = manifest
        .case_id
        .clone()
        .unwrap_or_else(|| content_case_id(manifest_bytes, [(file.as_str(), bytes)]));
    let parameters = serde_json::Value::Object(manifest.parameters.clone().unwrap_or_default());
    let summary = VolumeSummary {
        file,
        format: volume.format,
        frame: volume.frame,
        dims: volume.dims,
        spacing: volume.spacing(),
    };
    Ok(LoadedCase {
        case: Case { id, fragments },
        parameters,
        manifest,
        volume: Some(summary),
    })
}

/// A label's surface within the triangle limits: its own (`n`) and the case's so far
/// (`total`). The volume, not a mesh, is what the client can change, hence the advice.
fn check_label_triangles(
    limits: &Limits,
    n: usize,
    total: usize,
    label: u16,
    fragment: &str,
    file: &str,
) -> Result<(), CaseError> {
    let over = if n > limits.max_triangles_per_mesh {
        Some((
            LimitName::MaxTrianglesPerMesh,
            limits.max_triangles_per_mesh,
            n,
        ))
    } else if total > limits.max_total_triangles {
        Some((
            LimitName::MaxTotalTriangles,
            limits.max_total_triangles,
            total,
        ))
    } else {
        None
    };
    if let Some((limit, max, found)) = over {
        return Err(CaseError::LimitExceeded {
            limit,
            max: max as u64,
            detail: limit_detail(
                format!("the surface of label {label} has {found} triangles (up to this fragment)"),
                limit,
                max as u64,
                "resample the volume to coarser voxels, or ask the operator to raise the limit",
            ),
            fragment: Some(fragment.to_string()),
            part: Some(file.to_string()),
            place: String::new(),
        });
    }
    Ok(())
}

/// The study context of case.json completed by the volume's (a SEG's): a field case.json
/// gives is kept, a missing one is taken from the volume.
fn merge_study(given: Option<StudyContext>, from_volume: &StudyContext) -> StudyContext {
    let g = given.unwrap_or_default();
    let v = from_volume.clone();
    StudyContext {
        study_instance_uid: g.study_instance_uid.or(v.study_instance_uid),
        frame_of_reference_uid: g.frame_of_reference_uid.or(v.frame_of_reference_uid),
        patient_id: g.patient_id.or(v.patient_id),
        patient_name: g.patient_name.or(v.patient_name),
        accession_number: g.accession_number.or(v.accession_number),
        study_date: g.study_date.or(v.study_date),
    }
}

/// The fragments of a volume whose case.json lists none: the header's segments when it
/// names any, else every label present.
fn volume_fragments(
    file: &str,
    volume: &LabelVolume,
    limits: &Limits,
) -> Result<Vec<crate::manifest::FragmentSpec>, CaseError> {
    let mut labels: Vec<u16> = volume.segments.iter().map(|s| s.label).collect();
    labels.dedup();
    if labels.is_empty() {
        labels = volume
            .present_labels()
            .into_iter()
            .map(|(l, _)| l)
            .collect();
    }
    if labels.is_empty() {
        return Err(CaseError::BadVolume {
            error: VolumeError::new(
                file,
                "",
                VolumeErrorKind::NoLabels,
                "every voxel is 0 (background): the volume holds no fragments",
            ),
        });
    }
    if labels.len() > limits.max_fragments {
        return Err(CaseError::LimitExceeded {
            limit: LimitName::MaxFragments,
            max: limits.max_fragments as u64,
            detail: limit_detail(
                format!("{} labels", labels.len()),
                LimitName::MaxFragments,
                limits.max_fragments as u64,
                "list the fragments' labels in case.json, or ask the operator to raise the limit",
            ),
            fragment: None,
            part: Some(file.to_string()),
            place: String::new(),
        });
    }
    Ok(labels
        .into_iter()
        .map(|l| crate::manifest::FragmentSpec {
            id: String::new(),
            mesh: None,
            label: Some(l),
            role: None,
            fracture_lines: Vec::new(),
        })
        .collect())
}

/// Ids and roles of volume fragments that case.json leaves out: from the segment's name
/// (characters outside `[A-Za-z0-9_.-]` become `_`), else `label-<value>`; an id already
/// taken gets `-<value>` appended.
fn name_fragments(fragments: &mut [crate::manifest::FragmentSpec], volume: &LabelVolume) {
    let mut taken: BTreeSet<String> = fragments
        .iter()
        .filter(|f| !f.id.is_empty())
        .map(|f| f.id.clone())
        .collect();
    for f in fragments.iter_mut() {
        let label = f.label.unwrap_or_default();
        let name = volume.segment_name(label);
        if f.role.is_none() {
            f.role = name.and_then(role_from_name);
        }
        if !f.id.is_empty() {
            continue;
        }
        let mut id: String = name
            .unwrap_or_default()
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-') {
                    c
                } else {
                    '_'
                }
            })
            .take(56)
            .collect();
        if id.is_empty() || id.chars().all(|c| c == '_') {
            id = format!("label-{label}");
        }
        if taken.contains(&id) {
            id = format!("{id}-{label}");
        }
        taken.insert(id.clone());
        f.id = id;
    }
}

/// The role a segment name implies (`Humerus shaft`, `greater tuberosity`, `Head`, ...).
fn role_from_name(name: &str) -> Option<Role> {
    let n = name.to_ascii_lowercase();
    if n.contains("shaft") || n.contains("diaphys") {
        Some(Role::Shaft)
    } else if n.contains("greater") {
        Some(Role::GreaterTuberosity)
    } else if n.contains("lesser") {
        Some(Role::LesserTuberosity)
    } else if n.contains("head") {
        Some(Role::Head)
    } else {
        None
    }
}

fn check_lines_near_mesh(
    i: usize,
    spec: &crate::manifest::FragmentSpec,
    mesh_file: &str,
    mesh: &Mesh,
) -> Result<(), CaseError> {
    // Bounding box of the vertices the triangles use (stray unused vertices do not count).
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for t in &mesh.triangles {
        for &v in t {
            if let Some(p) = mesh.vertices.get(v as usize) {
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
        }
    }
    for (j, line) in spec.fracture_lines.iter().enumerate() {
        for (k, p) in line.points.iter().enumerate() {
            let d2: f64 = (0..3)
                .map(|a| {
                    let d = (lo[a] - p[a]).max(p[a] - hi[a]).max(0.0);
                    d * d
                })
                .sum();
            let d = d2.sqrt();
            if d.is_nan() || d > LINE_TOLERANCE_MM {
                return Err(CaseError::LineOffMesh {
                    path: format!("fragments[{i}].fracture_lines[{j}].points[{k}]"),
                    fragment: spec.id.clone(),
                    mesh: mesh_file.to_string(),
                    point: *p,
                    distance_mm: d,
                    tolerance_mm: LINE_TOLERANCE_MM,
                });
            }
        }
    }
    Ok(())
}

fn io_error(path: &Path, e: &std::io::Error) -> CaseError {
    CaseError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}
