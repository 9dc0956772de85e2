//! The error types: [`MeshError`] from the mesh readers, [`CaseError`] from case assembly.
//!
//! Both carry structured fields (a stable code, the fragment, the file, the place) so the HTTP
//! layer can build RFC 9457 problem documents without parsing messages; the `Display` text is
//! the `detail` a person reads and says what to do.

// limit_detail lives with the limits (which depend on nothing), so that the readers can use
// it without depending on this module; the other modules keep importing it from here.
pub(crate) use crate::limits::limit_detail;
use crate::limits::{BadLimits, LimitName};
use crate::volume::{LabelFault, VolumeError, VolumeErrorKind};
use std::fmt;

/// Where in a mesh file a problem is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Place {
    /// The file as a whole (an empty mesh, an unknown format, ...).
    File,
    /// A 1-based line of a text file.
    Line(usize),
    /// A 0-based byte offset into a binary file (or the binary part of a PLY file).
    Byte(u64),
}

impl fmt::Display for Place {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Place::File => write!(f, "whole file"),
            Place::Line(n) => write!(f, "line {n}"),
            Place::Byte(b) => write!(f, "byte {b}"),
        }
    }
}

/// What is wrong with a mesh file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum MeshErrorKind {
    /// Neither STL, PLY nor OBJ.
    UnknownFormat,
    /// The file ends before the data its header or structure announces.
    Truncated,
    /// Syntax error, binary garbage in a text file, or inconsistent binary structure.
    Malformed,
    /// A NaN or infinite coordinate.
    NonFinite,
    /// A finite coordinate too large to be millimetres of a bone.
    OutOfRange,
    /// A face refers to a vertex that does not exist.
    IndexOutOfRange,
    /// A valid file using a feature the reader does not support (e.g. PLY without `x`).
    Unsupported,
    /// No triangles.
    Empty,
    /// Triangles whose total area is (nearly) zero.
    ZeroArea,
    /// A [`crate::Limits`] bound is exceeded.
    LimitExceeded {
        /// The [`crate::Limits`] field.
        limit: LimitName,
        /// Its value.
        max: u64,
    },
    /// The [`crate::Limits`] themselves are unusable.
    BadLimits,
    /// The file could not be read from disk.
    Io,
}

impl MeshErrorKind {
    /// A stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            MeshErrorKind::UnknownFormat => "unknown_format",
            MeshErrorKind::Truncated => "truncated",
            MeshErrorKind::Malformed => "malformed",
            MeshErrorKind::NonFinite => "non_finite",
            MeshErrorKind::OutOfRange => "out_of_range",
            MeshErrorKind::IndexOutOfRange => "index_out_of_range",
            MeshErrorKind::Unsupported => "unsupported",
            MeshErrorKind::Empty => "empty_mesh",
            MeshErrorKind::ZeroArea => "zero_area",
            MeshErrorKind::LimitExceeded { .. } => "limit_exceeded",
            MeshErrorKind::BadLimits => "bad_limits",
            MeshErrorKind::Io => "io_error",
        }
    }
}

/// A mesh file could not be read: which file, where in it, what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshError {
    /// The file name as given to the reader.
    pub file: String,
    /// Where in the file.
    pub place: Place,
    /// The category of problem.
    pub kind: MeshErrorKind,
    /// What is wrong and what to do, for people.
    pub detail: String,
}

impl MeshError {
    pub(crate) fn new(
        file: &str,
        place: Place,
        kind: MeshErrorKind,
        detail: impl Into<String>,
    ) -> Self {
        MeshError {
            file: file.to_string(),
            place,
            kind,
            detail: detail.into(),
        }
    }
}

impl fmt::Display for MeshError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.place {
            Place::File => write!(f, "mesh `{}`: {}", self.file, self.detail),
            p => write!(f, "mesh `{}`, {p}: {}", self.file, self.detail),
        }
    }
}

impl std::error::Error for MeshError {}

/// Why a case (manifest plus meshes) was rejected.
///
/// [`CaseError::kind`] is a stable code for the problem document `type`; [`CaseError::fragment`],
/// [`CaseError::part`] and [`CaseError::path`] say where; the `Display` text is the `detail`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum CaseError {
    /// The configured limits are unusable (an operator error, not the client's).
    #[error("server configuration: {0}")]
    BadLimits(#[from] BadLimits),

    /// The manifest is not JSON, not an object, or has a duplicate key.
    #[error("case.json{}: {message}", at(path))]
    BadManifest {
        /// JSON path of the innermost known place (empty for the document).
        path: String,
        /// What is wrong, with the line and column for syntax errors.
        message: String,
    },

    /// A key the format does not define.
    #[error(
        "case.json{}: {}unknown key `{key}`; allowed keys here: {}",
        at(path),
        frag(fragment),
        expected.join(", ")
    )]
    UnknownKey {
        /// JSON path of the object holding the key.
        path: String,
        /// The fragment, when known.
        fragment: Option<String>,
        /// The offending key.
        key: String,
        /// The keys allowed in that object.
        expected: &'static [&'static str],
    },

    /// A required key is absent.
    #[error(
        "case.json{}: {}missing required key `{key}`",
        at(path),
        frag(fragment)
    )]
    MissingField {
        /// JSON path of the object that lacks the key.
        path: String,
        /// The fragment, when known.
        fragment: Option<String>,
        /// The missing key.
        key: &'static str,
    },

    /// A value of the wrong type or outside the allowed values.
    #[error(
        "case.json{}: {}expected {expected}, found {found}",
        at(path),
        frag(fragment)
    )]
    BadValue {
        /// JSON path of the value.
        path: String,
        /// The fragment, when known.
        fragment: Option<String>,
        /// What is allowed.
        expected: String,
        /// What was there.
        found: String,
    },

    /// `format` is not `boneset-case/1`.
    #[error("case.json at `format`: expected \"boneset-case/1\", found {found}; this server reads version 1 of the case format")]
    BadFormat {
        /// What was there.
        found: String,
    },

    /// `units` is not `mm`.
    #[error("case.json at `units`: expected \"mm\", found {found}; convert the meshes and fracture lines to millimetres")]
    BadUnits {
        /// What was there.
        found: String,
    },

    /// A fragment id (or the case id) outside `[A-Za-z0-9_.-]{1,64}`.
    #[error(
        "case.json{}: id {found} is invalid: {reason}; use 1-64 characters of A-Z a-z 0-9 _ . -",
        at(path)
    )]
    BadId {
        /// JSON path of the id.
        path: String,
        /// The id as found (quoted JSON, possibly shortened).
        found: String,
        /// What is wrong.
        reason: String,
    },

    /// Two fragments share an id.
    #[error("case.json{}: fragment id `{id}` is already used by fragments[{first}]; give every fragment its own id", at(path))]
    DuplicateId {
        /// JSON path of the second id.
        path: String,
        /// The id.
        id: String,
        /// Index of the fragment that used it first.
        first: usize,
    },

    /// Two fragments name the same mesh file (compared case-insensitively, since the case may be
    /// stored on a case-insensitive file system).
    #[error("case.json{}: fragment `{fragment}` names mesh `{mesh}`, which fragment `{other}` already uses; every fragment needs its own mesh file", at(path))]
    DuplicateMesh {
        /// JSON path of the second mesh name.
        path: String,
        /// The fragment naming it second.
        fragment: String,
        /// The mesh name.
        mesh: String,
        /// The fragment naming it first.
        other: String,
    },

    /// A mesh name that is not a plain file name with a supported extension.
    #[error("case.json{}: {}mesh name {found} {reason}", at(path), frag(fragment))]
    BadMeshName {
        /// JSON path of the mesh name.
        path: String,
        /// The fragment, when known.
        fragment: Option<String>,
        /// The name (quoted, control characters escaped).
        found: String,
        /// What is wrong and what to do.
        reason: String,
    },

    /// `fragments` is empty.
    #[error("case.json at `fragments`: the case has no fragments; list at least two fragments")]
    NoFragments,

    /// A fragment with an empty `fracture_lines`.
    #[error(
        "case.json{}: fragment `{fragment}` has an empty list of fracture lines; annotate at least one, or leave `fracture_lines` out to let the engine find them on the mesh",
        at(path)
    )]
    NoFractureLines {
        /// JSON path of `fracture_lines`.
        path: String,
        /// The fragment.
        fragment: String,
    },

    /// A fracture line with fewer than [`crate::MIN_LINE_POINTS`] points.
    #[error("case.json{}: fragment `{fragment}`: the fracture line has {count} points, at least {min} are needed", at(path))]
    TooFewPoints {
        /// JSON path of the line's `points`.
        path: String,
        /// The fragment.
        fragment: String,
        /// Points given.
        count: usize,
        /// Points required.
        min: usize,
    },

    /// A point that is not three numbers.
    #[error(
        "case.json{}: {}a point must be 3 numbers [x, y, z] in mm, {reason}",
        at(path),
        frag(fragment)
    )]
    BadPoint {
        /// JSON path of the point.
        path: String,
        /// The fragment, when known.
        fragment: Option<String>,
        /// What is wrong with it.
        reason: String,
    },

    /// A NaN, infinite or absurdly large coordinate in the manifest.
    #[error("case.json{}: {}coordinates must be finite numbers of mm (NaN and Infinity are not JSON); {reason}", at(path), frag(fragment))]
    NonFinite {
        /// JSON path of the point, when known.
        path: String,
        /// The fragment, when known.
        fragment: Option<String>,
        /// The place in the text or the value.
        reason: String,
    },

    /// A [`crate::Limits`] bound is exceeded.
    #[error("{}{detail}", where_limit(fragment, part, place))]
    LimitExceeded {
        /// The [`crate::Limits`] field.
        limit: LimitName,
        /// Its value.
        max: u64,
        /// What was found, the limit and what to do.
        detail: String,
        /// The fragment, when known.
        fragment: Option<String>,
        /// The mesh file, when the limit concerns a mesh.
        part: Option<String>,
        /// Where: a JSON path, a byte offset or line; empty for the whole input.
        place: String,
    },

    /// `parameters` is not a valid set of engine parameter overrides.
    #[error("case.json at `parameters`: {message}")]
    BadParameters {
        /// The engine's message naming the parameter.
        message: String,
    },

    /// `case.json` is absent from a case directory.
    #[error("no case manifest at `{path}`; a case directory holds `case.json` and the mesh files it names")]
    MissingManifest {
        /// The path looked at.
        path: String,
    },

    /// A fragment names a mesh that was not supplied.
    #[error("fragment `{fragment}` names mesh `{mesh}`, which {where_}; {hint}")]
    MissingMesh {
        /// The fragment.
        fragment: String,
        /// The mesh name.
        mesh: String,
        /// "was not uploaded" or "does not exist at `<path>`".
        where_: String,
        /// What was supplied instead.
        hint: String,
    },

    /// A supplied mesh that no fragment names.
    #[error("part `{part}` is not named by any fragment's `mesh`; remove it or add a fragment for it (named meshes: {named})")]
    ExtraPart {
        /// The part (file name).
        part: String,
        /// The mesh names the manifest does use.
        named: String,
    },

    /// A mesh file could not be read.
    #[error("fragment `{fragment}`: {error}")]
    BadMesh {
        /// The fragment.
        fragment: String,
        /// The reader's error, with file and place.
        error: MeshError,
    },

    /// A fracture line that lies far outside its mesh: probably in other coordinates or units.
    #[error("case.json{}: fragment `{fragment}`: fracture line point {point:?} lies {distance_mm:.1} mm outside the bounding box of mesh `{mesh}` (allowed: {tolerance_mm} mm); fracture lines must be in the mesh's own coordinates and in mm", at(path))]
    LineOffMesh {
        /// JSON path of the first such point.
        path: String,
        /// The fragment.
        fragment: String,
        /// Its mesh name.
        mesh: String,
        /// The point.
        point: [f64; 3],
        /// Its distance from the mesh's bounding box, mm.
        distance_mm: f64,
        /// The allowed distance, mm.
        tolerance_mm: f64,
    },

    /// A volume name that is not a plain file name with a volume extension.
    #[error("case.json at `{path}`: volume name {found} {reason}")]
    BadVolumeName {
        /// JSON path of the name (`volume`).
        path: String,
        /// The name (quoted, control characters escaped).
        found: String,
        /// What is wrong and what to do.
        reason: String,
    },

    /// Two fragments name the same label of the volume.
    #[error("case.json at `{path}`: fragment `{fragment}` names label {label}, which fragment `{other}` already uses; every fragment needs its own label")]
    DuplicateLabel {
        /// JSON path of the second label.
        path: String,
        /// The fragment naming it second.
        fragment: String,
        /// The label.
        label: u16,
        /// The fragment naming it first.
        other: String,
    },

    /// The manifest names a volume that was not supplied.
    #[error("case.json names volume `{volume}`, which {where_}; {hint}")]
    MissingVolume {
        /// The volume's file name.
        volume: String,
        /// "was not uploaded" or "does not exist at `<path>`".
        where_: String,
        /// What was supplied instead.
        hint: String,
    },

    /// The labelled volume could not be read.
    #[error("{error}")]
    BadVolume {
        /// The reader's error, with file and place.
        error: VolumeError,
    },

    /// A fragment's label gives no fragment surface: empty, noise, mostly the volume's
    /// border, or two separate parts ([`CaseError::kind`] is the fault's code).
    #[error(
        "case.json{}: fragment `{fragment}`, volume `{volume}`: {fault}",
        at(path)
    )]
    BadLabel {
        /// JSON path of the fragment's `label` (empty when the fragments come from the
        /// volume itself).
        path: String,
        /// The fragment.
        fragment: String,
        /// The volume's file name.
        volume: String,
        /// What is wrong with the label.
        fault: LabelFault,
    },

    /// A file could not be read or written.
    #[error("`{path}`: {message}")]
    Io {
        /// The path.
        path: String,
        /// The operating system's reason.
        message: String,
    },
}

fn at(path: &str) -> String {
    if path.is_empty() {
        String::new()
    } else {
        format!(" at `{path}`")
    }
}

fn frag(fragment: &Option<String>) -> String {
    match fragment {
        Some(f) => format!("fragment `{f}`: "),
        None => String::new(),
    }
}

fn where_limit(fragment: &Option<String>, part: &Option<String>, place: &str) -> String {
    let mut s = frag(fragment);
    let what = |p: &str| {
        if crate::volume::is_volume_name(p) {
            "volume"
        } else {
            "mesh"
        }
    };
    match (part, place.is_empty()) {
        (Some(p), true) => s.push_str(&format!("{} `{p}`: ", what(p))),
        (Some(p), false) => s.push_str(&format!("{} `{p}`, {place}: ", what(p))),
        (None, true) => {}
        (None, false) => s.push_str(&format!("at `{place}`: ")),
    }
    s
}

/// The sentence of a limit violation: what was found, the limit, what to do.
impl From<crate::study::StudyFault> for CaseError {
    fn from(f: crate::study::StudyFault) -> Self {
        use crate::study::StudyFault;
        match f {
            StudyFault::UnknownKey { key } => CaseError::UnknownKey {
                path: "study".into(),
                fragment: None,
                key,
                expected: crate::study::STUDY_KEYS,
            },
            StudyFault::BadValue {
                path,
                expected,
                found,
            } => CaseError::BadValue {
                path,
                fragment: None,
                expected,
                found,
            },
        }
    }
}

impl CaseError {
    /// A stable machine-readable code (the last segment of the problem document `type`).
    pub fn kind(&self) -> &'static str {
        match self {
            CaseError::BadLimits(_) => "bad_limits",
            CaseError::BadManifest { .. } => "bad_manifest",
            CaseError::UnknownKey { .. } => "unknown_key",
            CaseError::MissingField { .. } => "missing_field",
            CaseError::BadValue { .. } => "bad_value",
            CaseError::BadFormat { .. } => "bad_format",
            CaseError::BadUnits { .. } => "bad_units",
            CaseError::BadId { .. } => "bad_id",
            CaseError::DuplicateId { .. } => "duplicate_id",
            CaseError::DuplicateMesh { .. } => "duplicate_mesh",
            CaseError::BadMeshName { .. } => "bad_mesh_name",
            CaseError::NoFragments => "no_fragments",
            CaseError::NoFractureLines { .. } => "no_fracture_lines",
            CaseError::TooFewPoints { .. } => "too_few_points",
            CaseError::BadPoint { .. } => "bad_point",
            CaseError::NonFinite { .. } => "non_finite",
            CaseError::LimitExceeded { .. } => "limit_exceeded",
            CaseError::BadParameters { .. } => "bad_parameters",
            CaseError::MissingManifest { .. } => "missing_manifest",
            CaseError::MissingMesh { .. } => "missing_mesh",
            CaseError::ExtraPart { .. } => "extra_part",
            CaseError::BadMesh { .. } => "bad_mesh",
            CaseError::LineOffMesh { .. } => "line_off_mesh",
            CaseError::BadVolumeName { .. } => "bad_volume_name",
            CaseError::DuplicateLabel { .. } => "duplicate_label",
            CaseError::MissingVolume { .. } => "missing_volume",
            CaseError::BadVolume { .. } => "bad_volume",
            CaseError::BadLabel { fault, .. } => fault.code(),
            CaseError::Io { .. } => "io_error",
        }
    }

    /// The fragment id the error is about, when known.
    pub fn fragment(&self) -> Option<&str> {
        match self {
            CaseError::UnknownKey { fragment, .. }
            | CaseError::MissingField { fragment, .. }
            | CaseError::BadValue { fragment, .. }
            | CaseError::BadMeshName { fragment, .. }
            | CaseError::BadPoint { fragment, .. }
            | CaseError::NonFinite { fragment, .. }
            | CaseError::LimitExceeded { fragment, .. } => fragment.as_deref(),
            CaseError::DuplicateId { id, .. } => Some(id),
            CaseError::DuplicateMesh { fragment, .. }
            | CaseError::NoFractureLines { fragment, .. }
            | CaseError::TooFewPoints { fragment, .. }
            | CaseError::MissingMesh { fragment, .. }
            | CaseError::BadMesh { fragment, .. }
            | CaseError::LineOffMesh { fragment, .. }
            | CaseError::DuplicateLabel { fragment, .. }
            | CaseError::BadLabel { fragment, .. } => Some(fragment),
            _ => None,
        }
    }

    /// The mesh file (multipart part name) the error is about, when it is about one.
    /// Errors in the manifest itself have a [`CaseError::path`] instead.
    pub fn part(&self) -> Option<&str> {
        match self {
            CaseError::DuplicateMesh { mesh, .. }
            | CaseError::MissingMesh { mesh, .. }
            | CaseError::LineOffMesh { mesh, .. } => Some(mesh),
            CaseError::ExtraPart { part, .. } => Some(part),
            CaseError::LimitExceeded { part, .. } => part.as_deref(),
            CaseError::BadMesh { error, .. } => Some(&error.file),
            CaseError::MissingVolume { volume, .. } | CaseError::BadLabel { volume, .. } => {
                Some(volume)
            }
            CaseError::BadVolume { error } => Some(&error.file),
            _ => None,
        }
    }

    /// The JSON path in the manifest (e.g. `fragments[2].fracture_lines[0].points[5]`), when
    /// the error is about a place in it; empty for the document as a whole.
    pub fn path(&self) -> Option<&str> {
        match self {
            CaseError::BadManifest { path, .. }
            | CaseError::UnknownKey { path, .. }
            | CaseError::MissingField { path, .. }
            | CaseError::BadValue { path, .. }
            | CaseError::BadId { path, .. }
            | CaseError::DuplicateId { path, .. }
            | CaseError::DuplicateMesh { path, .. }
            | CaseError::BadMeshName { path, .. }
            | CaseError::NoFractureLines { path, .. }
            | CaseError::TooFewPoints { path, .. }
            | CaseError::BadPoint { path, .. }
            | CaseError::NonFinite { path, .. }
            | CaseError::LineOffMesh { path, .. }
            | CaseError::BadVolumeName { path, .. }
            | CaseError::DuplicateLabel { path, .. } => Some(path),
            CaseError::BadLabel { path, .. } if !path.is_empty() => Some(path),
            CaseError::BadFormat { .. } => Some("format"),
            CaseError::BadUnits { .. } => Some("units"),
            CaseError::NoFragments => Some("fragments"),
            CaseError::BadParameters { .. } => Some("parameters"),
            _ => None,
        }
    }

    /// The mesh reader's error, for [`CaseError::BadMesh`] (its `kind.code()` refines
    /// `bad_mesh`, its `place` is the line or byte offset).
    pub fn mesh_error(&self) -> Option<&MeshError> {
        match self {
            CaseError::BadMesh { error, .. } => Some(error),
            _ => None,
        }
    }

    /// The volume reader's error, for [`CaseError::BadVolume`] (its `kind.code()` refines
    /// `bad_volume`).
    pub fn volume_error(&self) -> Option<&VolumeError> {
        match self {
            CaseError::BadVolume { error } => Some(error),
            _ => None,
        }
    }

    /// The label of the volume the error is about, when it is about one.
    pub fn label(&self) -> Option<u16> {
        match self {
            CaseError::BadLabel { fault, .. } => Some(fault.label()),
            CaseError::DuplicateLabel { label, .. } => Some(*label),
            _ => None,
        }
    }

    /// The exceeded limit and its value, for [`CaseError::LimitExceeded`].
    pub fn limit(&self) -> Option<(LimitName, u64)> {
        match self {
            CaseError::LimitExceeded { limit, max, .. } => Some((*limit, *max)),
            _ => None,
        }
    }

    /// Whether the fault is the server's configuration or environment rather than the
    /// client's input (the HTTP layer answers 500 rather than 4xx).
    pub fn is_server_fault(&self) -> bool {
        matches!(self, CaseError::BadLimits(_))
    }

    /// Attribute a mesh reader's error to a fragment, keeping limit violations as such.
    pub(crate) fn from_mesh(fragment: &str, error: MeshError) -> CaseError {
        match error.kind {
            MeshErrorKind::LimitExceeded { limit, max } => CaseError::LimitExceeded {
                limit,
                max,
                detail: error.detail,
                fragment: Some(fragment.to_string()),
                place: match error.place {
                    Place::File => String::new(),
                    p => p.to_string(),
                },
                part: Some(error.file),
            },
            _ => CaseError::BadMesh {
                fragment: fragment.to_string(),
                error,
            },
        }
    }
}

impl CaseError {
    /// A volume reader's error as a case error, keeping limit violations as such.
    pub(crate) fn from_volume(error: VolumeError) -> CaseError {
        match error.kind {
            VolumeErrorKind::LimitExceeded { limit, max } => CaseError::LimitExceeded {
                limit,
                max,
                detail: error.detail,
                fragment: None,
                place: error.place,
                part: Some(error.file),
            },
            _ => CaseError::BadVolume { error },
        }
    }
}

pub(crate) const LIMIT_ADVICE_MESH: &str =
    "simplify (decimate) the mesh, or ask the operator to raise the limit";
pub(crate) const LIMIT_ADVICE_CASE: &str =
    "reduce the case (fewer fragments or points), or ask the operator to raise the limit";
