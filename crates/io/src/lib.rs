//! # boneset-io
//!
//! Everything between a client's upload and the engine: the case manifest (`case.json`,
//! `boneset-case/1`), the STL/PLY/OBJ mesh readers, the [`Limits`] that bound a case, and all
//! input validation, producing a [`boneset_engine::Case`] the engine can trust. Also the
//! writers used by the synthetic case generator and the tests.
//!
//! Entry points: [`build_case`] (uploaded bytes), [`load_case_dir`] (a directory),
//! [`read_mesh`], [`parse_manifest`], and the writers [`encode_mesh`], [`write_manifest`],
//! [`write_case_dir`]. Every error is a [`CaseError`] (or a [`MeshError`] from the mesh
//! readers alone) with a stable code, the fragment, the file and the place, for RFC 9457
//! problem documents. Nothing here panics on any input.
//!
//! [`CaseError::kind`] codes: `bad_manifest` (not JSON, not an object, duplicate key),
//! `unknown_key`, `missing_field`, `bad_value`, `bad_format`, `bad_units`, `bad_id`,
//! `duplicate_id`, `duplicate_mesh`, `bad_mesh_name`, `no_fragments`, `no_fracture_lines`,
//! `too_few_points`, `bad_point`, `non_finite`, `bad_parameters`, `limit_exceeded`,
//! `missing_manifest`, `missing_mesh`, `extra_part`, `bad_mesh` (refined by
//! [`MeshErrorKind::code`]: `unknown_format`, `truncated`, `malformed`, `non_finite`,
//! `out_of_range`, `index_out_of_range`, `unsupported`, `empty_mesh`, `zero_area`),
//! `line_off_mesh`, `io_error`, and `bad_limits` (a server misconfiguration, see
//! [`CaseError::is_server_fault`]).

#![warn(missing_docs)]

mod bounded;
mod case;
mod error;
mod json;
mod limits;
mod manifest;
mod mesh;
mod result;
mod study;
mod volume;
mod write;

pub use case::{
    build_case, content_case_id, load_case_dir, write_case_dir, LoadedCase, VolumeSummary,
    LINE_TOLERANCE_MM,
};
pub use error::{CaseError, MeshError, MeshErrorKind, Place};
pub use limits::{
    BadLimits, LimitName, Limits, DEFAULT_MAX_VOLUME_VOXELS, MAX_COORDINATE_MM, MIN_LINE_POINTS,
};
pub use manifest::{
    check_id, check_mesh_name, check_part_name, check_volume_name, parse_manifest, volume_manifest,
    write_manifest, FractureLineSpec, FragmentSpec, Manifest, CASE_FORMAT, CASE_UNITS,
    MANIFEST_FILE, MAX_NAME_CHARS, MESH_EXTENSIONS,
};
pub use mesh::{
    detect_format, read_mesh, read_mesh_file, weld_exact, MeshFormat, MIN_MESH_AREA_MM2,
};
pub use result::{read_result, write_result, ResultError};
pub use study::{check_uid, StudyContext, STUDY_KEYS};
pub use volume::{
    detect_volume_format, is_segmentation, is_volume_name, label_mesh, label_meshes, read_volume,
    LabelFault, LabelStats, LabelVolume, Segment, VolumeError, VolumeErrorKind, VolumeFormat,
    WorldFrame, MAX_EDGE_SHARE, MAX_LABEL_VALUE, MIN_LABEL_MM3, MIN_LABEL_VOXELS,
    SEGMENTATION_STORAGE, VOLUME_EXTENSIONS,
};
pub use write::{encode_mesh, write_mesh};
