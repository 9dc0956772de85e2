//! DICOM Segmentation objects (SEG, PS3.3 A.51): BINARY (1 bit per pixel, the frames packed
//! back to back) and FRACTIONAL (8 bits, a voxel is in the segment from half the
//! `MaximumFractionalValue` on), one frame per segment and slice, each placed by its own
//! Plane Position (Patient). The data set is parsed by dicom-object; the grid, the bits and
//! the labels are done here.
//!
//! The grid: the frames' common orientation and pixel spacing, slices along the normal at the
//! `SpacingBetweenSlices` (else the smallest step between frames), from the first frame's
//! slice to the last one's with one empty slice added on either side (a SEG stores no frame
//! where a segment is absent, so those slices are background, and the surfaces close inside
//! the grid). Coordinates are DICOM patient coordinates (LPS, mm): the frame of the source CT
//! named by the Frame of Reference UID, which goes into the case's study with the study,
//! patient and accession attributes.
//!
//! Refused with a clear message: frames at positions off the slice grid or of different
//! orientations, a segment whose frames skip a slice in between (a missing frame), segments
//! that overlap (one label per voxel is what a fragment is), compressed pixel data.

use super::{
    checked_voxels, LabelVolume, Segment, VolumeError, VolumeErrorKind, VolumeFormat, WorldFrame,
};
use crate::limits::Limits;
use crate::study::{parse_study, StudyContext};
use dicom_core::Tag;
use dicom_dictionary_std::tags;
use dicom_object::file::ReadPreamble;
use dicom_object::mem::InMemDicomObject;
use dicom_object::{DefaultDicomObject, OpenFileOptions};
use nalgebra::{Matrix4, Vector3};
use std::borrow::Cow;
use std::collections::BTreeMap;

/// SOP Class UID of the Segmentation Storage IOD.
pub const SEGMENTATION_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.66.4";

/// Transfer syntaxes whose pixel data is native (uncompressed) and little endian, which
/// dicom-object decodes without optional features: implicit and explicit VR little endian.
/// (Explicit big endian is retired, and its OW pixel data would need swapping.)
const NATIVE_SYNTAXES: [&str; 2] = [
    super::dicom_scan::IMPLICIT_LE,
    super::dicom_scan::EXPLICIT_LE,
];

/// Whether bytes look like a DICOM file (Part 10: `DICM` at offset 128, or at 0 when the
/// preamble was left off).
pub(crate) fn looks_like_dicom(bytes: &[u8]) -> bool {
    bytes.get(128..132) == Some(b"DICM") || bytes.starts_with(b"DICM")
}

/// Whether bytes are a DICOM Segmentation (by the file meta's Media Storage SOP Class UID),
/// after the same header walk as the reader: for picking the SEG out of a retrieved series.
pub fn is_segmentation(bytes: &[u8]) -> bool {
    let body = if bytes.get(128..132) == Some(b"DICM") {
        &bytes[128..]
    } else {
        bytes
    };
    if super::dicom_scan::check(body).is_err() {
        return false;
    }
    std::panic::catch_unwind(|| {
        OpenFileOptions::new()
            .read_preamble(ReadPreamble::Never)
            .read_until(tags::PATIENT_NAME)
            .from_reader(body)
            .is_ok_and(|o| {
                o.meta()
                    .media_storage_sop_class_uid()
                    .trim_end_matches('\0')
                    == SEGMENTATION_STORAGE
            })
    })
    .unwrap_or(false)
}

type Obj = InMemDicomObject;

struct Ctx<'a> {
    file: &'a str,
}

impl Ctx<'_> {
    fn err(&self, place: &str, kind: VolumeErrorKind, detail: impl Into<String>) -> VolumeError {
        VolumeError::new(self.file, place, kind, detail)
    }

    fn malformed(&self, place: &str, detail: impl Into<String>) -> VolumeError {
        self.err(place, VolumeErrorKind::Malformed, detail)
    }
}

/// A DICOM tag as `(gggg,eeee)` plus its keyword, for messages.
fn tag_name(tag: Tag, keyword: &str) -> String {
    format!("{keyword} ({:04X},{:04X})", tag.group(), tag.element())
}

fn opt_str(o: &Obj, tag: Tag) -> Option<String> {
    let e = o.element_opt(tag).ok().flatten()?;
    let s = e.to_str().ok()?;
    // Values are padded to even length with a space (text) or NUL (UIDs).
    let s = s.trim_matches(|c: char| c == '\0' || c.is_whitespace());
    (!s.is_empty()).then(|| s.to_string())
}

fn opt_int(o: &Obj, tag: Tag) -> Option<i64> {
    o.element_opt(tag).ok().flatten()?.to_int::<i64>().ok()
}

fn opt_floats(o: &Obj, tag: Tag) -> Option<Vec<f64>> {
    o.element_opt(tag).ok().flatten()?.to_multi_float64().ok()
}

fn items(o: &Obj, tag: Tag) -> &[Obj] {
    match o.element_opt(tag) {
        Ok(Some(e)) => e.items().unwrap_or(&[]),
        _ => &[],
    }
}

fn first_item(o: &Obj, tag: Tag) -> Option<&Obj> {
    items(o, tag).first()
}

/// A functional group macro's attribute: the frame's own group, else the shared one.
fn group_attr<'o>(frame: Option<&'o Obj>, shared: Option<&'o Obj>, seq: Tag) -> Option<&'o Obj> {
    frame
        .and_then(|f| first_item(f, seq))
        .or_else(|| shared.and_then(|s| first_item(s, seq)))
}

/// The integer attribute `tag`, required and in `range`.
fn req_int(
    c: &Ctx,
    o: &Obj,
    tag: Tag,
    keyword: &str,
    range: std::ops::RangeInclusive<i64>,
) -> Result<i64, VolumeError> {
    let name = tag_name(tag, keyword);
    let v = opt_int(o, tag).ok_or_else(|| {
        c.malformed(
            &name,
            "is missing or not an integer; a Segmentation must have it",
        )
    })?;
    if !range.contains(&v) {
        return Err(c.malformed(
            &name,
            format!("is {v}, expected {} to {}", range.start(), range.end()),
        ));
    }
    Ok(v)
}

/// Read a DICOM SEG into a label volume (segment numbers as labels).
pub(crate) fn read(file: &str, bytes: &[u8], limits: &Limits) -> Result<LabelVolume, VolumeError> {
    let c = Ctx { file };
    let obj = parse_dataset(&c, bytes)?;
    let obj: &Obj = &obj;
    let pixels = PixelFormat::read(&c, obj)?;
    let segments = read_segments(&c, obj)?;
    let stack = read_frames(&c, obj, pixels.frames, &segments)?;
    let grid = SliceGrid::of(&c, &stack)?;
    check_missing_frames(&c, &stack.placed, &grid)?;
    // One empty slice before and after the stack (see the module doc).
    let dims = [pixels.cols, pixels.rows, grid.slices.saturating_add(2)];
    let total = checked_voxels(file, "Rows x Columns x slices", dims, limits)?;
    let data = pixel_data(&c, obj, &pixels)?;
    let labels = place_frames(&c, &stack.placed, &grid.slice_of, &data, &pixels, total)?;
    Ok(LabelVolume {
        dims,
        affine: grid.affine(),
        frame: WorldFrame::Lps,
        format: VolumeFormat::DicomSeg,
        labels,
        segments,
        study: Some(study(&c, obj)?),
    })
}

/// The SEG's data set, parsed only once the structure walk has vouched for it and its
/// transfer syntax is one whose pixel data can be read here, and only if it is a
/// Segmentation at all.
fn parse_dataset(c: &Ctx, bytes: &[u8]) -> Result<DefaultDicomObject, VolumeError> {
    let body = if bytes.get(128..132) == Some(b"DICM") {
        &bytes[128..]
    } else {
        bytes
    };
    // The element lengths and nesting are checked before dicom-object parses (see
    // dicom_scan), and the transfer syntax is known before any value is read.
    let ts = super::dicom_scan::check(body)
        .map_err(|why| c.malformed("", format!("not a readable DICOM file: {why}")))?;
    if !NATIVE_SYNTAXES.contains(&ts.as_str()) {
        return Err(c.err(
            "transfer syntax",
            VolumeErrorKind::Unsupported,
            format!(
                "the pixel data is in transfer syntax {ts} (compressed, deflated or big endian); store the SEG uncompressed (Explicit VR Little Endian, 1.2.840.10008.1.2.1)"
            ),
        ));
    }
    // A panic inside the parser on a file that passed the walk is a malformed file here,
    // not a failed request.
    let parsed = std::panic::catch_unwind(|| {
        OpenFileOptions::new()
            .read_preamble(ReadPreamble::Never)
            .from_reader(body)
    });
    let obj = match parsed {
        Ok(Ok(o)) => o,
        Ok(Err(e)) => {
            return Err(c.malformed(
                "",
                format!("not a readable DICOM file: {}", first_line(&e.to_string())),
            ))
        }
        Err(_) => {
            return Err(c.malformed(
                "",
                "not a readable DICOM file (the parser gave up on its structure)",
            ))
        }
    };
    check_sop_class(c, &obj)?;
    Ok(obj)
}

/// Refuses any DICOM object but a Segmentation: a CT series sent in its place would
/// otherwise fail later with a message about missing SEG attributes.
fn check_sop_class(c: &Ctx, obj: &DefaultDicomObject) -> Result<(), VolumeError> {
    let sop_class = opt_str(obj, tags::SOP_CLASS_UID).unwrap_or_else(|| {
        obj.meta()
            .media_storage_sop_class_uid()
            .trim_end_matches('\0')
            .to_string()
    });
    if sop_class != SEGMENTATION_STORAGE {
        return Err(c.err(
            &tag_name(tags::SOP_CLASS_UID, "SOPClassUID"),
            VolumeErrorKind::Unsupported,
            format!(
                "the DICOM object is of SOP class {sop_class}, not Segmentation Storage ({SEGMENTATION_STORAGE}); send the segmentation (SEG), not the images"
            ),
        ));
    }
    Ok(())
}

/// How the frames' pixels are stored: the frame size, the frame count and, for a
/// FRACTIONAL SEG, the value that means fully inside (BINARY has one bit per pixel).
struct PixelFormat {
    rows: usize,
    cols: usize,
    frames: usize,
    fractional_max: Option<u32>,
}

impl PixelFormat {
    /// The image pixel attributes, each checked to its range before anything is sized by it.
    fn read(c: &Ctx, obj: &Obj) -> Result<Self, VolumeError> {
        let seg_type = opt_str(obj, tags::SEGMENTATION_TYPE).unwrap_or_default();
        let rows = req_int(c, obj, tags::ROWS, "Rows", 1..=65535)? as usize;
        let cols = req_int(c, obj, tags::COLUMNS, "Columns", 1..=65535)? as usize;
        let frames = req_int(
            c,
            obj,
            tags::NUMBER_OF_FRAMES,
            "NumberOfFrames",
            1..=i64::from(i32::MAX),
        )? as usize;
        let bits = req_int(c, obj, tags::BITS_ALLOCATED, "BitsAllocated", 1..=64)?;
        let fractional_max = fractional_max(c, obj, &seg_type, bits)?;
        Ok(PixelFormat {
            rows,
            cols,
            frames,
            fractional_max,
        })
    }

    /// Pixels in one frame.
    fn frame_pixels(&self) -> usize {
        self.rows * self.cols
    }
}

/// The fully-inside value of a FRACTIONAL SEG (`None` for BINARY), after checking that the
/// segmentation type is one read here and its bit depth the one that type has.
fn fractional_max(
    c: &Ctx,
    obj: &Obj,
    seg_type: &str,
    bits: i64,
) -> Result<Option<u32>, VolumeError> {
    match (seg_type, bits) {
        ("BINARY", 1) => Ok(None),
        ("FRACTIONAL", 8) => {
            let m = req_int(
                c,
                obj,
                tags::MAXIMUM_FRACTIONAL_VALUE,
                "MaximumFractionalValue",
                1..=255,
            )?;
            Ok(Some(m as u32))
        }
        ("BINARY" | "FRACTIONAL", b) => Err(c.malformed(
            &tag_name(tags::BITS_ALLOCATED, "BitsAllocated"),
            format!("is {b} for a {seg_type} segmentation; BINARY has 1 bit, FRACTIONAL 8"),
        )),
        (other, _) => Err(c.err(
            &tag_name(tags::SEGMENTATION_TYPE, "SegmentationType"),
            VolumeErrorKind::Unsupported,
            format!(
                "is {:?}; BINARY and FRACTIONAL segmentations are read (LABELMAP is not)",
                other
            ),
        )),
    }
}

/// The segments the SEG describes, in its order: their numbers become the volume's labels.
fn read_segments(c: &Ctx, obj: &Obj) -> Result<Vec<Segment>, VolumeError> {
    let mut segments = Vec::new();
    for (n, item) in items(obj, tags::SEGMENT_SEQUENCE).iter().enumerate() {
        let place = format!("SegmentSequence item {}", n + 1);
        let number = opt_int(item, tags::SEGMENT_NUMBER)
            .filter(|v| (1..=i64::from(u16::MAX)).contains(v))
            .ok_or_else(|| {
                c.malformed(
                    &place,
                    "SegmentNumber (0062,0004) is missing or not 1-65535",
                )
            })? as u16;
        if segments.iter().any(|s: &Segment| s.label == number) {
            return Err(c.malformed(&place, format!("segment number {number} is used twice")));
        }
        segments.push(Segment {
            label: number,
            name: opt_str(item, tags::SEGMENT_LABEL),
        });
    }
    if segments.is_empty() {
        return Err(c.malformed(
            &tag_name(tags::SEGMENT_SEQUENCE, "SegmentSequence"),
            "is missing or empty: the SEG describes no segments",
        ));
    }
    Ok(segments)
}

/// The frames' geometry as read so far: the orientation, pixel spacing and slice spacing
/// every frame must share (from the first frame that gives them), and each frame's position
/// and segment.
#[derive(Default)]
struct FrameStack {
    orientation: Option<[f64; 6]>,
    spacing: Option<[f64; 2]>,
    between: Option<f64>,
    placed: Vec<(Vector3<f64>, u16)>,
}

/// The geometry of every frame, from its functional groups (its own, else the shared ones).
fn read_frames(
    c: &Ctx,
    obj: &Obj,
    frames: usize,
    segments: &[Segment],
) -> Result<FrameStack, VolumeError> {
    let shared = first_item(obj, tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE);
    let per_frame = items(obj, tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE);
    if per_frame.len() != frames {
        return Err(c.malformed(
            &tag_name(
                tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE,
                "PerFrameFunctionalGroupsSequence",
            ),
            format!(
                "has {} items for {frames} frames (NumberOfFrames); each frame needs its own",
                per_frame.len()
            ),
        ));
    }
    let mut stack = FrameStack {
        placed: Vec::with_capacity(frames),
        ..FrameStack::default()
    };
    for (f, group) in per_frame.iter().enumerate() {
        stack.add(c, &format!("frame {}", f + 1), group, shared, segments)?;
    }
    Ok(stack)
}

impl FrameStack {
    /// Adds one frame, refusing it as soon as one of its attributes is missing or breaks
    /// the single grid (in the order they are read, which fixes which fault is reported).
    fn add(
        &mut self,
        c: &Ctx,
        place: &str,
        group: &Obj,
        shared: Option<&Obj>,
        segments: &[Segment],
    ) -> Result<(), VolumeError> {
        let o = frame_orientation(c, place, group, shared)?;
        match self.orientation {
            None => self.orientation = Some(o),
            Some(first) if first.iter().zip(o).all(|(a, b)| (a - b).abs() < 1e-4) => {}
            Some(_) => {
                return Err(c.err(
                    place,
                    VolumeErrorKind::Unsupported,
                    "its ImageOrientationPatient differs from frame 1's: the frames are not one stack of parallel slices",
                ))
            }
        }
        let measures = group_attr(Some(group), shared, tags::PIXEL_MEASURES_SEQUENCE);
        let ps = frame_pixel_spacing(c, place, measures)?;
        match self.spacing {
            None => self.spacing = Some(ps),
            Some(s) if (s[0] - ps[0]).abs() < 1e-4 && (s[1] - ps[1]).abs() < 1e-4 => {}
            Some(_) => {
                return Err(c.err(
                    place,
                    VolumeErrorKind::Unsupported,
                    "its PixelSpacing differs from frame 1's: the frames are not one voxel grid",
                ))
            }
        }
        if self.between.is_none() {
            self.between = spacing_between_slices(measures);
        }
        let position = frame_position(c, place, group)?;
        let label = frame_segment(c, place, group, segments)?;
        self.placed.push((position, label));
        Ok(())
    }
}

/// A frame's ImageOrientationPatient: the row and column directions of its plane.
fn frame_orientation(
    c: &Ctx,
    place: &str,
    group: &Obj,
    shared: Option<&Obj>,
) -> Result<[f64; 6], VolumeError> {
    let o = group_attr(Some(group), shared, tags::PLANE_ORIENTATION_SEQUENCE)
        .and_then(|i| opt_floats(i, tags::IMAGE_ORIENTATION_PATIENT))
        .filter(|v| v.len() == 6 && v.iter().all(|x| x.is_finite()))
        .ok_or_else(|| {
            c.malformed(place, "has no ImageOrientationPatient (0020,0037) of 6 numbers in a Plane Orientation (Patient) functional group")
        })?;
    Ok([o[0], o[1], o[2], o[3], o[4], o[5]])
}

/// A frame's PixelSpacing (between rows, between columns), from its Pixel Measures group.
fn frame_pixel_spacing(
    c: &Ctx,
    place: &str,
    measures: Option<&Obj>,
) -> Result<[f64; 2], VolumeError> {
    let ps = measures
        .and_then(|i| opt_floats(i, tags::PIXEL_SPACING))
        .filter(|v| v.len() == 2 && v.iter().all(|x| x.is_finite() && *x > 0.0))
        .ok_or_else(|| {
            c.malformed(place, "has no PixelSpacing (0028,0030) of 2 positive numbers in a Pixel Measures functional group")
        })?;
    Ok([ps[0], ps[1]])
}

/// The SpacingBetweenSlices a Pixel Measures group gives, if it is usable; it is optional,
/// and without it the step is taken from the frames.
fn spacing_between_slices(measures: Option<&Obj>) -> Option<f64> {
    measures
        .and_then(|i| opt_floats(i, tags::SPACING_BETWEEN_SLICES))
        .and_then(|v| v.first().copied())
        // Voxels between 1 µm and 1 m, as check_affine wants.
        .filter(|x| (1e-3..=1e3).contains(x))
}

/// A frame's ImagePositionPatient: only the frame's own group places it.
fn frame_position(c: &Ctx, place: &str, group: &Obj) -> Result<Vector3<f64>, VolumeError> {
    let position = first_item(group, tags::PLANE_POSITION_SEQUENCE)
        .and_then(|i| opt_floats(i, tags::IMAGE_POSITION_PATIENT))
        .filter(|v| v.len() == 3 && v.iter().all(|x| x.is_finite() && x.abs() < 1e6))
        .ok_or_else(|| {
            c.malformed(place, "has no ImagePositionPatient (0020,0032) of 3 numbers in its Plane Position (Patient) functional group")
        })?;
    Ok(Vector3::new(position[0], position[1], position[2]))
}

/// The label of the segment a frame belongs to, which the SegmentSequence must describe.
fn frame_segment(
    c: &Ctx,
    place: &str,
    group: &Obj,
    segments: &[Segment],
) -> Result<u16, VolumeError> {
    let segment = first_item(group, tags::SEGMENT_IDENTIFICATION_SEQUENCE)
        .and_then(|i| opt_int(i, tags::REFERENCED_SEGMENT_NUMBER))
        .ok_or_else(|| {
            c.malformed(place, "has no ReferencedSegmentNumber (0062,000B) in its Segment Identification functional group")
        })?;
    segments
        .iter()
        .find(|s| i64::from(s.label) == segment)
        .map(|s| s.label)
        .ok_or_else(|| {
            c.malformed(
                place,
                format!("refers to segment {segment}, which the SegmentSequence does not describe"),
            )
        })
}

/// The one slice grid all frames lie on: its axes and spacings, where the stack starts, and
/// which slice of the stack each frame is.
struct SliceGrid {
    r: Vector3<f64>,
    cdir: Vector3<f64>,
    n: Vector3<f64>,
    row_spacing: f64,
    col_spacing: f64,
    step: f64,
    first_depth: f64,
    origin0: Vector3<f64>,
    slice_of: Vec<usize>,
    slices: usize,
}

impl SliceGrid {
    /// Puts the frames on slices along the plane normal, refusing frames off the grid.
    fn of(c: &Ctx, stack: &FrameStack) -> Result<Self, VolumeError> {
        let o = stack.orientation.unwrap_or_default();
        let [row_spacing, col_spacing] = stack.spacing.unwrap_or([1.0, 1.0]);
        let (r, cdir, n) = slice_axes(c, o)?;
        let depth: Vec<f64> = stack.placed.iter().map(|(p, _)| p.dot(&n)).collect();
        let mut levels: Vec<f64> = depth.clone();
        levels.sort_by(f64::total_cmp);
        levels.dedup_by(|a, b| (*a - *b).abs() < 1e-3);
        let step = slice_step(&levels, stack.between, row_spacing.min(col_spacing));
        let first_depth = levels[0];
        let tolerance = (0.01 * step).max(0.01);
        let slice_of = slice_indices(c, &depth, first_depth, step, tolerance)?;
        let origin0 = in_plane_origin(
            c,
            &stack.placed,
            &depth,
            n,
            first_depth,
            tolerance.max(0.01 * row_spacing.min(col_spacing)),
        )?;
        // Saturating: a stack absurdly deep is refused by the voxel limit, not overflowed.
        let slices = slice_of
            .iter()
            .max()
            .copied()
            .unwrap_or(0)
            .saturating_add(1);
        Ok(SliceGrid {
            r,
            cdir,
            n,
            row_spacing,
            col_spacing,
            step,
            first_depth,
            origin0,
            slice_of,
            slices,
        })
    }

    /// Voxel (i, j, k) = column i, row j of slice k - 1 of the stack.
    fn affine(&self) -> Matrix4<f64> {
        let mut affine = Matrix4::identity();
        let origin = self.origin0 - self.n * self.step;
        for a in 0..3 {
            affine[(a, 0)] = self.r[a] * self.col_spacing;
            affine[(a, 1)] = self.cdir[a] * self.row_spacing;
            affine[(a, 2)] = self.n[a] * self.step;
            affine[(a, 3)] = origin[a];
        }
        affine
    }
}

/// The row direction, column direction and slice normal of the frames.
type SliceAxes = (Vector3<f64>, Vector3<f64>, Vector3<f64>);

/// The frames' row and column directions and the normal they span; the directions must be
/// two orthogonal unit vectors for the voxels to be boxes.
fn slice_axes(c: &Ctx, o: [f64; 6]) -> Result<SliceAxes, VolumeError> {
    let r = Vector3::new(o[0], o[1], o[2]);
    let cdir = Vector3::new(o[3], o[4], o[5]);
    if (r.norm() - 1.0).abs() > 1e-3
        || (cdir.norm() - 1.0).abs() > 1e-3
        || r.dot(&cdir).abs() > 1e-3
    {
        return Err(c.err(
            &tag_name(tags::IMAGE_ORIENTATION_PATIENT, "ImageOrientationPatient"),
            VolumeErrorKind::BadAffine,
            "the row and column directions are not two orthogonal unit vectors",
        ));
    }
    let r = r.normalize();
    let cdir = cdir.normalize();
    let n = r.cross(&cdir);
    Ok((r, cdir, n))
}

/// The distance between slices: the SEG's SpacingBetweenSlices, else the smallest step
/// between the frames' distinct planes (`levels`, sorted).
fn slice_step(levels: &[f64], between: Option<f64>, in_plane_spacing: f64) -> f64 {
    let step = match between {
        Some(s) => s,
        None => levels
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(f64::INFINITY, f64::min),
    };
    // A single slice has no spacing of its own: the in-plane spacing stands in (a one-slice
    // segment is refused as noise or flat later, by the mesher).
    if step.is_finite() && step > 1e-3 {
        step
    } else {
        in_plane_spacing
    }
}

/// The slice of the stack each frame is on, from its depth along the normal; a frame
/// between two slices is refused.
fn slice_indices(
    c: &Ctx,
    depth: &[f64],
    first_depth: f64,
    step: f64,
    tolerance: f64,
) -> Result<Vec<usize>, VolumeError> {
    let mut slice_of = Vec::with_capacity(depth.len());
    for (f, d) in depth.iter().enumerate() {
        let k = (d - first_depth) / step;
        if (k - k.round()).abs() * step > tolerance {
            return Err(c.malformed(
                &format!("frame {}", f + 1),
                format!(
                    "its plane lies {:.3} mm along the normal from frame stack's first plane, not a multiple of the slice spacing {step:.3} mm: the frames are not on one slice grid",
                    d - first_depth
                ),
            ));
        }
        slice_of.push(k.round() as usize);
    }
    Ok(slice_of)
}

/// The first slice's origin, which every frame's in-plane origin must match (one grid, not
/// shifted tiles).
fn in_plane_origin(
    c: &Ctx,
    placed: &[(Vector3<f64>, u16)],
    depth: &[f64],
    n: Vector3<f64>,
    first_depth: f64,
    tolerance: f64,
) -> Result<Vector3<f64>, VolumeError> {
    let origin0 = placed
        .iter()
        .zip(depth)
        .map(|((p, _), d)| p - n * (d - first_depth))
        .next()
        .unwrap_or_default();
    for (f, ((p, _), d)) in placed.iter().zip(depth).enumerate() {
        let inplane = p - n * (d - first_depth) - origin0;
        if inplane.norm() > tolerance {
            return Err(c.err(
                &format!("frame {}", f + 1),
                VolumeErrorKind::Unsupported,
                format!(
                    "its ImagePositionPatient is shifted {:.3} mm within the slice plane from frame 1's: the frames are not one voxel grid",
                    inplane.norm()
                ),
            ));
        }
    }
    Ok(origin0)
}

/// Missing frames: a segment's frames must cover every slice between its first and last,
/// since a SEG leaves out only the slices where a segment is absent altogether.
fn check_missing_frames(
    c: &Ctx,
    placed: &[(Vector3<f64>, u16)],
    grid: &SliceGrid,
) -> Result<(), VolumeError> {
    let mut per_segment: BTreeMap<u16, Vec<usize>> = BTreeMap::new();
    for ((_, label), &k) in placed.iter().zip(&grid.slice_of) {
        per_segment.entry(*label).or_default().push(k);
    }
    for (label, ks) in per_segment.iter_mut() {
        ks.sort_unstable();
        ks.dedup();
        if let Some(w) = ks.windows(2).find(|w| w[1] > w[0] + 1) {
            let at = grid.first_depth + grid.step * (w[0] + 1) as f64;
            return Err(c.err(
                &format!("segment {label}"),
                VolumeErrorKind::MissingFrames,
                format!(
                    "has frames on slices {} and {} of the stack but none on the {} between them (the first at {at:.2} mm along the normal): a frame is missing; store the SEG with all its frames",
                    w[0], w[1], w[1] - w[0] - 1
                ),
            ));
        }
    }
    Ok(())
}

/// The native pixel data, checked to hold every frame before a bit of it is decoded.
fn pixel_data<'o>(
    c: &Ctx,
    obj: &'o Obj,
    pixels: &PixelFormat,
) -> Result<Cow<'o, [u8]>, VolumeError> {
    let frame_pixels = pixels.frame_pixels();
    let pixel_bits = frame_pixels as u64
        * pixels.frames as u64
        * if pixels.fractional_max.is_some() {
            8
        } else {
            1
        };
    let pixel_data = obj
        .element_opt(tags::PIXEL_DATA)
        .ok()
        .flatten()
        .ok_or_else(|| c.malformed(&tag_name(tags::PIXEL_DATA, "PixelData"), "is missing"))?;
    if pixel_data.value().fragments().is_some() {
        return Err(c.err(
            &tag_name(tags::PIXEL_DATA, "PixelData"),
            VolumeErrorKind::Unsupported,
            "is encapsulated (compressed); store the SEG uncompressed",
        ));
    }
    let data = pixel_data.to_bytes().map_err(|_| {
        c.malformed(
            &tag_name(tags::PIXEL_DATA, "PixelData"),
            "cannot be read as bytes",
        )
    })?;
    if (data.len() as u64) < pixel_bits.div_ceil(8) {
        return Err(c.err(
            &tag_name(tags::PIXEL_DATA, "PixelData"),
            VolumeErrorKind::Truncated,
            format!(
                "holds {} bytes, {} frames of {} x {} need {}",
                data.len(),
                pixels.frames,
                pixels.rows,
                pixels.cols,
                pixel_bits.div_ceil(8)
            ),
        ));
    }
    Ok(data)
}

/// The label map: each frame's inside pixels written into its slice (after the empty first
/// slice) with its segment's label, refusing segments that claim the same voxels.
fn place_frames(
    c: &Ctx,
    placed: &[(Vector3<f64>, u16)],
    slice_of: &[usize],
    data: &[u8],
    pixels: &PixelFormat,
    total: usize,
) -> Result<Vec<u16>, VolumeError> {
    let frame_pixels = pixels.frame_pixels();
    let mut labels = vec![0u16; total];
    // (segment, segment) -> voxels both claim.
    let mut overlaps: BTreeMap<(u16, u16), usize> = BTreeMap::new();
    for (f, ((_, label), &k)) in placed.iter().zip(slice_of).enumerate() {
        let slab = &mut labels[(k + 1) * frame_pixels..(k + 2) * frame_pixels];
        let base = f * frame_pixels;
        for (p, voxel) in slab.iter_mut().enumerate() {
            if !is_inside(data, pixels.fractional_max, base + p) {
                continue;
            }
            if *voxel != 0 && *voxel != *label {
                let pair = ((*voxel).min(*label), (*voxel).max(*label));
                *overlaps.entry(pair).or_default() += 1;
            } else {
                *voxel = *label;
            }
        }
    }
    check_overlaps(c, &overlaps)?;
    Ok(labels)
}

/// Whether pixel `index` of the frames is in its segment: its bit set (BINARY), or at least
/// half the fully-inside value (FRACTIONAL).
#[inline]
fn is_inside(data: &[u8], fractional_max: Option<u32>, index: usize) -> bool {
    match fractional_max {
        None => data[index / 8] >> (index % 8) & 1 == 1,
        Some(max) => {
            let v = u32::from(data[index]);
            v > 0 && 2 * v >= max
        }
    }
}

/// Refuses overlapping segments, naming the pair that shares the most voxels: one label per
/// voxel is what a fragment is.
fn check_overlaps(c: &Ctx, overlaps: &BTreeMap<(u16, u16), usize>) -> Result<(), VolumeError> {
    if let Some((&(a, b), &count)) = overlaps.iter().max_by_key(|(_, &n)| n) {
        return Err(c.err(
            &format!("segments {a} and {b}"),
            VolumeErrorKind::OverlappingSegments,
            format!(
                "{count} voxels belong to both segments{}: a fragment's voxels are its own; export the segmentation with segments that do not overlap",
                if overlaps.len() > 1 {
                    format!(" ({} pairs of segments overlap)", overlaps.len())
                } else {
                    String::new()
                }
            ),
        ));
    }
    Ok(())
}

/// The study context of the SEG: its study, frame of reference, patient and accession
/// attributes, checked as a manifest's `study` is (their values are never repeated).
fn study(c: &Ctx, obj: &Obj) -> Result<StudyContext, VolumeError> {
    let mut m = serde_json::Map::new();
    let mut put = |key: &str, v: Option<String>| {
        if let Some(v) = v {
            m.insert(key.to_string(), serde_json::Value::String(v));
        }
    };
    put("study_instance_uid", opt_str(obj, tags::STUDY_INSTANCE_UID));
    put(
        "frame_of_reference_uid",
        opt_str(obj, tags::FRAME_OF_REFERENCE_UID),
    );
    put("patient_id", opt_str(obj, tags::PATIENT_ID));
    // A person name's first component group is its alphabetic form, which is what the
    // export writes back; ideographic and phonetic groups follow `=`.
    put(
        "patient_name",
        opt_str(obj, tags::PATIENT_NAME)
            .and_then(|n| {
                n.split('=')
                    .next()
                    .map(|s| s.trim_end_matches('^').to_string())
            })
            .filter(|n| !n.is_empty()),
    );
    put("accession_number", opt_str(obj, tags::ACCESSION_NUMBER));
    put(
        "study_date",
        opt_str(obj, tags::STUDY_DATE).map(|d| {
            if d.len() == 8 && d.bytes().all(|b| b.is_ascii_digit()) {
                format!("{}-{}-{}", &d[0..4], &d[4..6], &d[6..8])
            } else {
                d
            }
        }),
    );
    parse_study(serde_json::Value::Object(m)).map_err(|e| {
        c.malformed(
            "study attributes",
            format!("{e}; the SEG's attribute cannot be used for the case's study (give `study` in case.json to override it)"),
        )
    })
}

fn first_line(s: &str) -> &str {
    s.lines().next().unwrap_or("")
}
