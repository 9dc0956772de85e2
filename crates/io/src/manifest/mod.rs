//! The case manifest `case.json` (`boneset-case/1`; for clients: docs/integrating.md, "The
//! case format").
//!
//! Parsing is a hand-written serde visitor rather than `#[derive(Deserialize)]` with
//! `deny_unknown_fields`: the same strictness, but every error carries its JSON path
//! (`fragments[2].fracture_lines[0].points[5]`) and the fragment id, and point limits are
//! enforced while streaming, before a huge manifest is held in memory.

mod validate;
mod visitors;

use crate::error::{limit_detail, CaseError, LIMIT_ADVICE_CASE};
use crate::limits::{LimitName, Limits};
use crate::study::StudyContext;
use boneset_engine::Role;
use serde::de::DeserializeSeed;
use serde::Serialize;
use serde_json::{Map, Value};
use std::cell::{Cell, RefCell};
use validate::validate;
use visitors::{Ctx, TopSeed};

/// The `format` tag of a manifest.
pub const CASE_FORMAT: &str = "boneset-case/1";
/// The only accepted `units`.
pub const CASE_UNITS: &str = "mm";
/// The manifest's file name in a case directory.
pub const MANIFEST_FILE: &str = "case.json";
/// Mesh file extensions accepted (compared case-insensitively).
pub const MESH_EXTENSIONS: [&str; 3] = ["stl", "ply", "obj"];
/// Longest accepted `name`, in characters.
pub const MAX_NAME_CHARS: usize = 256;

/// A parsed and validated `case.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Manifest {
    /// Always [`CASE_FORMAT`].
    pub format: String,
    /// Always [`CASE_UNITS`].
    pub units: String,
    /// Optional client-chosen case id (same rules as fragment ids); when absent the case id is
    /// a content hash, see [`crate::build_case`].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub case_id: Option<String>,
    /// Optional free-text label (at most [`MAX_NAME_CHARS`] characters, no control
    /// characters). It may hold patient data: never log it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The labelled volume (file name) whose labels are the fragments, instead of one mesh
    /// per fragment.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub volume: Option<String>,
    /// The fragments, in the manifest's order. In a volume case without `fragments` in
    /// case.json this is empty: every label of the volume is a fragment (see
    /// [`crate::build_case`], whose [`crate::LoadedCase::manifest`] lists them).
    pub fragments: Vec<FragmentSpec>,
    /// Parameter overrides, already checked against the engine's parameters.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub parameters: Option<Map<String, Value>>,
    /// DICOM identifiers of the source CT, when given. Patient data: never log it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub study: Option<StudyContext>,
}

/// One fragment of a manifest: a mesh file, or a label of the case's volume.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FragmentSpec {
    /// Unique id, `[A-Za-z0-9_.-]{1,64}`. Empty for a volume fragment whose case.json gives
    /// none: case assembly names it from the volume's segment name, else `label-<value>`.
    #[serde(skip_serializing_if = "String::is_empty")]
    pub id: String,
    /// File name of the mesh (a plain name ending in .stl, .ply or .obj); `None` in a volume
    /// case.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mesh: Option<String>,
    /// The fragment's voxel value in the case's volume (1-65535); `None` in a mesh case.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub label: Option<u16>,
    /// Anatomical role, when given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub role: Option<Role>,
    /// The fracture lines annotated on the fragment; empty when the manifest gives none and
    /// the engine is to find them on the mesh (a mesh's or a volume label's, in the volume's
    /// world coordinates).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub fracture_lines: Vec<FractureLineSpec>,
}

/// One fracture line of a manifest.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FractureLineSpec {
    /// At least [`MIN_LINE_POINTS`](crate::MIN_LINE_POINTS) points `[x, y, z]` in mm, in the mesh's coordinates.
    pub points: Vec<[f64; 3]>,
    /// Whether the line is a loop (default `true`).
    pub closed: bool,
}

impl Manifest {
    /// A manifest with the fixed `format` and `units` and no optional fields.
    pub fn new(fragments: Vec<FragmentSpec>) -> Self {
        Manifest {
            format: CASE_FORMAT.to_string(),
            units: CASE_UNITS.to_string(),
            case_id: None,
            name: None,
            volume: None,
            fragments,
            parameters: None,
            study: None,
        }
    }
}

/// Serialise a manifest as pretty-printed JSON (what the synthetic generator and tests write).
///
/// Fails only on values JSON cannot hold faithfully: a non-finite coordinate, which would
/// otherwise be written as `null`.
pub fn write_manifest(manifest: &Manifest) -> Result<Vec<u8>, CaseError> {
    for (i, f) in manifest.fragments.iter().enumerate() {
        for (j, l) in f.fracture_lines.iter().enumerate() {
            if let Some(k) = l
                .points
                .iter()
                .position(|p| p.iter().any(|c| !c.is_finite()))
            {
                return Err(CaseError::NonFinite {
                    path: format!("fragments[{i}].fracture_lines[{j}].points[{k}]"),
                    fragment: Some(f.id.clone()),
                    reason: "this point cannot be written as JSON".into(),
                });
            }
        }
    }
    let mut out = serde_json::to_vec_pretty(manifest).map_err(|e| CaseError::BadManifest {
        path: String::new(),
        message: format!("cannot serialise the manifest: {e}"),
    })?;
    out.push(b'\n');
    Ok(out)
}

/// Check a fragment or case id: 1-64 characters of `[A-Za-z0-9_.-]`. Returns what is wrong.
pub fn check_id(id: &str) -> Result<(), String> {
    if id.is_empty() {
        return Err("it is empty".into());
    }
    if id.chars().count() > 64 {
        return Err(format!(
            "it has {} characters, at most 64 are allowed",
            id.chars().count()
        ));
    }
    if let Some(c) = id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-')))
    {
        return Err(format!("it contains {:?}", c));
    }
    Ok(())
}

/// Check a mesh file name: a plain file name (no directories, no `..`, no control characters)
/// with extension .stl, .ply or .obj. Returns what is wrong and what to do.
pub fn check_mesh_name(name: &str) -> Result<(), String> {
    check_plain_name(name, "shaft.stl")?;
    let ext = name.rsplit_once('.').map(|(_, e)| e).unwrap_or("");
    if !MESH_EXTENSIONS.iter().any(|e| e.eq_ignore_ascii_case(ext)) {
        return Err(if ext.is_empty() {
            "has no extension; name the file .stl, .ply or .obj after its format".into()
        } else {
            format!("has the unsupported extension `.{ext}`; supported are .stl, .ply and .obj")
        });
    }
    Ok(())
}

/// Check a volume file name: a plain file name (as for meshes) ending in .nii, .nii.gz,
/// .nrrd (.seg.nrrd included) or .dcm (a DICOM SEG). Returns what is wrong and what to do.
pub fn check_volume_name(name: &str) -> Result<(), String> {
    check_plain_name(name, "fracture.seg.nrrd")?;
    if !crate::volume::is_volume_name(name) {
        return Err(
            "does not end in .nii, .nii.gz, .nrrd or .dcm (a DICOM SEG); name the volume after its format".into(),
        );
    }
    Ok(())
}

/// The case.json of a labelled volume sent alone (`{"format": "boneset-case/1", "units":
/// "mm", "volume": name}`): every label a fragment, named and given roles by the volume's
/// segment names (a DICOM SEG's segment labels), so a SEG alone is a case. The service
/// stores these bytes as the case's manifest, so the case is rebuilt the same way.
pub fn volume_manifest(name: &str) -> Vec<u8> {
    let m = serde_json::json!({"format": CASE_FORMAT, "units": CASE_UNITS, "volume": name});
    let mut out = serde_json::to_vec_pretty(&m).unwrap_or_default();
    out.push(b'\n');
    out
}

/// Check the name of an uploaded part other than the manifest: a mesh or a volume name.
pub fn check_part_name(name: &str) -> Result<(), String> {
    if crate::volume::is_volume_name(name) {
        check_volume_name(name)
    } else {
        check_mesh_name(name)
            .map_err(|e| format!("{e} (or .nii, .nii.gz, .nrrd, .dcm for a labelled volume)"))
    }
}

/// The checks every file name of a case passes; `example` is shown in the advice.
fn check_plain_name(name: &str, example: &str) -> Result<(), String> {
    let plain = format!("give a plain file name such as `{example}`");
    if name.is_empty() {
        return Err(format!("is empty; {plain}"));
    }
    if name.len() > 255 {
        return Err(format!(
            "is {} bytes long, at most 255 are allowed",
            name.len()
        ));
    }
    if name.chars().any(char::is_control) {
        return Err(format!("contains a control character; {plain}"));
    }
    if name.contains(['/', '\\']) {
        return Err(format!(
            "contains a path separator; {plain} (the file must sit beside case.json)"
        ));
    }
    if name.contains(':') {
        return Err(format!("contains `:` (a drive or stream name); {plain}"));
    }
    if name.contains("..") {
        return Err(format!("contains `..`; {plain}"));
    }
    if name.starts_with('.') {
        return Err(format!("starts with `.` (a hidden file); {plain}"));
    }
    if name.trim() != name {
        return Err(format!("starts or ends with white space; {plain}"));
    }
    Ok(())
}

/// Parse and validate `case.json`: syntax, keys, types, ids, mesh names, point counts,
/// limits and parameter overrides. Meshes are not looked at (see [`crate::build_case`]).
pub fn parse_manifest(bytes: &[u8], limits: &Limits) -> Result<Manifest, CaseError> {
    limits.validate()?;
    if bytes.len() as u64 > limits.max_manifest_bytes {
        return Err(manifest_too_large(bytes.len() as u64, limits));
    }
    // Editors on Windows like to prepend a BOM; it is not JSON but harmless.
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let ctx = Ctx {
        limits,
        failure: RefCell::new(None),
        at: RefCell::new(None),
        total_points: Cell::new(0),
    };
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let raw = TopSeed { ctx: &ctx }
        .deserialize(&mut de)
        .and_then(|raw| de.end().map(|()| raw));
    match raw {
        Ok(raw) => validate(raw),
        Err(e) => Err(ctx
            .failure
            .take()
            .unwrap_or_else(|| json_error(bytes, ctx.at.take().unwrap_or_default(), &e))),
    }
}

/// A manifest of `len` bytes over the manifest size limit (uploaded or read from a folder).
pub(crate) fn manifest_too_large(len: u64, limits: &Limits) -> CaseError {
    CaseError::LimitExceeded {
        limit: LimitName::MaxManifestBytes,
        max: limits.max_manifest_bytes,
        detail: limit_detail(
            format!("a manifest of {len} bytes"),
            LimitName::MaxManifestBytes,
            limits.max_manifest_bytes,
            LIMIT_ADVICE_CASE,
        ),
        fragment: None,
        part: None,
        place: String::new(),
    }
}

/// Turn serde_json's error into ours, recognising NaN/Infinity (not JSON) and overflowing
/// numbers as the non-finite coordinates they are meant to be.
fn json_error(bytes: &[u8], path: String, e: &serde_json::Error) -> CaseError {
    let msg = e.to_string();
    // serde_json's column (1-based) points at the token it could not parse.
    let at_non_finite_literal = || {
        let line = bytes.split(|&c| c == b'\n').nth(e.line().saturating_sub(1));
        let rest = line.unwrap_or_default();
        let rest = rest.get(e.column().saturating_sub(1)..).unwrap_or_default();
        let rest = rest.strip_prefix(b"-").unwrap_or(rest);
        let head = rest.get(..3).unwrap_or(rest);
        head.eq_ignore_ascii_case(b"nan") || head.eq_ignore_ascii_case(b"inf")
    };
    let non_finite = msg.starts_with("number out of range")
        || (e.classify() == serde_json::error::Category::Syntax && at_non_finite_literal());
    if non_finite {
        return CaseError::NonFinite {
            path,
            fragment: None,
            reason: format!("found a NaN, Infinity or overflowing number ({msg})"),
        };
    }
    let message = match e.classify() {
        serde_json::error::Category::Eof if bytes.iter().all(u8::is_ascii_whitespace) => {
            "the manifest is empty; it must be a JSON object".to_string()
        }
        serde_json::error::Category::Syntax | serde_json::error::Category::Eof => {
            format!("not valid JSON: {msg}")
        }
        _ => msg,
    };
    CaseError::BadManifest { path, message }
}
