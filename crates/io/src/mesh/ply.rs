//! PLY, ASCII and binary (both byte orders). Reads `vertex` x/y/z and the `face` index list;
//! every other property and element is skipped by its declared type.

use super::{check_coord, limit_error, line_text, push_fan, shorten, Lines, MeshFormat};
use crate::error::{MeshError, MeshErrorKind, Place};
use crate::limits::{LimitName, Limits};
use boneset_engine::Mesh;
use nalgebra::Point3;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn is_int(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }
}

enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

struct Prop {
    name: String,
    kind: Kind,
}

struct Element {
    name: String,
    count: u64,
    props: Vec<Prop>,
    line: usize,
}

impl Element {
    /// A lower bound on the bytes one item takes (binary: exact scalar sizes; ASCII: one byte
    /// per value), so counts can be checked against the file size before allocating.
    fn min_item_bytes(&self, enc: Encoding) -> u64 {
        self.props
            .iter()
            .map(|p| match (enc, &p.kind) {
                (Encoding::Ascii, _) => 1,
                (_, Kind::Scalar(s)) => s.size() as u64,
                (_, Kind::List { count, .. }) => count.size() as u64,
            })
            .sum()
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Encoding {
    Ascii,
    Le,
    Be,
}

struct Header {
    enc: Encoding,
    elements: Vec<Element>,
    /// Byte offset of the body.
    body: usize,
    /// Number of header lines (the body starts on the next line).
    lines: usize,
}

pub(super) fn detect(file: &str, bytes: &[u8]) -> Result<MeshFormat, MeshError> {
    Ok(match parse_header(file, bytes)?.enc {
        Encoding::Ascii => MeshFormat::PlyAscii,
        Encoding::Le => MeshFormat::PlyBinaryLittleEndian,
        Encoding::Be => MeshFormat::PlyBinaryBigEndian,
    })
}

/// A header line that is not well-formed PLY.
fn malformed_at(file: &str, line: usize, msg: String) -> MeshError {
    MeshError::new(file, Place::Line(line), MeshErrorKind::Malformed, msg)
}

/// A header line that is PLY, but not what this reader reads.
fn unsupported_at(file: &str, line: usize, msg: String) -> MeshError {
    MeshError::new(file, Place::Line(line), MeshErrorKind::Unsupported, msg)
}

/// Reads the header up to `end_header`: the encoding, and the elements with their
/// properties, which say how to read (or skip) every value of the body.
fn parse_header(file: &str, bytes: &[u8]) -> Result<Header, MeshError> {
    let mut lines = Lines::new(bytes);
    match lines.next() {
        Some((_, b"ply")) => {}
        _ => {
            return Err(malformed_at(
                file,
                1,
                "a PLY file must start with the line `ply`".into(),
            ))
        }
    }
    let mut enc = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut last = 1;
    loop {
        let Some((ln, raw)) = lines.next() else {
            return Err(MeshError::new(
                file,
                Place::Line(last),
                MeshErrorKind::Truncated,
                "the PLY header has no `end_header` line: the file is truncated or damaged",
            ));
        };
        last = ln;
        let text = line_text(file, ln, raw)?;
        let mut t = text.split_ascii_whitespace();
        match t.next() {
            None | Some("comment") | Some("obj_info") => {}
            Some("format") => {
                if enc.is_some() {
                    return Err(malformed_at(file, ln, "a second `format` line".into()));
                }
                enc = Some(format_line(file, ln, t)?);
            }
            Some("element") => {
                let element = element_line(file, ln, t, &elements)?;
                elements.push(element);
            }
            Some("property") => {
                let Some(el) = elements.last_mut() else {
                    return Err(malformed_at(
                        file,
                        ln,
                        "a `property` before any `element`".into(),
                    ));
                };
                el.props.push(property_line(file, ln, t)?);
            }
            Some("end_header") => break,
            Some(other) => {
                return Err(malformed_at(
                    file,
                    ln,
                    format!("unknown PLY header line starting with `{}`", shorten(other)),
                ))
            }
        }
    }
    let Some(enc) = enc else {
        return Err(malformed_at(
            file,
            last,
            "the PLY header has no `format` line".into(),
        ));
    };
    Ok(Header {
        enc,
        elements,
        body: lines.pos(),
        lines: last,
    })
}

/// The rest of a `format` line: the encoding, then the version (only 1.0 exists).
fn format_line(
    file: &str,
    ln: usize,
    mut t: std::str::SplitAsciiWhitespace<'_>,
) -> Result<Encoding, MeshError> {
    let enc = match t.next() {
        Some("ascii") => Encoding::Ascii,
        Some("binary_little_endian") => Encoding::Le,
        Some("binary_big_endian") => Encoding::Be,
        other => {
            return Err(unsupported_at(
                file,
                ln,
                format!(
                    "unknown PLY format `{}`; expected ascii, binary_little_endian \
                     or binary_big_endian",
                    shorten(other.unwrap_or(""))
                ),
            ))
        }
    };
    match t.next() {
        Some("1.0") | Some("1") => Ok(enc),
        v => Err(unsupported_at(
            file,
            ln,
            format!(
                "PLY version `{}`; only version 1.0 exists",
                shorten(v.unwrap_or(""))
            ),
        )),
    }
}

/// The rest of an `element` line: a new element's name and count (its properties follow on
/// their own lines).
fn element_line(
    file: &str,
    ln: usize,
    mut t: std::str::SplitAsciiWhitespace<'_>,
    elements: &[Element],
) -> Result<Element, MeshError> {
    let (Some(name), Some(count), None) = (t.next(), t.next(), t.next()) else {
        return Err(malformed_at(
            file,
            ln,
            "expected `element <name> <count>`".into(),
        ));
    };
    let count = count.parse::<u64>().map_err(|_| {
        malformed_at(
            file,
            ln,
            format!("element count `{}` is not a whole number", shorten(count)),
        )
    })?;
    if elements.iter().any(|e| e.name == name) {
        return Err(malformed_at(
            file,
            ln,
            format!("a second element `{}`", shorten(name)),
        ));
    }
    Ok(Element {
        name: name.to_string(),
        count,
        props: Vec::new(),
        line: ln,
    })
}

/// The rest of a `property` line: a scalar property, or a list with its count and item types.
fn property_line(
    file: &str,
    ln: usize,
    t: std::str::SplitAsciiWhitespace<'_>,
) -> Result<Prop, MeshError> {
    let words: Vec<&str> = t.collect();
    let ty = |w: &str| {
        Scalar::parse(w).ok_or_else(|| {
            unsupported_at(
                file,
                ln,
                format!(
                    "unknown property type `{}`; PLY types are char uchar short \
                     ushort int uint float double (or int8 ... float64)",
                    shorten(w)
                ),
            )
        })
    };
    let (kind, name) = match words.as_slice() {
        ["list", c, i, name] => {
            let count = ty(c)?;
            if !count.is_int() {
                return Err(malformed_at(
                    file,
                    ln,
                    format!("list count type `{c}` must be an integer type"),
                ));
            }
            (
                Kind::List {
                    count,
                    item: ty(i)?,
                },
                name,
            )
        }
        [t, name] if *t != "list" => (Kind::Scalar(ty(t)?), name),
        _ => {
            return Err(malformed_at(
                file,
                ln,
                "expected `property <type> <name>` or `property list <count type> \
                 <item type> <name>`"
                    .into(),
            ))
        }
    };
    Ok(Prop {
        name: name.to_string(),
        kind,
    })
}

#[derive(Clone, Copy)]
enum Num {
    Int(i64),
    Float(f64),
}

impl Num {
    fn as_f64(self) -> f64 {
        match self {
            Num::Int(i) => i as f64,
            Num::Float(f) => f,
        }
    }
}

/// Where the body's values come from: binary bytes or ASCII tokens.
trait Source {
    /// Where the next value starts.
    fn place(&mut self) -> Place;
    fn read(&mut self, t: Scalar, what: &dyn Fn() -> String) -> Result<Num, MeshError>;
    fn skip(&mut self, n: u64, t: Scalar, what: &dyn Fn() -> String) -> Result<(), MeshError>;
    /// Whether anything but whitespace is left.
    fn leftover(&mut self) -> Option<String>;
}

struct Binary<'a> {
    file: &'a str,
    b: &'a [u8],
    pos: usize,
    big: bool,
}

impl Binary<'_> {
    fn truncated(&self, what: &dyn Fn() -> String) -> MeshError {
        MeshError::new(
            self.file,
            Place::Byte(self.pos as u64),
            MeshErrorKind::Truncated,
            format!(
                "the file ends inside {}: it is truncated, or the header's counts or types are \
                 wrong",
                what()
            ),
        )
    }
}

impl Source for Binary<'_> {
    fn place(&mut self) -> Place {
        Place::Byte(self.pos as u64)
    }

    fn read(&mut self, t: Scalar, what: &dyn Fn() -> String) -> Result<Num, MeshError> {
        let n = t.size();
        let Some(s) = self.b.get(self.pos..self.pos.saturating_add(n)) else {
            return Err(self.truncated(what));
        };
        let mut a = [0u8; 8];
        a[..n].copy_from_slice(s);
        if self.big {
            a[..n].reverse();
        }
        self.pos += n;
        Ok(match t {
            Scalar::I8 => Num::Int(i64::from(a[0] as i8)),
            Scalar::U8 => Num::Int(i64::from(a[0])),
            Scalar::I16 => Num::Int(i64::from(i16::from_le_bytes([a[0], a[1]]))),
            Scalar::U16 => Num::Int(i64::from(u16::from_le_bytes([a[0], a[1]]))),
            Scalar::I32 => Num::Int(i64::from(i32::from_le_bytes([a[0], a[1], a[2], a[3]]))),
            Scalar::U32 => Num::Int(i64::from(u32::from_le_bytes([a[0], a[1], a[2], a[3]]))),
            Scalar::F32 => Num::Float(f64::from(f32::from_le_bytes([a[0], a[1], a[2], a[3]]))),
            Scalar::F64 => Num::Float(f64::from_le_bytes(a)),
        })
    }

    fn skip(&mut self, n: u64, t: Scalar, what: &dyn Fn() -> String) -> Result<(), MeshError> {
        let left = (self.b.len() - self.pos) as u64;
        match n.checked_mul(t.size() as u64) {
            Some(len) if len <= left => {
                self.pos += len as usize;
                Ok(())
            }
            _ => Err(self.truncated(what)),
        }
    }

    fn leftover(&mut self) -> Option<String> {
        let left = self.b.len() - self.pos;
        (left > 0).then(|| format!("{left} bytes"))
    }
}

struct Ascii<'a> {
    file: &'a str,
    b: &'a [u8],
    pos: usize,
    line: usize,
}

impl<'a> Ascii<'a> {
    fn skip_space(&mut self) {
        while let Some(&c) = self.b.get(self.pos) {
            if !c.is_ascii_whitespace() {
                break;
            }
            if c == b'\n' {
                self.line += 1;
            }
            self.pos += 1;
        }
    }

    fn token(&mut self) -> Option<(&'a [u8], usize)> {
        self.skip_space();
        let start = self.pos;
        while self
            .b
            .get(self.pos)
            .is_some_and(|c| !c.is_ascii_whitespace())
        {
            self.pos += 1;
        }
        (self.pos > start).then(|| (&self.b[start..self.pos], self.line))
    }
}

impl Source for Ascii<'_> {
    fn place(&mut self) -> Place {
        self.skip_space();
        Place::Line(self.line)
    }

    fn read(&mut self, t: Scalar, what: &dyn Fn() -> String) -> Result<Num, MeshError> {
        let Some((tok, line)) = self.token() else {
            return Err(MeshError::new(
                self.file,
                Place::Line(self.line),
                MeshErrorKind::Truncated,
                format!(
                    "the file ends inside {}: it is truncated, or the header's counts are wrong",
                    what()
                ),
            ));
        };
        let text = line_text(self.file, line, tok)?;
        let bad = |expected: &str| {
            MeshError::new(
                self.file,
                Place::Line(line),
                MeshErrorKind::Malformed,
                format!("{}: `{}` is not {expected}", what(), shorten(text)),
            )
        };
        if t.is_int() {
            text.parse::<i64>()
                .map(Num::Int)
                .map_err(|_| bad("an integer"))
        } else {
            text.parse::<f64>()
                .map(Num::Float)
                .map_err(|_| bad("a number"))
        }
    }

    fn skip(&mut self, n: u64, t: Scalar, what: &dyn Fn() -> String) -> Result<(), MeshError> {
        for _ in 0..n {
            self.read(t, what)?;
        }
        Ok(())
    }

    fn leftover(&mut self) -> Option<String> {
        self.token().map(|_| "more values".to_string())
    }
}

/// Where the mesh is in a PLY's elements: which element holds the vertices and which the
/// faces, which vertex property is which axis, and which face property the vertex indices.
struct Layout {
    /// The `vertex` element's index.
    vi: usize,
    /// The `face` element's index.
    fi: usize,
    /// Per vertex property, the axis it is (x, y, z), if any.
    axis_of: Vec<Option<usize>>,
    /// The `face` element's index list property.
    index_prop: usize,
}

pub(super) fn read(file: &str, bytes: &[u8], limits: &Limits) -> Result<Mesh, MeshError> {
    let h = parse_header(file, bytes)?;
    let layout = layout(file, bytes, &h, limits)?;
    let mut src: Box<dyn Source> = match h.enc {
        Encoding::Ascii => Box::new(Ascii {
            file,
            b: bytes,
            pos: h.body,
            line: h.lines + 1,
        }),
        enc => Box::new(Binary {
            file,
            b: bytes,
            pos: h.body,
            big: enc == Encoding::Be,
        }),
    };
    let mesh = read_body(file, &h, &layout, src.as_mut(), limits)?;
    if let Some(what) = src.leftover() {
        return Err(MeshError::new(
            file,
            src.place(),
            MeshErrorKind::Malformed,
            format!(
                "{what} follow the last element the header declares: the header's element \
                 counts do not match the data"
            ),
        ));
    }
    Ok(mesh)
}

/// The header's [`Layout`], checked before anything is allocated: the elements and properties
/// a mesh needs, the counts within `limits`, and enough bytes after the header for them.
fn layout(file: &str, bytes: &[u8], h: &Header, limits: &Limits) -> Result<Layout, MeshError> {
    let unsupported = |line: usize, msg: String| {
        MeshError::new(file, Place::Line(line), MeshErrorKind::Unsupported, msg)
    };
    let Some(vi) = h.elements.iter().position(|e| e.name == "vertex") else {
        return Err(unsupported(
            h.lines,
            "the PLY header declares no `vertex` element".into(),
        ));
    };
    let Some(fi) = h.elements.iter().position(|e| e.name == "face") else {
        return Err(MeshError::new(
            file,
            Place::Line(h.lines),
            MeshErrorKind::Empty,
            "the PLY has no `face` element: it is a point cloud, not a surface mesh",
        ));
    };
    let (ve, fe) = (&h.elements[vi], &h.elements[fi]);
    let mut axis_of = vec![None; ve.props.len()];
    for (axis, name) in ["x", "y", "z"].iter().enumerate() {
        let Some(p) = ve
            .props
            .iter()
            .position(|p| p.name == *name && matches!(p.kind, Kind::Scalar(_)))
        else {
            return Err(unsupported(
                ve.line,
                format!("the `vertex` element has no scalar property `{name}`"),
            ));
        };
        axis_of[p] = Some(axis);
    }
    let Some(index_prop) = fe.props.iter().position(|p| {
        (p.name == "vertex_indices" || p.name == "vertex_index")
            && matches!(p.kind, Kind::List { item, .. } if item.is_int())
    }) else {
        return Err(unsupported(
            fe.line,
            "the `face` element has no integer list property `vertex_indices` (or \
             `vertex_index`)"
                .into(),
        ));
    };
    check_counts(file, bytes, h, ve, fe, limits)?;
    Ok(Layout {
        vi,
        fi,
        axis_of,
        index_prop,
    })
}

/// The declared vertex and face counts within `limits`, and enough bytes after the header
/// for every element: checked before the vertices and faces are allocated.
fn check_counts(
    file: &str,
    bytes: &[u8],
    h: &Header,
    ve: &Element,
    fe: &Element,
    limits: &Limits,
) -> Result<(), MeshError> {
    if ve.count > limits.max_vertices_per_mesh() as u64 {
        return Err(limit_error(
            file,
            Place::Line(ve.line),
            format!("{} vertices (more than 3 per allowed triangle)", ve.count),
            LimitName::MaxTrianglesPerMesh,
            limits.max_triangles_per_mesh as u64,
        ));
    }
    if fe.count > limits.max_triangles_per_mesh as u64 {
        return Err(limit_error(
            file,
            Place::Line(fe.line),
            format!("{} faces", fe.count),
            LimitName::MaxTrianglesPerMesh,
            limits.max_triangles_per_mesh as u64,
        ));
    }
    // Before allocating: the declared counts must fit in what follows the header.
    let left = (bytes.len() - h.body) as u64;
    let need = h.elements.iter().fold(0u64, |acc, e| {
        acc.saturating_add(e.count.saturating_mul(e.min_item_bytes(h.enc)))
    });
    if need > left {
        let place = match h.enc {
            Encoding::Ascii => Place::Line(h.lines + 1),
            _ => Place::Byte(h.body as u64),
        };
        return Err(MeshError::new(
            file,
            place,
            MeshErrorKind::Truncated,
            format!(
                "the header declares {} vertices and {} faces, which need at least {need} bytes, \
                 but only {left} bytes follow the header: the file is truncated",
                ve.count, fe.count
            ),
        ));
    }
    Ok(())
}

/// Every element of the body in the header's order: the vertices and the faces (polygons
/// split into fans), other elements and properties skipped.
fn read_body(
    file: &str,
    h: &Header,
    layout: &Layout,
    src: &mut dyn Source,
    limits: &Limits,
) -> Result<Mesh, MeshError> {
    let Layout {
        vi,
        fi,
        ref axis_of,
        index_prop,
    } = *layout;
    let nv = h.elements[vi].count as usize;
    let mut vertices = Vec::with_capacity(nv);
    let mut triangles = Vec::with_capacity(h.elements[fi].count as usize);
    let mut poly: Vec<u32> = Vec::new();
    for (ei, el) in h.elements.iter().enumerate() {
        if el.props.is_empty() {
            continue;
        }
        for item in 0..el.count {
            let what = || format!("{} {item} of {}", el.name, el.count);
            let mut p = [0f64; 3];
            for (pi, prop) in el.props.iter().enumerate() {
                match prop.kind {
                    Kind::Scalar(t) => {
                        let place = src.place();
                        let v = src.read(t, &what)?;
                        if ei == vi {
                            if let Some(axis) = axis_of[pi] {
                                p[axis] = v.as_f64();
                                check_coord(file, place, p[axis], || {
                                    format!("coordinate {} of vertex {item}", prop.name)
                                })?;
                            }
                        }
                    }
                    Kind::List { count, item: it } => {
                        let place = src.place();
                        let n = list_len(file, src, count, &what)?;
                        if ei != fi || pi != index_prop {
                            src.skip(n, it, &what)?;
                            continue;
                        }
                        if n < 3 {
                            return Err(MeshError::new(
                                file,
                                place,
                                MeshErrorKind::Malformed,
                                format!("face {item} has {n} vertices, a face needs at least 3"),
                            ));
                        }
                        read_polygon(file, src, n, it, nv, item, &what, &mut poly)?;
                        push_fan(file, place, &poly, &mut triangles, limits)?;
                    }
                }
            }
            if ei == vi {
                vertices.push(Point3::new(p[0], p[1], p[2]));
            }
        }
    }
    Ok(Mesh {
        vertices,
        triangles,
    })
}

/// The length of the list that starts here.
fn list_len(
    file: &str,
    src: &mut dyn Source,
    count: Scalar,
    what: &dyn Fn() -> String,
) -> Result<u64, MeshError> {
    let place = src.place();
    match src.read(count, what)? {
        Num::Int(n) if n >= 0 => Ok(n as u64),
        other => Err(MeshError::new(
            file,
            place,
            MeshErrorKind::Malformed,
            format!("{}: list length {} is negative", what(), other.as_f64()),
        )),
    }
}

/// The `n` vertex indices of face `item` into `poly`, each checked against the `nv`
/// vertices.
#[allow(clippy::too_many_arguments)]
fn read_polygon(
    file: &str,
    src: &mut dyn Source,
    n: u64,
    it: Scalar,
    nv: usize,
    item: u64,
    what: &dyn Fn() -> String,
    poly: &mut Vec<u32>,
) -> Result<(), MeshError> {
    poly.clear();
    for _ in 0..n {
        let place = src.place();
        let idx = match src.read(it, what)? {
            Num::Int(i) => i,
            Num::Float(f) => f as i64,
        };
        if idx < 0 || idx as u64 >= nv as u64 {
            return Err(MeshError::new(
                file,
                place,
                MeshErrorKind::IndexOutOfRange,
                format!(
                    "face {item} refers to vertex {idx}, but the file has \
                     {nv} vertices (indices 0 to {})",
                    nv as i64 - 1
                ),
            ));
        }
        poly.push(idx as u32);
    }
    Ok(())
}
