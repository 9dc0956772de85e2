//! NRRD label maps (`.nrrd`, 3D Slicer's `.seg.nrrd`) with attached data: raw, gzip or ASCII
//! encoding, either byte order; the world transform from `space directions` and
//! `space origin`; segment names from Slicer's `SegmentN_*` key/value pairs.
//!
//! Written by hand (no maintained crate reads NRRD): the header is bounded in size, the voxel
//! count is checked before the data is decoded.

use super::nifti1::{decode, read_exact, DataType};
use super::{
    checked_voxels, LabelVolume, Segment, VolumeError, VolumeErrorKind, VolumeFormat, WorldFrame,
};
use crate::limits::Limits;
use nalgebra::Matrix4;
use std::collections::BTreeMap;

/// Longest accepted header, bytes.
const MAX_HEADER_BYTES: usize = 1 << 20;

/// A NRRD header as read: its fields (lowercased names, each with its line for messages),
/// its `key:=value` pairs, and where the data begins.
struct Header {
    fields: BTreeMap<String, (usize, String)>,
    keys: BTreeMap<String, String>,
    /// Offset of the first data byte.
    data_start: usize,
}

/// An error at a header line, the place every header fault is reported at.
fn line_error(file: &str, line: usize, kind: VolumeErrorKind, detail: String) -> VolumeError {
    VolumeError::new(file, format!("header line {line}"), kind, detail)
}

/// Reads the header up to the blank line that ends it, bounded by `MAX_HEADER_BYTES`.
fn parse_header(file: &str, bytes: &[u8]) -> Result<Header, VolumeError> {
    let mut h = Header {
        fields: BTreeMap::new(),
        keys: BTreeMap::new(),
        data_start: 0,
    };
    let mut pos = 0usize;
    let mut line_no = 0usize;
    loop {
        line_no += 1;
        let line = header_line(file, bytes, &mut pos, line_no)?;
        if line_no == 1 {
            check_magic(file, line)?;
            continue;
        }
        if line.is_empty() {
            break;
        }
        h.add_line(file, line_no, line)?;
    }
    h.data_start = pos;
    Ok(h)
}

/// The header line starting at `pos` (without its line ending), moving `pos` past it; the
/// header must not run into the end of the file nor past its size bound.
fn header_line<'b>(
    file: &str,
    bytes: &'b [u8],
    pos: &mut usize,
    line_no: usize,
) -> Result<&'b str, VolumeError> {
    if *pos >= bytes.len() {
        return Err(line_error(
            file,
            line_no,
            VolumeErrorKind::Truncated,
            "the file ends inside the header (no blank line before the data)".into(),
        ));
    }
    if *pos > MAX_HEADER_BYTES {
        return Err(line_error(
            file,
            line_no,
            VolumeErrorKind::Malformed,
            format!("the header is longer than {MAX_HEADER_BYTES} bytes"),
        ));
    }
    let start = *pos;
    let end = bytes[start..]
        .iter()
        .position(|&b| b == b'\n')
        .map(|e| start + e)
        .unwrap_or(bytes.len());
    let raw = &bytes[start..end];
    let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
    *pos = (end + 1).min(bytes.len());
    std::str::from_utf8(raw).map_err(|_| {
        line_error(
            file,
            line_no,
            VolumeErrorKind::Malformed,
            "the header line is not UTF-8 text".into(),
        )
    })
}

/// The magic line names the NRRD format version; versions 1 to 5 are read.
fn check_magic(file: &str, line: &str) -> Result<(), VolumeError> {
    let ok =
        line.len() == 8 && line.starts_with("NRRD000") && matches!(line.as_bytes()[7], b'1'..=b'5');
    if !ok {
        return Err(line_error(
            file,
            1,
            VolumeErrorKind::Malformed,
            format!("the magic line is {line:?}, expected NRRD0001 to NRRD0005"),
        ));
    }
    Ok(())
}

impl Header {
    /// Takes in one header line after the magic: a comment, a `key:=value` pair or a field,
    /// each field given at most once.
    fn add_line(&mut self, file: &str, line_no: usize, line: &str) -> Result<(), VolumeError> {
        if line.starts_with('#') {
            return Ok(());
        }
        if let Some((k, v)) = line.split_once(":=") {
            self.keys.insert(k.to_string(), v.to_string());
            return Ok(());
        }
        let Some((k, v)) = line.split_once(": ") else {
            return Err(line_error(
                file,
                line_no,
                VolumeErrorKind::Malformed,
                format!(
                    "expected `field: value` or `key:=value`, found {:?}",
                    short(line)
                ),
            ));
        };
        let k = k.trim().to_ascii_lowercase();
        if self
            .fields
            .insert(k.clone(), (line_no, v.trim().to_string()))
            .is_some()
        {
            return Err(line_error(
                file,
                line_no,
                VolumeErrorKind::Malformed,
                format!("the field `{k}` appears twice"),
            ));
        }
        Ok(())
    }
}

fn short(s: &str) -> String {
    s.chars().take(60).collect()
}

fn data_type(name: &str) -> Option<DataType> {
    let n: String = name
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_ascii_lowercase();
    Some(match n.as_str() {
        "signed char" | "int8" | "int8_t" => DataType::I8,
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => DataType::U8,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
            DataType::I16
        }
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => DataType::U16,
        "int" | "signed int" | "int32" | "int32_t" => DataType::I32,
        "uint" | "unsigned int" | "uint32" | "uint32_t" => DataType::U32,
        "longlong"
        | "long long"
        | "long long int"
        | "signed long long"
        | "signed long long int"
        | "int64"
        | "int64_t" => DataType::I64,
        "ulonglong" | "unsigned long long" | "unsigned long long int" | "uint64" | "uint64_t" => {
            DataType::U64
        }
        "float" => DataType::F32,
        "double" => DataType::F64,
        _ => return None,
    })
}

/// A vector `(x,y,z)` of a `space directions` or `space origin` field; `None` for `none`.
fn vector(s: &str) -> Result<Option<Vec<f64>>, String> {
    if s == "none" {
        return Ok(None);
    }
    let inner = s
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or_else(|| format!("{:?} is not a vector (x,y,z)", short(s)))?;
    inner
        .split(',')
        .map(|c| {
            c.trim()
                .parse::<f64>()
                .map_err(|_| format!("{:?} is not a number", short(c.trim())))
        })
        .collect::<Result<Vec<_>, _>>()
        .map(Some)
}

/// Split a `space directions` value into its vectors: `(a,b,c) none (d, e, f)`.
fn vectors(s: &str) -> Result<Vec<Option<Vec<f64>>>, String> {
    let mut out = Vec::new();
    let mut rest = s.trim();
    while !rest.is_empty() {
        if let Some(r) = rest.strip_prefix("none") {
            out.push(None);
            rest = r.trim_start();
            continue;
        }
        let close = rest
            .find(')')
            .ok_or_else(|| format!("{:?} is not a list of vectors", short(rest)))?;
        out.push(vector(rest[..=close].trim())?);
        rest = rest[close + 1..].trim_start();
    }
    Ok(out)
}

/// Read a NRRD label map with its data attached.
pub(super) fn read(file: &str, bytes: &[u8], limits: &Limits) -> Result<LabelVolume, VolumeError> {
    let h = parse_header(file, bytes)?;
    let f = Fields {
        file,
        fields: &h.fields,
    };
    f.check_attached()?;
    let dt = voxel_type(&f)?;
    let axes = Axes::read(&f)?;
    let dims = axes.dims();
    let count = checked_voxels(file, "sizes", dims, limits)?;
    let (frame, flip_x) = world_frame(&f);
    let affine = world_affine(&f, &axes, flip_x)?;
    let layout = DataLayout::read(&f)?;
    let data = skip_lines(
        file,
        &bytes[h.data_start.min(bytes.len())..],
        layout.skip_lines,
    )?;
    let offset = (bytes.len() - data.len()) as u64;
    let voxels = Voxels {
        dims,
        count,
        dt,
        big: layout.big,
    };
    let labels = decode_data(&f, &layout, data, offset, &voxels)?;
    Ok(LabelVolume {
        dims,
        affine,
        frame,
        format: VolumeFormat::Nrrd,
        labels,
        segments: segments(&h.keys),
        study: None,
    })
}

/// The header's fields, looked up by name, with the file for the errors about them.
struct Fields<'h> {
    file: &'h str,
    fields: &'h BTreeMap<String, (usize, String)>,
}

impl<'h> Fields<'h> {
    /// A field's line and value, if the header has it.
    fn get(&self, name: &str) -> Option<(usize, &'h str)> {
        self.fields.get(name).map(|(l, v)| (*l, v.as_str()))
    }

    /// A field a NRRD must have.
    fn need(&self, name: &'static str) -> Result<(usize, &'h str), VolumeError> {
        self.get(name).ok_or_else(|| {
            VolumeError::new(
                self.file,
                "header",
                VolumeErrorKind::Malformed,
                format!("the required field `{name}` is missing"),
            )
        })
    }

    /// An error at header line `line`.
    fn err(&self, line: usize, kind: VolumeErrorKind, detail: String) -> VolumeError {
        line_error(self.file, line, kind, detail)
    }

    /// A detached header is refused: only one file is uploaded, so its data file is not here.
    fn check_attached(&self) -> Result<(), VolumeError> {
        if let Some((l, _)) = self.get("data file").or(self.get("datafile")) {
            return Err(self.err(
                l,
                VolumeErrorKind::Unsupported,
                "a detached header (.nhdr with a separate data file); upload one .nrrd with the data attached".into(),
            ));
        }
        Ok(())
    }
}

/// The voxel type of the `type` field.
fn voxel_type(f: &Fields) -> Result<DataType, VolumeError> {
    let (l, t) = f.need("type")?;
    data_type(t).ok_or_else(|| {
        f.err(
            l,
            VolumeErrorKind::Unsupported,
            format!("type {:?} is not an integer or real voxel type", short(t)),
        )
    })
}

/// The space directions, one per axis (`None` for a non-spatial axis), with their line.
type Directions = (usize, Vec<Option<Vec<f64>>>);

/// The volume's axes: their number, sizes and directions, and which of them are the three
/// spatial ones.
struct Axes {
    dim: usize,
    sizes: Vec<usize>,
    directions: Option<Directions>,
    spatial: Vec<usize>,
}

impl Axes {
    /// The axis fields, checked against each other until three spatial axes remain.
    fn read(f: &Fields) -> Result<Self, VolumeError> {
        let dim = dimension(f)?;
        let sizes = sizes(f, dim)?;
        let directions = space_directions(f, dim)?;
        let spatial = spatial_axes(f, dim, &sizes, &directions)?;
        Ok(Axes {
            dim,
            sizes,
            directions,
            spatial,
        })
    }

    /// The sizes of the three spatial axes.
    fn dims(&self) -> [usize; 3] {
        let (sizes, spatial) = (&self.sizes, &self.spatial);
        [sizes[spatial[0]], sizes[spatial[1]], sizes[spatial[2]]]
    }
}

/// The `dimension` field: the number of axes, bounded before anything is sized by it.
fn dimension(f: &Fields) -> Result<usize, VolumeError> {
    let (l, d) = f.need("dimension")?;
    let dim: usize = d.parse().map_err(|_| {
        f.err(
            l,
            VolumeErrorKind::Malformed,
            format!("dimension {:?} is not a number", short(d)),
        )
    })?;
    if !(1..=16).contains(&dim) {
        return Err(f.err(
            l,
            VolumeErrorKind::Malformed,
            format!("dimension is {dim}, expected 3"),
        ));
    }
    Ok(dim)
}

/// The `sizes` field: one size per axis.
fn sizes(f: &Fields, dim: usize) -> Result<Vec<usize>, VolumeError> {
    let (l, s) = f.need("sizes")?;
    let sizes: Vec<usize> = s
        .split_whitespace()
        .map(|x| x.parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            f.err(
                l,
                VolumeErrorKind::Malformed,
                format!("sizes {:?} are not whole numbers", short(s)),
            )
        })?;
    if sizes.len() != dim {
        return Err(f.err(
            l,
            VolumeErrorKind::Malformed,
            format!("{} sizes for dimension {dim}", sizes.len()),
        ));
    }
    Ok(sizes)
}

/// The `space directions` field, if given: one vector or `none` per axis.
fn space_directions(f: &Fields, dim: usize) -> Result<Option<Directions>, VolumeError> {
    let Some((l, v)) = f.get("space directions") else {
        return Ok(None);
    };
    let d = vectors(v).map_err(|e| {
        f.err(
            l,
            VolumeErrorKind::Malformed,
            format!("space directions: {e}"),
        )
    })?;
    if d.len() != dim {
        return Err(f.err(
            l,
            VolumeErrorKind::Malformed,
            format!("{} space directions for dimension {dim}", d.len()),
        ));
    }
    Ok(Some((l, d)))
}

/// The spatial axes: those with a direction (or all, without space directions); a 4D
/// Slicer segmentation with one layer has a list axis of size 1, which drops out.
fn spatial_axes(
    f: &Fields,
    dim: usize,
    sizes: &[usize],
    directions: &Option<Directions>,
) -> Result<Vec<usize>, VolumeError> {
    let spatial: Vec<usize> = match directions {
        Some((_, d)) => (0..dim).filter(|&a| d[a].is_some()).collect(),
        None => (0..dim).collect(),
    };
    if let Some(a) = (0..dim).find(|a| !spatial.contains(a) && sizes[*a] > 1) {
        return Err(f.err(
            f.need("sizes")?.0,
            VolumeErrorKind::Unsupported,
            format!(
                "axis {a} is not spatial and has {} entries: overlapping segments stored in {} layers; merge the segmentation into one label map (Slicer: one layer, segments that do not overlap)",
                sizes[a], sizes[a]
            ),
        ));
    }
    if spatial.len() != 3 {
        return Err(f.err(
            f.need("dimension")?.0,
            VolumeErrorKind::Unsupported,
            format!(
                "the volume has {} spatial axes; a label map has 3",
                spatial.len()
            ),
        ));
    }
    Ok(spatial)
}

/// The world frame the `space` field names, and whether x must be mirrored to reach it.
fn world_frame(f: &Fields) -> (WorldFrame, bool) {
    let frame_name = f.get("space").map(|(_, v)| v.to_ascii_lowercase());
    match frame_name.as_deref() {
        Some("left-posterior-superior") | Some("lps") => (WorldFrame::Lps, false),
        Some("right-anterior-superior") | Some("ras") => (WorldFrame::Ras, false),
        // LAS is RAS with x mirrored.
        Some("left-anterior-superior") | Some("las") => (WorldFrame::Ras, true),
        _ => (WorldFrame::Unspecified, false),
    }
}

/// The voxel-to-world transform, in mm: the axes' directions (or spacings), the origin,
/// the units, and the mirroring of LAS.
fn world_affine(f: &Fields, axes: &Axes, flip_x: bool) -> Result<Matrix4<f64>, VolumeError> {
    let mut affine = Matrix4::identity();
    match &axes.directions {
        Some((l, d)) => direction_columns(f, *l, d, &axes.spatial, &mut affine)?,
        None => spacing_diagonal(f, axes, &mut affine)?,
    }
    space_origin(f, &mut affine)?;
    space_units(f, &mut affine)?;
    if flip_x {
        for c in 0..4 {
            affine[(0, c)] = -affine[(0, c)];
        }
    }
    Ok(affine)
}

/// The spatial axes' space directions as the transform's first three columns.
fn direction_columns(
    f: &Fields,
    line: usize,
    directions: &[Option<Vec<f64>>],
    spatial: &[usize],
    affine: &mut Matrix4<f64>,
) -> Result<(), VolumeError> {
    for (c, &a) in spatial.iter().enumerate() {
        let v = directions[a]
            .as_ref()
            .expect("spatial axes have a direction");
        if v.len() != 3 {
            return Err(f.err(
                line,
                VolumeErrorKind::Unsupported,
                format!(
                    "a space direction with {} components; only 3D space is supported",
                    v.len()
                ),
            ));
        }
        for r in 0..3 {
            affine[(r, c)] = v[r];
        }
    }
    Ok(())
}

/// Without space directions, the `spacings` field (if any) scales the grid's own axes.
fn spacing_diagonal(f: &Fields, axes: &Axes, affine: &mut Matrix4<f64>) -> Result<(), VolumeError> {
    let Some((l, v)) = f.get("spacings") else {
        return Ok(());
    };
    let sp: Vec<f64> = v
        .split_whitespace()
        .map(|x| x.parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            f.err(
                l,
                VolumeErrorKind::Malformed,
                format!("spacings {:?} are not numbers", short(v)),
            )
        })?;
    if sp.len() != axes.dim {
        return Err(f.err(
            l,
            VolumeErrorKind::Malformed,
            format!("{} spacings for dimension {}", sp.len(), axes.dim),
        ));
    }
    for (c, &a) in axes.spatial.iter().enumerate() {
        affine[(c, c)] = if sp[a].is_finite() { sp[a] } else { 1.0 };
    }
    Ok(())
}

/// The `space origin` field, if given, as the transform's translation.
fn space_origin(f: &Fields, affine: &mut Matrix4<f64>) -> Result<(), VolumeError> {
    let Some((l, v)) = f.get("space origin") else {
        return Ok(());
    };
    let o = vector(v.trim())
        .map_err(|e| f.err(l, VolumeErrorKind::Malformed, format!("space origin: {e}")))?
        .unwrap_or_default();
    if o.len() != 3 {
        return Err(f.err(
            l,
            VolumeErrorKind::Malformed,
            "space origin must have 3 components".into(),
        ));
    }
    for r in 0..3 {
        affine[(r, 3)] = o[r];
    }
    Ok(())
}

/// The `space units` field, if given: each world axis's row scaled to mm.
fn space_units(f: &Fields, affine: &mut Matrix4<f64>) -> Result<(), VolumeError> {
    let Some((l, v)) = f.get("space units") else {
        return Ok(());
    };
    let units: Vec<&str> = v.split_whitespace().map(|u| u.trim_matches('"')).collect();
    for (r, u) in units.iter().enumerate().take(3) {
        let scale = match *u {
            "mm" | "" => 1.0,
            "cm" => 10.0,
            "m" => 1000.0,
            "um" | "µm" => 0.001,
            other => {
                return Err(f.err(
                    l,
                    VolumeErrorKind::Unsupported,
                    format!("space unit {:?}; give the volume in mm", short(other)),
                ))
            }
        };
        for c in 0..4 {
            affine[(r, c)] *= scale;
        }
    }
    Ok(())
}

/// How the data follows the header: byte order, encoding (with its line), and the lines
/// and bytes to skip before the voxels.
struct DataLayout<'h> {
    big: bool,
    encoding_line: usize,
    encoding: &'h str,
    skip_lines: usize,
    byte_skip: i64,
}

impl<'h> DataLayout<'h> {
    /// The data fields, in the order their faults are reported.
    fn read(f: &Fields<'h>) -> Result<Self, VolumeError> {
        let big = match f.get("endian") {
            None => false,
            Some((_, "little")) => false,
            Some((_, "big")) => true,
            Some((l, v)) => {
                return Err(f.err(
                    l,
                    VolumeErrorKind::Malformed,
                    format!("endian {:?}, expected little or big", short(v)),
                ))
            }
        };
        let (encoding_line, encoding) = f.need("encoding")?;
        let skip_lines: usize = match f.get("line skip").or(f.get("lineskip")) {
            None => 0,
            Some((l, v)) => v.parse().map_err(|_| {
                f.err(
                    l,
                    VolumeErrorKind::Malformed,
                    format!("line skip {:?}", short(v)),
                )
            })?,
        };
        let byte_skip: i64 = match f.get("byte skip").or(f.get("byteskip")) {
            None => 0,
            Some((l, v)) => match v.parse::<i64>() {
                Ok(n) if n >= -1 => n,
                _ => {
                    return Err(f.err(
                        l,
                        VolumeErrorKind::Malformed,
                        format!("byte skip {:?}", short(v)),
                    ))
                }
            },
        };
        Ok(DataLayout {
            big,
            encoding_line,
            encoding,
            skip_lines,
            byte_skip,
        })
    }
}

/// The data after `line skip` lines.
fn skip_lines<'b>(file: &str, mut data: &'b [u8], lines: usize) -> Result<&'b [u8], VolumeError> {
    for _ in 0..lines {
        match data.iter().position(|&b| b == b'\n') {
            Some(p) => data = &data[p + 1..],
            None => {
                return Err(VolumeError::new(
                    file,
                    "data",
                    VolumeErrorKind::Truncated,
                    "the file ends within `line skip`",
                ))
            }
        }
    }
    Ok(data)
}

/// What the voxels are: the grid (already checked against the voxel limit), the voxel
/// type and its byte order.
struct Voxels {
    dims: [usize; 3],
    count: usize,
    dt: DataType,
    big: bool,
}

/// The labels, decoded by the data's encoding; `offset` is where `data` starts in the file,
/// for the place of a fault.
fn decode_data(
    f: &Fields,
    layout: &DataLayout,
    data: &[u8],
    offset: u64,
    voxels: &Voxels,
) -> Result<Vec<u16>, VolumeError> {
    match layout.encoding.to_ascii_lowercase().as_str() {
        "raw" => decode_raw(f.file, data, layout.byte_skip, offset, voxels),
        "gzip" | "gz" => {
            if layout.byte_skip == -1 {
                return Err(f.err(
                    f.need("encoding")?.0,
                    VolumeErrorKind::Malformed,
                    "byte skip -1 is only allowed with raw encoding".into(),
                ));
            }
            decode_gzip(f.file, data, layout.byte_skip as u64, offset, voxels)
        }
        "ascii" | "text" | "txt" => ascii(f.file, data, voxels.dims, voxels.count),
        other => Err(f.err(
            layout.encoding_line,
            VolumeErrorKind::Unsupported,
            format!(
                "encoding {:?}; save the volume with raw or gzip encoding",
                short(other)
            ),
        )),
    }
}

/// Raw data, after `byte skip` bytes (-1: the voxels are the data's last bytes).
fn decode_raw(
    file: &str,
    data: &[u8],
    byte_skip: i64,
    offset: u64,
    v: &Voxels,
) -> Result<Vec<u16>, VolumeError> {
    let count = v.count;
    let total = count * v.dt.size();
    let start = if byte_skip == -1 {
        data.len().checked_sub(total).ok_or_else(|| {
            VolumeError::new(
                file,
                "data",
                VolumeErrorKind::Truncated,
                format!(
                    "the data is {} bytes, {count} voxels need {total}",
                    data.len()
                ),
            )
        })?
    } else {
        (byte_skip as usize).min(data.len())
    };
    let mut input = &data[start..];
    decode(
        file,
        &mut input,
        v.dims,
        count,
        v.dt,
        v.big,
        None,
        offset + start as u64,
    )
}

/// Gzip data: `skip` bytes of the decompressed stream are skipped in bounded chunks (a
/// header value never sizes a buffer), then the voxels decoded.
fn decode_gzip(
    file: &str,
    data: &[u8],
    skip: u64,
    offset: u64,
    v: &Voxels,
) -> Result<Vec<u16>, VolumeError> {
    let mut input = flate2::read::MultiGzDecoder::new(data);
    let mut sk = vec![0u8; skip.min(1 << 16) as usize];
    let mut left = skip;
    while left > 0 {
        let n = left.min(sk.len() as u64) as usize;
        read_exact(&mut input, &mut sk[..n]).map_err(|_| {
            VolumeError::new(
                file,
                "data",
                VolumeErrorKind::Truncated,
                "the compressed data ends within `byte skip`",
            )
        })?;
        left -= n as u64;
    }
    decode(file, &mut input, v.dims, v.count, v.dt, v.big, None, offset).map_err(|mut e| {
        if e.kind == VolumeErrorKind::Truncated {
            e.place = "gzip data".into();
        }
        e
    })
}

fn ascii(file: &str, data: &[u8], dims: [usize; 3], count: usize) -> Result<Vec<u16>, VolumeError> {
    let text = std::str::from_utf8(data).map_err(|_| {
        VolumeError::new(
            file,
            "data",
            VolumeErrorKind::Malformed,
            "ASCII data that is not text",
        )
    })?;
    let mut labels = Vec::with_capacity(count);
    for tok in text.split_whitespace() {
        if labels.len() == count {
            break;
        }
        let v: f64 = tok.parse().map_err(|_| {
            super::nifti1::label_error(file, labels.len(), dims, format!("{:?}", short(tok)))
        })?;
        labels.push(
            super::nifti1::to_label(v)
                .map_err(|why| super::nifti1::label_error(file, labels.len(), dims, why))?,
        );
    }
    if labels.len() < count {
        return Err(VolumeError::new(
            file,
            "data",
            VolumeErrorKind::Truncated,
            format!("the ASCII data holds {} of {count} voxels", labels.len()),
        ));
    }
    Ok(labels)
}

/// 3D Slicer's segment descriptions: `Segment<N>_Name`, `Segment<N>_LabelValue` (when absent,
/// N + 1, as Slicer's older files number them).
fn segments(keys: &BTreeMap<String, String>) -> Vec<Segment> {
    let mut by_index: BTreeMap<usize, (Option<String>, Option<u16>)> = BTreeMap::new();
    for (k, v) in keys {
        let Some(rest) = k.strip_prefix("Segment") else {
            continue;
        };
        let Some((n, what)) = rest.split_once('_') else {
            continue;
        };
        let Ok(n) = n.parse::<usize>() else {
            continue;
        };
        if n > usize::from(u16::MAX) {
            continue;
        }
        let e = by_index.entry(n).or_default();
        match what {
            "Name" => e.0 = Some(v.trim().to_string()).filter(|s| !s.is_empty()),
            "LabelValue" => e.1 = v.trim().parse::<u16>().ok(),
            _ => {}
        }
    }
    by_index
        .into_iter()
        .filter_map(|(n, (name, label))| {
            let label = label.or_else(|| u16::try_from(n + 1).ok())?;
            (label > 0).then_some(Segment { label, name })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nrrd(header: &str, data: &[u8]) -> Vec<u8> {
        let mut out = format!("NRRD0004\n{header}\n").into_bytes();
        out.extend_from_slice(data);
        out
    }

    fn code(bytes: &[u8], limits: &Limits) -> String {
        read("t.nrrd", bytes, limits)
            .unwrap_err()
            .kind
            .code()
            .to_string()
    }

    const HEAD: &str = "type: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n";

    #[test]
    fn raw_ascii_and_spacings() {
        let v = read(
            "t.nrrd",
            &nrrd(HEAD, &[0, 1, 2, 3, 4, 5, 6, 7]),
            &Limits::default(),
        )
        .unwrap();
        assert_eq!(v.dims, [2, 2, 2]);
        assert_eq!(v.labels, [0, 1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(v.frame, WorldFrame::Unspecified);
        let h = "type: short\ndimension: 3\nsizes: 1 2 1\nencoding: ascii\nspacings: 0.5 2 3\n";
        let v = read("t.nrrd", &nrrd(h, b"4\n 9 \n"), &Limits::default()).unwrap();
        assert_eq!(v.labels, [4, 9]);
        assert_eq!(v.spacing(), [0.5, 2.0, 3.0]);
    }

    #[test]
    fn a_slicer_layer_axis_of_one_drops_out() {
        let h = "type: uchar\ndimension: 4\nsizes: 1 2 1 1\nkinds: list domain domain domain\nencoding: raw\nspace: left-posterior-superior\nspace directions: none (0,0.7,0) (0.7,0,0) (0,0,2)\nspace origin: (1,2,3)\nSegment0_Name:=shaft\nSegment0_LabelValue:=5\nSegment1_Name:=head\n";
        let v = read("t.seg.nrrd", &nrrd(h, &[5, 2]), &Limits::default()).unwrap();
        assert_eq!(v.dims, [2, 1, 1]);
        assert_eq!(v.frame, WorldFrame::Lps);
        let p = v.voxel_to_world([1.0, 0.0, 0.0]);
        assert_eq!([p.x, p.y, p.z], [1.0, 2.7, 3.0]);
        assert_eq!(v.segment_name(5), Some("shaft"));
        // Without a LabelValue, Slicer's older numbering: segment N is label N + 1.
        assert_eq!(v.segment_name(2), Some("head"));
    }

    #[test]
    fn bad_files_say_why() {
        let l = Limits::default();
        assert_eq!(code(b"NRRD0009\n\n", &l), "malformed");
        assert_eq!(code(b"NRRD0004\ntype: uchar\n", &l), "truncated");
        assert_eq!(code(&nrrd(HEAD, &[0, 1, 2]), &l), "truncated");
        let h = HEAD.replace("uchar", "float");
        let mut data = Vec::new();
        for x in [0.0f32, 1.0, 2.5, 0.0, 0.0, 0.0, 0.0, 0.0] {
            data.extend_from_slice(&x.to_le_bytes());
        }
        let e = read("t.nrrd", &nrrd(&(h + "endian: little\n"), &data), &l).unwrap_err();
        assert_eq!(e.kind.code(), "bad_label_value");
        assert_eq!(e.place, "voxel (0, 1, 0)");
        assert_eq!(
            code(&nrrd(&HEAD.replace("raw", "bzip2"), &[]), &l),
            "unsupported"
        );
        assert_eq!(
            code(&nrrd(&(HEAD.to_string() + "data file: x.raw\n"), &[]), &l),
            "unsupported"
        );
        let layers = "type: uchar\ndimension: 4\nsizes: 2 2 2 2\nencoding: raw\nspace directions: none (1,0,0) (0,1,0) (0,0,1)\n";
        assert_eq!(code(&nrrd(layers, &[0; 16]), &l), "unsupported");
    }

    #[test]
    fn the_voxel_limit_comes_before_allocation() {
        let h = "type: ushort\ndimension: 3\nsizes: 100000 100000 100000\nencoding: gzip\n";
        let e = read("t.nrrd", &nrrd(h, &[]), &Limits::default()).unwrap_err();
        assert!(
            matches!(e.kind, VolumeErrorKind::LimitExceeded { .. }),
            "{e}"
        );
        let h = "type: uchar\ndimension: 3\nsizes: 512 512 1001\nencoding: raw\n";
        assert_eq!(code(&nrrd(h, &[]), &Limits::default()), "limit_exceeded");
        // 512 x 512 x 1000 passes the header check (and then finds no data).
        let h = "type: uchar\ndimension: 3\nsizes: 512 512 1000\nencoding: raw\n";
        assert_eq!(code(&nrrd(h, &[]), &Limits::default()), "truncated");
    }
}
