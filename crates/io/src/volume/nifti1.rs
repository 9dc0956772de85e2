//! NIfTI-1 label maps (`.nii`, `.nii.gz`): the header by the `nifti` crate, the voxels decoded
//! here (after the dimensions are checked) into `u16` labels, the world transform from the
//! sform, else the qform, else the voxel sizes, as nibabel does.

use super::{checked_voxels, LabelVolume, VolumeError, VolumeErrorKind, VolumeFormat, WorldFrame};
use crate::limits::Limits;
use nalgebra::{Matrix3, Matrix4, Vector3};
use nifti::{Endianness, NiftiHeader};
use std::io::Read;

const HEADER_BYTES: usize = 348;
/// Largest accepted `vox_offset`: room for header extensions, not for hiding a payload.
const MAX_VOX_OFFSET: u64 = 16 * 1024 * 1024;

/// Whether `bytes` start like an uncompressed NIfTI-1 single file (either byte order).
pub(super) fn looks_like_nifti(bytes: &[u8]) -> bool {
    bytes.len() >= HEADER_BYTES
        && (bytes[..4] == 348i32.to_le_bytes() || bytes[..4] == 348i32.to_be_bytes())
        && (&bytes[344..348] == b"n+1\0" || &bytes[344..348] == b"ni1\0")
}

/// Read a NIfTI-1 single file, plain or gzip-compressed, into a label volume.
pub(super) fn read(file: &str, bytes: &[u8], limits: &Limits) -> Result<LabelVolume, VolumeError> {
    let mut input: Box<dyn Read + '_> = if bytes.starts_with(&[0x1f, 0x8b]) {
        Box::new(flate2::read::MultiGzDecoder::new(bytes))
    } else {
        Box::new(bytes)
    };
    let h = read_header(file, &mut input)?;
    let dims = grid_dims(file, &h)?;
    let count = checked_voxels(file, "dim", dims, limits)?;
    let dt = voxel_type(file, &h)?;
    let off = skip_extensions(file, &h, &mut input)?;
    let scale = scaling(&h);
    let big = h.endianness == Endianness::Big;
    let labels = decode(file, &mut input, dims, count, dt, big, scale, off as u64)?;
    let (affine, frame) = world(&h);
    Ok(LabelVolume {
        dims,
        affine: in_mm(affine, h.xyzt_units),
        frame,
        format: VolumeFormat::Nifti1,
        labels,
        segments: Vec::new(),
        study: None,
    })
}

/// The 348-byte header, parsed by the `nifti` crate once it is known to be a single-file
/// NIfTI-1 (NIfTI-2 and .hdr/.img pairs are refused by name).
fn read_header(file: &str, input: &mut dyn Read) -> Result<NiftiHeader, VolumeError> {
    let mut head = vec![0u8; HEADER_BYTES];
    read_exact(input, &mut head).map_err(|got| {
        VolumeError::new(
            file,
            "header",
            VolumeErrorKind::Truncated,
            format!("the file ends after {got} bytes, inside the 348-byte NIfTI-1 header"),
        )
    })?;
    if head[..4] == 540i32.to_le_bytes() || head[..4] == 540i32.to_be_bytes() {
        return Err(VolumeError::new(
            file,
            "header",
            VolumeErrorKind::Unsupported,
            "this is a NIfTI-2 file; save the label map as NIfTI-1 (nibabel: Nifti1Image)",
        ));
    }
    let h = NiftiHeader::from_reader(head.as_slice()).map_err(|e| {
        VolumeError::new(
            file,
            "header",
            VolumeErrorKind::Malformed,
            format!("not a NIfTI-1 header: {e}"),
        )
    })?;
    if &h.magic == b"ni1\0" {
        return Err(VolumeError::new(
            file,
            "magic",
            VolumeErrorKind::Unsupported,
            "a header of a .hdr/.img pair; upload the volume as one .nii or .nii.gz file",
        ));
    }
    if &h.magic != b"n+1\0" {
        return Err(VolumeError::new(
            file,
            "magic",
            VolumeErrorKind::Malformed,
            format!(
                "the magic is {:?}, expected \"n+1\"",
                String::from_utf8_lossy(&h.magic)
            ),
        ));
    }
    Ok(h)
}

/// The grid's three dimensions; more are allowed only as trailing singletons.
fn grid_dims(file: &str, h: &NiftiHeader) -> Result<[usize; 3], VolumeError> {
    let rank = usize::from(h.dim[0]);
    if !(1..=7).contains(&rank) {
        return Err(VolumeError::new(
            file,
            "dim",
            VolumeErrorKind::Malformed,
            format!("dim[0] is {rank}, expected 1 to 7"),
        ));
    }
    // A 3D label map, possibly written with trailing singleton dimensions (t = 1).
    let mut dims = [1usize; 3];
    for (a, d) in dims.iter_mut().enumerate().take(rank.min(3)) {
        *d = usize::from(h.dim[a + 1]);
    }
    if let Some(a) = (4..=rank).find(|&a| h.dim[a] > 1) {
        return Err(VolumeError::new(
            file,
            "dim",
            VolumeErrorKind::Unsupported,
            format!(
                "a {rank}D volume with {} entries along dimension {a}; a label map has 3 dimensions (one label per voxel)",
                h.dim[a]
            ),
        ));
    }
    Ok(dims)
}

/// The voxel type, which must agree with `bitpix`.
fn voxel_type(file: &str, h: &NiftiHeader) -> Result<DataType, VolumeError> {
    let dt = DataType::from_code(h.datatype).ok_or_else(|| {
        VolumeError::new(
            file,
            "datatype",
            VolumeErrorKind::Unsupported,
            format!(
                "datatype {} is not an integer or real voxel type; a label map holds integers (uint8, int16, uint16, ...)",
                h.datatype
            ),
        )
    })?;
    if i32::from(h.bitpix) != dt.size() as i32 * 8 {
        return Err(VolumeError::new(
            file,
            "bitpix",
            VolumeErrorKind::Malformed,
            format!(
                "bitpix is {} but datatype {} has {} bits",
                h.bitpix,
                h.datatype,
                dt.size() * 8
            ),
        ));
    }
    Ok(dt)
}

/// Skips the header extensions up to `vox_offset` (bounded above, so a header cannot make
/// us read through a payload), returning the offset of the voxels.
fn skip_extensions(file: &str, h: &NiftiHeader, input: &mut dyn Read) -> Result<f64, VolumeError> {
    let off = f64::from(h.vox_offset);
    if !off.is_finite() || off < HEADER_BYTES as f64 || off > MAX_VOX_OFFSET as f64 {
        return Err(VolumeError::new(
            file,
            "vox_offset",
            VolumeErrorKind::Malformed,
            format!("vox_offset is {off}, expected 348 to {MAX_VOX_OFFSET}"),
        ));
    }
    // Header extensions lie between the header and the voxels: skipped, bounded above.
    let skip = off as u64 - HEADER_BYTES as u64;
    let skipped = std::io::copy(&mut input.take(skip), &mut std::io::sink()).map_err(|e| {
        VolumeError::new(
            file,
            "extensions",
            VolumeErrorKind::Malformed,
            e.to_string(),
        )
    })?;
    if skipped < skip {
        return Err(VolumeError::new(
            file,
            "vox_offset",
            VolumeErrorKind::Truncated,
            format!("the file ends before vox_offset {off}"),
        ));
    }
    Ok(off)
}

/// The value scaling (slope, intercept) to apply to the stored voxels, if any.
fn scaling(h: &NiftiHeader) -> Option<(f64, f64)> {
    let slope = f64::from(h.scl_slope);
    let inter = f64::from(h.scl_inter);
    // slope 0 means "no scaling" (NIfTI-1 standard).
    (slope != 0.0 && slope.is_finite() && (slope != 1.0 || inter != 0.0))
        .then_some((slope, if inter.is_finite() { inter } else { 0.0 }))
}

/// The transform scaled to mm from the header's spatial unit.
fn in_mm(mut affine: Matrix4<f64>, xyzt_units: u8) -> Matrix4<f64> {
    let units = match xyzt_units & 0x07 {
        1 => 1000.0, // metres
        3 => 0.001,  // micrometres
        _ => 1.0,    // mm, or unknown (taken as mm, as every CT tool writes)
    };
    for r in 0..3 {
        for c in 0..4 {
            affine[(r, c)] *= units;
        }
    }
    affine
}

/// Read as much of `buf` as the input holds; `Err(bytes read)` when it ends early.
pub(super) fn read_exact(input: &mut dyn Read, buf: &mut [u8]) -> Result<(), usize> {
    let mut got = 0;
    while got < buf.len() {
        match input.read(&mut buf[got..]) {
            Ok(0) => return Err(got),
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return Err(got),
        }
    }
    Ok(())
}

/// The voxel types a label map may use (NIfTI-1 and NRRD share these).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum DataType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl DataType {
    fn from_code(code: i16) -> Option<DataType> {
        Some(match code {
            2 => DataType::U8,
            4 => DataType::I16,
            8 => DataType::I32,
            16 => DataType::F32,
            64 => DataType::F64,
            256 => DataType::I8,
            512 => DataType::U16,
            768 => DataType::U32,
            1024 => DataType::I64,
            1280 => DataType::U64,
            _ => return None,
        })
    }

    pub(super) fn size(self) -> usize {
        match self {
            DataType::I8 | DataType::U8 => 1,
            DataType::I16 | DataType::U16 => 2,
            DataType::I32 | DataType::U32 | DataType::F32 => 4,
            DataType::I64 | DataType::U64 | DataType::F64 => 8,
        }
    }

    /// The value of one voxel's bytes.
    pub(super) fn value(self, b: &[u8], big: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                if big {
                    <$t>::from_be_bytes(a) as f64
                } else {
                    <$t>::from_le_bytes(a) as f64
                }
            }};
        }
        match self {
            DataType::I8 => f64::from(b[0] as i8),
            DataType::U8 => f64::from(b[0]),
            DataType::I16 => num!(i16, 2),
            DataType::U16 => num!(u16, 2),
            DataType::I32 => num!(i32, 4),
            DataType::U32 => num!(u32, 4),
            DataType::I64 => num!(i64, 8),
            DataType::U64 => num!(u64, 8),
            DataType::F32 => num!(f32, 4),
            DataType::F64 => num!(f64, 8),
        }
    }
}

/// A voxel value as a label, or what is wrong with it.
pub(super) fn to_label(v: f64) -> Result<u16, String> {
    if v.is_nan() {
        return Err("NaN".into());
    }
    if v.fract() != 0.0 || !(0.0..=f64::from(super::MAX_LABEL_VALUE)).contains(&v) {
        return Err(format!("{v}"));
    }
    Ok(v as u16)
}

pub(super) fn label_error(file: &str, voxel: usize, dims: [usize; 3], why: String) -> VolumeError {
    let i = voxel % dims[0];
    let j = (voxel / dims[0]) % dims[1];
    let k = voxel / (dims[0] * dims[1]);
    VolumeError::new(
        file,
        format!("voxel ({i}, {j}, {k})"),
        VolumeErrorKind::BadLabelValue,
        format!(
            "the value is {why}; a label map holds whole numbers 0 to {} (0 = background); export the segmentation as a label map, not as probabilities or intensities",
            super::MAX_LABEL_VALUE
        ),
    )
}

/// Decode `count` voxels (of a grid of `dims`) from the input in chunks: the label vector is
/// the only large allocation, sized by the checked header; `offset` is the data's place in
/// the file, for errors.
#[allow(clippy::too_many_arguments)]
pub(super) fn decode(
    file: &str,
    input: &mut dyn Read,
    dims: [usize; 3],
    count: usize,
    dt: DataType,
    big: bool,
    scale: Option<(f64, f64)>,
    offset: u64,
) -> Result<Vec<u16>, VolumeError> {
    let size = dt.size();
    let mut labels = Vec::with_capacity(count);
    let mut chunk = vec![0u8; size * 65536];
    while labels.len() < count {
        let want = (count - labels.len()).min(65536) * size;
        if let Err(got) = read_exact(input, &mut chunk[..want]) {
            let at = offset + (labels.len() * size + got) as u64;
            return Err(VolumeError::new(
                file,
                format!("byte {at}"),
                VolumeErrorKind::Truncated,
                format!(
                    "the voxel data ends after {} of {count} voxels",
                    labels.len() + got / size
                ),
            ));
        }
        // Integer types without scaling (the usual label map) take the fast path.
        match (dt, scale, big) {
            (DataType::U8, None, _) => labels.extend(chunk[..want].iter().map(|&b| u16::from(b))),
            (DataType::U16, None, false) => labels.extend(
                chunk[..want]
                    .chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]])),
            ),
            _ => {
                for b in chunk[..want].chunks_exact(size) {
                    let mut v = dt.value(b, big);
                    if let Some((s, i)) = scale {
                        v = v * s + i;
                    }
                    let l =
                        to_label(v).map_err(|why| label_error(file, labels.len(), dims, why))?;
                    labels.push(l);
                }
            }
        }
    }
    Ok(labels)
}

/// The voxel-to-world affine and its frame: sform when its code is set, else qform, else
/// the voxel sizes alone (nibabel's order).
fn world(h: &NiftiHeader) -> (Matrix4<f64>, WorldFrame) {
    let pix = [1, 2, 3].map(|a| {
        let p = f64::from(h.pixdim[a]);
        if p.is_finite() && p != 0.0 {
            p.abs()
        } else {
            1.0
        }
    });
    if h.sform_code > 0 {
        let mut a = Matrix4::identity();
        for (r, row) in [h.srow_x, h.srow_y, h.srow_z].iter().enumerate() {
            for c in 0..4 {
                a[(r, c)] = f64::from(row[c]);
            }
        }
        return (a, WorldFrame::Ras);
    }
    if h.qform_code > 0 {
        let (b, c, d) = (
            f64::from(h.quatern_b),
            f64::from(h.quatern_c),
            f64::from(h.quatern_d),
        );
        let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
        let r = Matrix3::new(
            a * a + b * b - c * c - d * d,
            2.0 * (b * c - a * d),
            2.0 * (b * d + a * c),
            2.0 * (b * c + a * d),
            a * a + c * c - b * b - d * d,
            2.0 * (c * d - a * b),
            2.0 * (b * d - a * c),
            2.0 * (c * d + a * b),
            a * a + d * d - c * c - b * b,
        );
        let qfac = if h.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let s = Matrix3::from_diagonal(&Vector3::new(pix[0], pix[1], pix[2] * qfac));
        let lin = r * s;
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&lin);
        m[(0, 3)] = f64::from(h.quatern_x);
        m[(1, 3)] = f64::from(h.quatern_y);
        m[(2, 3)] = f64::from(h.quatern_z);
        return (m, WorldFrame::Ras);
    }
    let mut m = Matrix4::identity();
    for (a, p) in pix.iter().enumerate() {
        m[(a, a)] = *p;
    }
    (m, WorldFrame::Unspecified)
}
