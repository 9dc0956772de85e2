//! Labelled volumes (segmentations) as case input: NIfTI-1 (`.nii`, `.nii.gz`) and NRRD
//! (`.nrrd`, `.seg.nrrd`, raw, gzip or ASCII) label maps and DICOM Segmentation objects
//! (`.dcm`, BINARY or FRACTIONAL) read into a [`LabelVolume`], and each label's surface
//! extracted as a fragment [`Mesh`] in the volume's world coordinates ([`label_mesh`]).
//!
//! A SEG's data set is parsed by dicom-object (the dicom-rs family the DICOM export uses);
//! its frames are placed on one slice grid here (see `seg.rs`).
//!
//! The NIfTI header is parsed by the `nifti` crate; the voxels are decoded here, after the
//! dimensions are checked against [`Limits::max_volume_voxels`], so a hostile header cannot
//! make us allocate gigabytes. No maintained Rust crate reads NRRD: that reader is written
//! here, with the same checks, and fuzzed like the mesh readers.

mod dicom_scan;
mod mesher;
mod nifti1;
mod nrrd;
mod seg;

use crate::limits::{limit_detail, LimitName, Limits};
use crate::study::StudyContext;
use boneset_engine::Mesh;
use nalgebra::{Matrix4, Point3, Vector3};
use std::fmt;

pub use mesher::{
    label_mesh, LabelFault, LabelStats, MAX_EDGE_SHARE, MIN_LABEL_MM3, MIN_LABEL_VOXELS,
};

pub use seg::{is_segmentation, SEGMENTATION_STORAGE};

/// Volume file name endings accepted (compared case-insensitively; `.seg.nrrd` is an `.nrrd`;
/// `.dcm` a DICOM SEG).
pub const VOLUME_EXTENSIONS: [&str; 4] = ["nii", "nii.gz", "nrrd", "dcm"];

/// Largest accepted voxel value: labels are stored as `u16` (DICOM SEG segment numbers are
/// too), which also bounds the memory of a volume to 2 bytes per voxel.
pub const MAX_LABEL_VALUE: u16 = u16::MAX;

/// The file formats of labelled volumes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum VolumeFormat {
    /// NIfTI-1 single file (`n+1`), plain or gzip-compressed.
    Nifti1,
    /// NRRD with its data attached (raw, gzip or ASCII encoding).
    Nrrd,
    /// DICOM Segmentation (SEG), BINARY or FRACTIONAL, native pixel data.
    DicomSeg,
}

impl VolumeFormat {
    /// A short human name, e.g. `NIfTI-1`.
    pub fn name(self) -> &'static str {
        match self {
            VolumeFormat::Nifti1 => "NIfTI-1",
            VolumeFormat::Nrrd => "NRRD",
            VolumeFormat::DicomSeg => "DICOM SEG",
        }
    }
}

/// The world frame of a volume's coordinates, which the extracted meshes (and so the
/// reconstruction's transforms) are in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WorldFrame {
    /// +x to the patient's Right, +y Anterior, +z Superior: NIfTI's scanner or template
    /// frame (qform/sform), NRRD `right-anterior-superior`.
    Ras,
    /// +x to the patient's Left, +y Posterior, +z Superior: DICOM patient coordinates (NRRD
    /// `left-posterior-superior`, 3D Slicer's segmentations).
    Lps,
    /// The file gives no anatomical frame (NIfTI without qform and sform, NRRD without
    /// `space` or with another one): the voxel grid's own axes, in mm.
    Unspecified,
}

impl WorldFrame {
    /// The frame's name as documented: `RAS`, `LPS` or `unspecified`.
    pub fn as_str(self) -> &'static str {
        match self {
            WorldFrame::Ras => "RAS",
            WorldFrame::Lps => "LPS",
            WorldFrame::Unspecified => "unspecified",
        }
    }
}

/// A segment described by the file's header (3D Slicer's `SegmentN_*` fields of a
/// `.seg.nrrd`): its voxel value and its name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Segment {
    /// The voxel value of the segment.
    pub label: u16,
    /// The segment's name (`SegmentN_Name`), when given.
    pub name: Option<String>,
}

/// A labelled voxel grid: voxel `(i, j, k)` holds `labels[i + nx * (j + ny * k)]`, 0 is the
/// background, and its centre is at `affine * (i, j, k, 1)` in world mm.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelVolume {
    /// Voxels along i, j, k.
    pub dims: [usize; 3],
    /// Voxel index (of a voxel's centre) to world mm, a 4x4 affine with last row (0, 0, 0, 1).
    pub affine: Matrix4<f64>,
    /// The frame the world coordinates are in.
    pub frame: WorldFrame,
    /// The file's format.
    pub format: VolumeFormat,
    /// The voxel values, i fastest.
    pub labels: Vec<u16>,
    /// Segments named by the header (empty when the format or file has none).
    pub segments: Vec<Segment>,
    /// The source CT's study context, from a DICOM SEG (`None` for NIfTI and NRRD).
    pub study: Option<StudyContext>,
}

impl LabelVolume {
    /// The world position (mm) of a point given in voxel index coordinates.
    pub fn voxel_to_world(&self, ijk: [f64; 3]) -> Point3<f64> {
        let p = self.affine * nalgebra::Vector4::new(ijk[0], ijk[1], ijk[2], 1.0);
        Point3::new(p.x, p.y, p.z)
    }

    /// The voxel spacing along i, j, k, mm (the lengths of the affine's columns).
    pub fn spacing(&self) -> [f64; 3] {
        [0, 1, 2].map(|c| self.affine.fixed_view::<3, 1>(0, c).norm())
    }

    /// The volume of one voxel, mm³.
    pub fn voxel_volume(&self) -> f64 {
        self.affine.fixed_view::<3, 3>(0, 0).determinant().abs()
    }

    /// The non-zero labels present, ascending, with their voxel counts.
    pub fn present_labels(&self) -> Vec<(u16, usize)> {
        let mut counts = vec![0usize; usize::from(MAX_LABEL_VALUE) + 1];
        for &l in &self.labels {
            counts[usize::from(l)] += 1;
        }
        counts
            .iter()
            .enumerate()
            .skip(1)
            .filter(|(_, &c)| c > 0)
            .map(|(l, &c)| (l as u16, c))
            .collect()
    }

    /// The name the header gives the segment of voxel value `label`, if any.
    pub fn segment_name(&self, label: u16) -> Option<&str> {
        self.segments
            .iter()
            .find(|s| s.label == label)
            .and_then(|s| s.name.as_deref())
    }
}

/// What is wrong with a volume file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum VolumeErrorKind {
    /// Neither NIfTI-1 nor NRRD.
    UnknownFormat,
    /// The file (or its compressed data) ends before the voxels its header announces.
    Truncated,
    /// A header that does not parse, or inconsistent fields.
    Malformed,
    /// A valid file using a feature the reader does not support (4D data, a detached data
    /// file, complex voxels, overlapping segment layers, ...).
    Unsupported,
    /// A voxel-to-world transform that is not finite or maps the grid onto a plane.
    BadAffine,
    /// A voxel value that is not a label: negative, fractional, NaN or above
    /// [`MAX_LABEL_VALUE`].
    BadLabelValue,
    /// No voxel is labelled (every voxel is 0), and case.json lists no fragments.
    NoLabels,
    /// A DICOM SEG segment's frames skip slices between its first and last.
    MissingFrames,
    /// Voxels claimed by two segments of a DICOM SEG.
    OverlappingSegments,
    /// A [`Limits`] bound is exceeded.
    LimitExceeded {
        /// The [`Limits`] field.
        limit: LimitName,
        /// Its value.
        max: u64,
    },
    /// The [`Limits`] themselves are unusable.
    BadLimits,
}

impl VolumeErrorKind {
    /// A stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            VolumeErrorKind::UnknownFormat => "unknown_format",
            VolumeErrorKind::Truncated => "truncated",
            VolumeErrorKind::Malformed => "malformed",
            VolumeErrorKind::Unsupported => "unsupported",
            VolumeErrorKind::BadAffine => "bad_affine",
            VolumeErrorKind::BadLabelValue => "bad_label_value",
            VolumeErrorKind::NoLabels => "no_labels",
            VolumeErrorKind::MissingFrames => "missing_frames",
            VolumeErrorKind::OverlappingSegments => "overlapping_segments",
            VolumeErrorKind::LimitExceeded { .. } => "limit_exceeded",
            VolumeErrorKind::BadLimits => "bad_limits",
        }
    }
}

/// A volume file could not be read: which file, where, what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeError {
    /// The file name as given to the reader.
    pub file: String,
    /// Where in the file: a header field, a byte offset or a voxel; empty for the whole file.
    pub place: String,
    /// The category of problem.
    pub kind: VolumeErrorKind,
    /// What is wrong and what to do, for people.
    pub detail: String,
}

impl VolumeError {
    pub(crate) fn new(
        file: &str,
        place: impl Into<String>,
        kind: VolumeErrorKind,
        detail: impl Into<String>,
    ) -> Self {
        VolumeError {
            file: file.to_string(),
            place: place.into(),
            kind,
            detail: detail.into(),
        }
    }
}

impl fmt::Display for VolumeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.place.is_empty() {
            write!(f, "volume `{}`: {}", self.file, self.detail)
        } else {
            write!(f, "volume `{}`, {}: {}", self.file, self.place, self.detail)
        }
    }
}

impl std::error::Error for VolumeError {}

/// Whether `name` ends in a volume extension (`.nii`, `.nii.gz`, `.nrrd`, `.dcm`),
/// case-insensitively.
pub fn is_volume_name(name: &str) -> bool {
    let lower = name.to_ascii_lowercase();
    VOLUME_EXTENSIONS
        .iter()
        .any(|e| lower.len() > e.len() + 1 && lower.ends_with(&format!(".{e}")))
}

/// The format of a volume file from its first bytes, when it is one.
pub fn detect_volume_format(bytes: &[u8]) -> Option<VolumeFormat> {
    if bytes.starts_with(b"NRRD000") {
        return Some(VolumeFormat::Nrrd);
    }
    if seg::looks_like_dicom(bytes) {
        return Some(VolumeFormat::DicomSeg);
    }
    if bytes.starts_with(&[0x1f, 0x8b]) || nifti1::looks_like_nifti(bytes) {
        return Some(VolumeFormat::Nifti1);
    }
    None
}

/// Read a labelled volume from its bytes; `file` names it in errors.
///
/// Checks the file size against [`Limits::max_mesh_bytes`] and the voxel count against
/// [`Limits::max_volume_voxels`] before the voxels are decoded; a gzip stream is read only as
/// far as the header's voxels reach, so a compression bomb costs no more than a valid file.
pub fn read_volume(file: &str, bytes: &[u8], limits: &Limits) -> Result<LabelVolume, VolumeError> {
    limits
        .validate()
        .map_err(|e| VolumeError::new(file, "", VolumeErrorKind::BadLimits, e.to_string()))?;
    if bytes.len() as u64 > limits.max_mesh_bytes {
        return Err(limit_error(
            file,
            "",
            format!("a file of {} bytes", bytes.len()),
            LimitName::MaxMeshBytes,
            limits.max_mesh_bytes,
        ));
    }
    let volume = match detect_volume_format(bytes) {
        Some(VolumeFormat::Nrrd) => nrrd::read(file, bytes, limits)?,
        Some(VolumeFormat::Nifti1) => nifti1::read(file, bytes, limits)?,
        Some(VolumeFormat::DicomSeg) => seg::read(file, bytes, limits)?,
        None => {
            return Err(VolumeError::new(
                file,
                "",
                VolumeErrorKind::UnknownFormat,
                "neither NIfTI-1 (.nii, .nii.gz), NRRD (.nrrd, .seg.nrrd) nor a DICOM file (.dcm, a SEG); export the segmentation as a label map in one of these",
            ))
        }
    };
    check_affine(file, &volume.affine)?;
    Ok(volume)
}

/// The voxel count of `dims` checked against the limit, before anything is allocated.
pub(crate) fn checked_voxels(
    file: &str,
    place: &str,
    dims: [usize; 3],
    limits: &Limits,
) -> Result<usize, VolumeError> {
    if dims.contains(&0) {
        return Err(VolumeError::new(
            file,
            place,
            VolumeErrorKind::Malformed,
            format!(
                "the volume has no voxels (size {} x {} x {})",
                dims[0], dims[1], dims[2]
            ),
        ));
    }
    let n = (dims[0] as u64)
        .checked_mul(dims[1] as u64)
        .and_then(|n| n.checked_mul(dims[2] as u64));
    match n {
        Some(n) if n <= limits.max_volume_voxels => Ok(n as usize),
        _ => Err(limit_error(
            file,
            place,
            format!("{} x {} x {} voxels", dims[0], dims[1], dims[2]),
            LimitName::MaxVolumeVoxels,
            limits.max_volume_voxels,
        )),
    }
}

fn limit_error(file: &str, place: &str, found: String, limit: LimitName, max: u64) -> VolumeError {
    VolumeError::new(
        file,
        place,
        VolumeErrorKind::LimitExceeded { limit, max },
        limit_detail(
            found,
            limit,
            max,
            "crop the volume to the proximal humerus or resample it, or ask the operator to raise the limit",
        ),
    )
}

/// The affine must be finite, affine (last row 0 0 0 1), with voxels of a sensible size.
fn check_affine(file: &str, a: &Matrix4<f64>) -> Result<(), VolumeError> {
    let bad = |why: String| VolumeError::new(file, "", VolumeErrorKind::BadAffine, why);
    if a.iter().any(|x| !x.is_finite()) {
        return Err(bad(
            "the voxel-to-world transform has a NaN or infinite entry".into(),
        ));
    }
    let lin = a.fixed_view::<3, 3>(0, 0);
    for c in 0..3 {
        let len = lin.column(c).norm();
        if !(1e-3..=1e3).contains(&len) {
            return Err(bad(format!(
                "voxel axis {} is {len} mm long; voxel spacing must be between 0.001 and 1000 mm",
                ["i", "j", "k"][c]
            )));
        }
    }
    let cols: [Vector3<f64>; 3] = [0, 1, 2].map(|c| lin.column(c).normalize());
    let vol = cols[0].cross(&cols[1]).dot(&cols[2]).abs();
    if vol < 1e-3 {
        return Err(bad(
            "the voxel axes are (nearly) coplanar: the transform maps the grid onto a plane".into(),
        ));
    }
    if a[(3, 0)] != 0.0 || a[(3, 1)] != 0.0 || a[(3, 2)] != 0.0 || a[(3, 3)] != 1.0 {
        return Err(bad("the transform's last row is not (0, 0, 0, 1)".into()));
    }
    Ok(())
}

/// The surfaces of several labels (see [`label_mesh`]): one pass over the volume for all the
/// labels' boxes, then the labels meshed in parallel; results in the order of `wanted`.
pub fn label_meshes(
    volume: &LabelVolume,
    wanted: &[u16],
) -> Vec<Result<(Mesh, LabelStats), LabelFault>> {
    use rayon::prelude::*;
    let boxes = mesher::label_boxes(volume, wanted);
    wanted
        .par_iter()
        .zip(boxes.par_iter())
        .map(|(&l, b)| mesher::mesh_in_box(volume, l, b))
        .collect()
}
