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

struct Header {
    fields: BTreeMap<String, (usize, String)>,
    keys: BTreeMap<String, String>,
    /// Offset of the first data byte.
    data_start: usize,
}

fn parse_header(file: &str, bytes: &[u8]) -> Result<Header, VolumeError> {
    let err = |line: usize, kind, detail: String| {
        VolumeError::new(file, format!("header line {line}"), kind, detail)
    };
    let mut fields = BTreeMap::new();
    let mut keys = BTreeMap::new();
    let mut pos = 0usize;
    let mut line_no = 0usize;
    loop {
        line_no += 1;
        if pos >= bytes.len() {
            return Err(err(
                line_no,
                VolumeErrorKind::Truncated,
                "the file ends inside the header (no blank line before the data)".into(),
            ));
        }
        if pos > MAX_HEADER_BYTES {
            return Err(err(
                line_no,
                VolumeErrorKind::Malformed,
                format!("the header is longer than {MAX_HEADER_BYTES} bytes"),
            ));
        }
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|e| pos + e)
            .unwrap_or(bytes.len());
        let raw = &bytes[pos..end];
        let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
        pos = (end + 1).min(bytes.len());
        let line = std::str::from_utf8(raw).map_err(|_| {
            err(
                line_no,
                VolumeErrorKind::Malformed,
                "the header line is not UTF-8 text".into(),
            )
        })?;
        if line_no == 1 {
            let ok = line.len() == 8
                && line.starts_with("NRRD000")
                && matches!(line.as_bytes()[7], b'1'..=b'5');
            if !ok {
                return Err(err(
                    1,
                    VolumeErrorKind::Malformed,
                    format!("the magic line is {line:?}, expected NRRD0001 to NRRD0005"),
                ));
            }
            continue;
        }
        if line.is_empty() {
            break;
        }
        if line.starts_with('#') {
            continue;
        }
        if let Some((k, v)) = line.split_once(":=") {
            keys.insert(k.to_string(), v.to_string());
            continue;
        }
        let Some((k, v)) = line.split_once(": ") else {
            return Err(err(
                line_no,
                VolumeErrorKind::Malformed,
                format!(
                    "expected `field: value` or `key:=value`, found {:?}",
                    short(line)
                ),
            ));
        };
        let k = k.trim().to_ascii_lowercase();
        if fields
            .insert(k.clone(), (line_no, v.trim().to_string()))
            .is_some()
        {
            return Err(err(
                line_no,
                VolumeErrorKind::Malformed,
                format!("the field `{k}` appears twice"),
            ));
        }
    }
    Ok(Header {
        fields,
        keys,
        data_start: pos,
    })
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

pub(super) fn read(file: &str, bytes: &[u8], limits: &Limits) -> Result<LabelVolume, VolumeError> {
    let h = parse_header(file, bytes)?;
    let field = |name: &str| h.fields.get(name).map(|(l, v)| (*l, v.as_str()));
    let err = |line: usize, kind, detail: String| {
        VolumeError::new(file, format!("header line {line}"), kind, detail)
    };
    let need = |name: &'static str| {
        field(name).ok_or_else(|| {
            VolumeError::new(
                file,
                "header",
                VolumeErrorKind::Malformed,
                format!("the required field `{name}` is missing"),
            )
        })
    };
    if let Some((l, _)) = field("data file").or(field("datafile")) {
        return Err(err(
            l,
            VolumeErrorKind::Unsupported,
            "a detached header (.nhdr with a separate data file); upload one .nrrd with the data attached".into(),
        ));
    }
    let (l, t) = need("type")?;
    let dt = data_type(t).ok_or_else(|| {
        err(
            l,
            VolumeErrorKind::Unsupported,
            format!("type {:?} is not an integer or real voxel type", short(t)),
        )
    })?;
    let (l, d) = need("dimension")?;
    let dim: usize = d.parse().map_err(|_| {
        err(
            l,
            VolumeErrorKind::Malformed,
            format!("dimension {:?} is not a number", short(d)),
        )
    })?;
    if !(1..=16).contains(&dim) {
        return Err(err(
            l,
            VolumeErrorKind::Malformed,
            format!("dimension is {dim}, expected 3"),
        ));
    }
    let (l, s) = need("sizes")?;
    let sizes: Vec<usize> = s
        .split_whitespace()
        .map(|x| x.parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            err(
                l,
                VolumeErrorKind::Malformed,
                format!("sizes {:?} are not whole numbers", short(s)),
            )
        })?;
    if sizes.len() != dim {
        return Err(err(
            l,
            VolumeErrorKind::Malformed,
            format!("{} sizes for dimension {dim}", sizes.len()),
        ));
    }
    let directions = match field("space directions") {
        Some((l, v)) => {
            let d = vectors(v).map_err(|e| {
                err(
                    l,
                    VolumeErrorKind::Malformed,
                    format!("space directions: {e}"),
                )
            })?;
            if d.len() != dim {
                return Err(err(
                    l,
                    VolumeErrorKind::Malformed,
                    format!("{} space directions for dimension {dim}", d.len()),
                ));
            }
            Some((l, d))
        }
        None => None,
    };
    // The spatial axes: those with a direction (or all, without space directions); a 4D
    // Slicer segmentation with one layer has a list axis of size 1, which drops out.
    let spatial: Vec<usize> = match &directions {
        Some((_, d)) => (0..dim).filter(|&a| d[a].is_some()).collect(),
        None => (0..dim).collect(),
    };
    if let Some(a) = (0..dim).find(|a| !spatial.contains(a) && sizes[*a] > 1) {
        return Err(err(
            need("sizes")?.0,
            VolumeErrorKind::Unsupported,
            format!(
                "axis {a} is not spatial and has {} entries: overlapping segments stored in {} layers; merge the segmentation into one label map (Slicer: one layer, segments that do not overlap)",
                sizes[a], sizes[a]
            ),
        ));
    }
    if spatial.len() != 3 {
        return Err(err(
            need("dimension")?.0,
            VolumeErrorKind::Unsupported,
            format!(
                "the volume has {} spatial axes; a label map has 3",
                spatial.len()
            ),
        ));
    }
    let dims = [sizes[spatial[0]], sizes[spatial[1]], sizes[spatial[2]]];
    let count = checked_voxels(file, "sizes", dims, limits)?;

    let frame_name = field("space").map(|(_, v)| v.to_ascii_lowercase());
    let (frame, flip_x) = match frame_name.as_deref() {
        Some("left-posterior-superior") | Some("lps") => (WorldFrame::Lps, false),
        Some("right-anterior-superior") | Some("ras") => (WorldFrame::Ras, false),
        // LAS is RAS with x mirrored.
        Some("left-anterior-superior") | Some("las") => (WorldFrame::Ras, true),
        _ => (WorldFrame::Unspecified, false),
    };
    let mut affine = Matrix4::identity();
    match &directions {
        Some((l, d)) => {
            for (c, &a) in spatial.iter().enumerate() {
                let v = d[a].as_ref().expect("spatial axes have a direction");
                if v.len() != 3 {
                    return Err(err(
                        *l,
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
        }
        None => {
            if let Some((l, v)) = field("spacings") {
                let sp: Vec<f64> = v
                    .split_whitespace()
                    .map(|x| x.parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| {
                        err(
                            l,
                            VolumeErrorKind::Malformed,
                            format!("spacings {:?} are not numbers", short(v)),
                        )
                    })?;
                if sp.len() != dim {
                    return Err(err(
                        l,
                        VolumeErrorKind::Malformed,
                        format!("{} spacings for dimension {dim}", sp.len()),
                    ));
                }
                for (c, &a) in spatial.iter().enumerate() {
                    affine[(c, c)] = if sp[a].is_finite() { sp[a] } else { 1.0 };
                }
            }
        }
    }
    if let Some((l, v)) = field("space origin") {
        let o = vector(v.trim())
            .map_err(|e| err(l, VolumeErrorKind::Malformed, format!("space origin: {e}")))?
            .unwrap_or_default();
        if o.len() != 3 {
            return Err(err(
                l,
                VolumeErrorKind::Malformed,
                "space origin must have 3 components".into(),
            ));
        }
        for r in 0..3 {
            affine[(r, 3)] = o[r];
        }
    }
    if let Some((l, v)) = field("space units") {
        let units: Vec<&str> = v.split_whitespace().map(|u| u.trim_matches('"')).collect();
        for (r, u) in units.iter().enumerate().take(3) {
            let f = match *u {
                "mm" | "" => 1.0,
                "cm" => 10.0,
                "m" => 1000.0,
                "um" | "µm" => 0.001,
                other => {
                    return Err(err(
                        l,
                        VolumeErrorKind::Unsupported,
                        format!("space unit {:?}; give the volume in mm", short(other)),
                    ))
                }
            };
            for c in 0..4 {
                affine[(r, c)] *= f;
            }
        }
    }
    if flip_x {
        for c in 0..4 {
            affine[(0, c)] = -affine[(0, c)];
        }
    }

    let big = match field("endian") {
        None => false,
        Some((_, "little")) => false,
        Some((_, "big")) => true,
        Some((l, v)) => {
            return Err(err(
                l,
                VolumeErrorKind::Malformed,
                format!("endian {:?}, expected little or big", short(v)),
            ))
        }
    };
    let (el, enc) = need("encoding")?;
    let skip_lines: usize = match field("line skip").or(field("lineskip")) {
        None => 0,
        Some((l, v)) => v.parse().map_err(|_| {
            err(
                l,
                VolumeErrorKind::Malformed,
                format!("line skip {:?}", short(v)),
            )
        })?,
    };
    let byte_skip: i64 = match field("byte skip").or(field("byteskip")) {
        None => 0,
        Some((l, v)) => match v.parse::<i64>() {
            Ok(n) if n >= -1 => n,
            _ => {
                return Err(err(
                    l,
                    VolumeErrorKind::Malformed,
                    format!("byte skip {:?}", short(v)),
                ))
            }
        },
    };
    let mut data = &bytes[h.data_start.min(bytes.len())..];
    for _ in 0..skip_lines {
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
    let offset = (bytes.len() - data.len()) as u64;
    let labels = match enc.to_ascii_lowercase().as_str() {
        "raw" => {
            let total = count * dt.size();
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
                dims,
                count,
                dt,
                big,
                None,
                offset + start as u64,
            )?
        }
        "gzip" | "gz" => {
            if byte_skip == -1 {
                return Err(err(
                    need("encoding")?.0,
                    VolumeErrorKind::Malformed,
                    "byte skip -1 is only allowed with raw encoding".into(),
                ));
            }
            let mut input = flate2::read::MultiGzDecoder::new(data);
            let skip = byte_skip as u64;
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
            decode(file, &mut input, dims, count, dt, big, None, offset).map_err(|mut e| {
                if e.kind == VolumeErrorKind::Truncated {
                    e.place = "gzip data".into();
                }
                e
            })?
        }
        "ascii" | "text" | "txt" => ascii(file, data, dims, count)?,
        other => {
            return Err(err(
                el,
                VolumeErrorKind::Unsupported,
                format!(
                    "encoding {:?}; save the volume with raw or gzip encoding",
                    short(other)
                ),
            ))
        }
    };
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
