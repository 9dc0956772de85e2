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
use dicom_object::OpenFileOptions;
use nalgebra::{Matrix4, Vector3};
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
    let sop_class = opt_str(&obj, tags::SOP_CLASS_UID).unwrap_or_else(|| {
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
    let obj: &Obj = &obj;

    let seg_type = opt_str(obj, tags::SEGMENTATION_TYPE).unwrap_or_default();
    let rows = req_int(&c, obj, tags::ROWS, "Rows", 1..=65535)? as usize;
    let cols = req_int(&c, obj, tags::COLUMNS, "Columns", 1..=65535)? as usize;
    let frames = req_int(
        &c,
        obj,
        tags::NUMBER_OF_FRAMES,
        "NumberOfFrames",
        1..=i64::from(i32::MAX),
    )? as usize;
    let bits = req_int(&c, obj, tags::BITS_ALLOCATED, "BitsAllocated", 1..=64)?;
    let fractional_max = match (seg_type.as_str(), bits) {
        ("BINARY", 1) => None,
        ("FRACTIONAL", 8) => {
            let m = req_int(
                &c,
                obj,
                tags::MAXIMUM_FRACTIONAL_VALUE,
                "MaximumFractionalValue",
                1..=255,
            )?;
            Some(m as u32)
        }
        ("BINARY" | "FRACTIONAL", b) => {
            return Err(c.malformed(
                &tag_name(tags::BITS_ALLOCATED, "BitsAllocated"),
                format!("is {b} for a {seg_type} segmentation; BINARY has 1 bit, FRACTIONAL 8"),
            ))
        }
        (other, _) => {
            return Err(c.err(
                &tag_name(tags::SEGMENTATION_TYPE, "SegmentationType"),
                VolumeErrorKind::Unsupported,
                format!(
                    "is {:?}; BINARY and FRACTIONAL segmentations are read (LABELMAP is not)",
                    other
                ),
            ))
        }
    };

    // The segments: number -> label.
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

    // Geometry of every frame.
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
    let mut orientation: Option<[f64; 6]> = None;
    let mut spacing: Option<[f64; 2]> = None;
    let mut between: Option<f64> = None;
    let mut placed = Vec::with_capacity(frames);
    for (f, group) in per_frame.iter().enumerate() {
        let place = format!("frame {}", f + 1);
        let o = group_attr(Some(group), shared, tags::PLANE_ORIENTATION_SEQUENCE)
            .and_then(|i| opt_floats(i, tags::IMAGE_ORIENTATION_PATIENT))
            .filter(|v| v.len() == 6 && v.iter().all(|x| x.is_finite()))
            .ok_or_else(|| {
                c.malformed(&place, "has no ImageOrientationPatient (0020,0037) of 6 numbers in a Plane Orientation (Patient) functional group")
            })?;
        let o = [o[0], o[1], o[2], o[3], o[4], o[5]];
        match orientation {
            None => orientation = Some(o),
            Some(first) if first.iter().zip(o).all(|(a, b)| (a - b).abs() < 1e-4) => {}
            Some(_) => {
                return Err(c.err(
                    &place,
                    VolumeErrorKind::Unsupported,
                    "its ImageOrientationPatient differs from frame 1's: the frames are not one stack of parallel slices",
                ))
            }
        }
        let measures = group_attr(Some(group), shared, tags::PIXEL_MEASURES_SEQUENCE);
        let ps = measures
            .and_then(|i| opt_floats(i, tags::PIXEL_SPACING))
            .filter(|v| v.len() == 2 && v.iter().all(|x| x.is_finite() && *x > 0.0))
            .ok_or_else(|| {
                c.malformed(&place, "has no PixelSpacing (0028,0030) of 2 positive numbers in a Pixel Measures functional group")
            })?;
        match spacing {
            None => spacing = Some([ps[0], ps[1]]),
            Some(s) if (s[0] - ps[0]).abs() < 1e-4 && (s[1] - ps[1]).abs() < 1e-4 => {}
            Some(_) => {
                return Err(c.err(
                    &place,
                    VolumeErrorKind::Unsupported,
                    "its PixelSpacing differs from frame 1's: the frames are not one voxel grid",
                ))
            }
        }
        if between.is_none() {
            between = measures
                .and_then(|i| opt_floats(i, tags::SPACING_BETWEEN_SLICES))
                .and_then(|v| v.first().copied())
                // Voxels between 1 µm and 1 m, as check_affine wants; others are ignored
                // and the step is taken from the frames.
                .filter(|x| (1e-3..=1e3).contains(x));
        }
        let position = first_item(group, tags::PLANE_POSITION_SEQUENCE)
            .and_then(|i| opt_floats(i, tags::IMAGE_POSITION_PATIENT))
            .filter(|v| v.len() == 3 && v.iter().all(|x| x.is_finite() && x.abs() < 1e6))
            .ok_or_else(|| {
                c.malformed(&place, "has no ImagePositionPatient (0020,0032) of 3 numbers in its Plane Position (Patient) functional group")
            })?;
        let segment = first_item(group, tags::SEGMENT_IDENTIFICATION_SEQUENCE)
            .and_then(|i| opt_int(i, tags::REFERENCED_SEGMENT_NUMBER))
            .ok_or_else(|| {
                c.malformed(&place, "has no ReferencedSegmentNumber (0062,000B) in its Segment Identification functional group")
            })?;
        let Some(label) = segments
            .iter()
            .find(|s| i64::from(s.label) == segment)
            .map(|s| s.label)
        else {
            return Err(c.malformed(
                &place,
                format!("refers to segment {segment}, which the SegmentSequence does not describe"),
            ));
        };
        placed.push((Vector3::new(position[0], position[1], position[2]), label));
    }
    let o = orientation.unwrap_or_default();
    let [row_spacing, col_spacing] = spacing.unwrap_or([1.0, 1.0]);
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

    // Slices along the normal.
    let depth: Vec<f64> = placed.iter().map(|(p, _)| p.dot(&n)).collect();
    let mut levels: Vec<f64> = depth.clone();
    levels.sort_by(f64::total_cmp);
    levels.dedup_by(|a, b| (*a - *b).abs() < 1e-3);
    let step = match between {
        Some(s) => s,
        None => levels
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(f64::INFINITY, f64::min),
    };
    // A single slice has no spacing of its own: the in-plane spacing stands in (a one-slice
    // segment is refused as noise or flat later, by the mesher).
    let step = if step.is_finite() && step > 1e-3 {
        step
    } else {
        row_spacing.min(col_spacing)
    };
    let first_depth = levels[0];
    let tolerance = (0.01 * step).max(0.01);
    let mut slice_of = Vec::with_capacity(placed.len());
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
    // The in-plane origin must be the same for every frame (one grid, not shifted tiles).
    let origin0 = placed
        .iter()
        .zip(&depth)
        .map(|((p, _), d)| p - n * (d - first_depth))
        .next()
        .unwrap_or_default();
    for (f, ((p, _), d)) in placed.iter().zip(&depth).enumerate() {
        let inplane = p - n * (d - first_depth) - origin0;
        if inplane.norm() > tolerance.max(0.01 * row_spacing.min(col_spacing)) {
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
    // Saturating: a stack absurdly deep is refused by the voxel limit below, not overflowed.
    let slices = slice_of
        .iter()
        .max()
        .copied()
        .unwrap_or(0)
        .saturating_add(1);

    // Missing frames: a segment's frames must cover every slice between its first and last.
    let mut per_segment: BTreeMap<u16, Vec<usize>> = BTreeMap::new();
    for ((_, label), &k) in placed.iter().zip(&slice_of) {
        per_segment.entry(*label).or_default().push(k);
    }
    for (label, ks) in per_segment.iter_mut() {
        ks.sort_unstable();
        ks.dedup();
        if let Some(w) = ks.windows(2).find(|w| w[1] > w[0] + 1) {
            let at = first_depth + step * (w[0] + 1) as f64;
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

    // One empty slice before and after the stack (see the module doc).
    let dims = [cols, rows, slices.saturating_add(2)];
    let total = checked_voxels(file, "Rows x Columns x slices", dims, limits)?;
    let frame_pixels = rows * cols;
    let pixel_bits =
        frame_pixels as u64 * frames as u64 * if fractional_max.is_some() { 8 } else { 1 };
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
                "holds {} bytes, {} frames of {rows} x {cols} need {}",
                data.len(),
                frames,
                pixel_bits.div_ceil(8)
            ),
        ));
    }

    let mut labels = vec![0u16; total];
    // (segment, segment) -> voxels both claim.
    let mut overlaps: BTreeMap<(u16, u16), usize> = BTreeMap::new();
    for (f, ((_, label), &k)) in placed.iter().zip(&slice_of).enumerate() {
        let slab = &mut labels[(k + 1) * frame_pixels..(k + 2) * frame_pixels];
        let base = f * frame_pixels;
        for (p, voxel) in slab.iter_mut().enumerate() {
            let inside = match fractional_max {
                None => {
                    let bit = base + p;
                    data[bit / 8] >> (bit % 8) & 1 == 1
                }
                Some(max) => {
                    let v = u32::from(data[base + p]);
                    v > 0 && 2 * v >= max
                }
            };
            if !inside {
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

    // Voxel (i, j, k) = column i, row j of slice k - 1 of the stack.
    let mut affine = Matrix4::identity();
    let origin = origin0 - n * step;
    for a in 0..3 {
        affine[(a, 0)] = r[a] * col_spacing;
        affine[(a, 1)] = cdir[a] * row_spacing;
        affine[(a, 2)] = n[a] * step;
        affine[(a, 3)] = origin[a];
    }
    Ok(LabelVolume {
        dims,
        affine,
        frame: WorldFrame::Lps,
        format: VolumeFormat::DicomSeg,
        labels,
        segments,
        study: Some(study(&c, obj)?),
    })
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
