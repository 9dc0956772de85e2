//! Mesh readers: binary and ASCII STL, PLY (ASCII and binary, both byte orders), OBJ.
//!
//! Written by hand on purpose: no maintained crate reads all three formats with the error
//! reporting an upload API needs (file, line or byte offset, what is wrong) and with size checks
//! before allocation, so a hostile header cannot make us allocate gigabytes.

mod obj;
mod ply;
mod stl;

use crate::error::{limit_detail, MeshError, MeshErrorKind, Place, LIMIT_ADVICE_MESH};
use crate::limits::{LimitName, Limits, MAX_COORDINATE_MM};
use boneset_engine::Mesh;
use foldhash::{HashMap, HashMapExt};
use nalgebra::Point3;
use std::path::Path;

/// The file formats the readers and writers know.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MeshFormat {
    /// Binary STL: 80-byte header, u32 triangle count, 50 bytes per triangle (f32).
    StlBinary,
    /// ASCII STL (`solid ... facet normal ... vertex ... endsolid`).
    StlAscii,
    /// ASCII PLY.
    PlyAscii,
    /// Binary little-endian PLY.
    PlyBinaryLittleEndian,
    /// Binary big-endian PLY.
    PlyBinaryBigEndian,
    /// Wavefront OBJ (geometry only: `v` and `f`).
    Obj,
}

impl MeshFormat {
    /// The usual file extension (without the dot).
    pub fn extension(self) -> &'static str {
        match self {
            MeshFormat::StlBinary | MeshFormat::StlAscii => "stl",
            MeshFormat::PlyAscii
            | MeshFormat::PlyBinaryLittleEndian
            | MeshFormat::PlyBinaryBigEndian => "ply",
            MeshFormat::Obj => "obj",
        }
    }

    /// A short human name, e.g. `binary STL`.
    pub fn name(self) -> &'static str {
        match self {
            MeshFormat::StlBinary => "binary STL",
            MeshFormat::StlAscii => "ASCII STL",
            MeshFormat::PlyAscii => "ASCII PLY",
            MeshFormat::PlyBinaryLittleEndian => "binary little-endian PLY",
            MeshFormat::PlyBinaryBigEndian => "binary big-endian PLY",
            MeshFormat::Obj => "OBJ",
        }
    }
}

/// Total triangle area below which a mesh counts as degenerate, mm².
pub const MIN_MESH_AREA_MM2: f64 = 1e-9;

/// Read a mesh from its bytes, detecting the format from the content and, where the content is
/// ambiguous, from the extension of `file` (which is also the name used in errors).
///
/// STL vertices are merged by exact position, so the mesh is indexed and connected; PLY and
/// OBJ polygons are fan-triangulated. Errors name the file, the line or byte offset, and what is
/// wrong; limits are checked before anything large is allocated.
pub fn read_mesh(file: &str, bytes: &[u8], limits: &Limits) -> Result<Mesh, MeshError> {
    limits
        .validate()
        .map_err(|e| MeshError::new(file, Place::File, MeshErrorKind::BadLimits, e.to_string()))?;
    if bytes.len() as u64 > limits.max_mesh_bytes {
        return Err(limit_error(
            file,
            Place::File,
            format!("a file of {} bytes", bytes.len()),
            LimitName::MaxMeshBytes,
            limits.max_mesh_bytes,
        ));
    }
    let mesh = match detect_format(file, bytes)? {
        MeshFormat::StlBinary => stl::read_binary(file, bytes, limits)?,
        MeshFormat::StlAscii => stl::read_ascii(file, bytes, limits)?,
        MeshFormat::PlyAscii
        | MeshFormat::PlyBinaryLittleEndian
        | MeshFormat::PlyBinaryBigEndian => ply::read(file, bytes, limits)?,
        MeshFormat::Obj => obj::read(file, bytes, limits)?,
    };
    finish(file, mesh)
}

/// Read a mesh file from disk (see [`read_mesh`]); the size limit is checked before reading.
pub fn read_mesh_file(path: &Path, limits: &Limits) -> Result<Mesh, MeshError> {
    let name = path.display().to_string();
    let io = |e: std::io::Error| {
        MeshError::new(
            &name,
            Place::File,
            MeshErrorKind::Io,
            format!("cannot read the file: {e}"),
        )
    };
    let bytes = crate::bounded::read_bounded(path, limits.max_mesh_bytes).map_err(|e| match e {
        crate::bounded::ReadError::Io(e) => io(e),
        crate::bounded::ReadError::TooLarge(len) => limit_error(
            &name,
            Place::File,
            format!("a file of {len} bytes"),
            LimitName::MaxMeshBytes,
            limits.max_mesh_bytes,
        ),
    })?;
    read_mesh(&name, &bytes, limits)
}

/// Decide the format of a mesh file from its content, using the extension of `file` only where
/// the content leaves a choice (a damaged binary STL, a text file without a telling first line).
///
/// A binary STL is recognised by its size (`84 + 50 * count == length`) even when its header
/// begins with `solid`, as many exporters write.
pub fn detect_format(file: &str, bytes: &[u8]) -> Result<MeshFormat, MeshError> {
    let ext = file
        .rsplit_once('.')
        .map(|(_, e)| e.to_ascii_lowercase())
        .unwrap_or_default();
    if bytes.starts_with(b"ply") && matches!(bytes.get(3), Some(b'\n' | b'\r')) {
        return ply::detect(file, bytes);
    }
    if let Some(n) = stl::binary_count(bytes) {
        if 84 + 50 * u64::from(n) == bytes.len() as u64 {
            return Ok(MeshFormat::StlBinary);
        }
    }
    let text = skip_bom_and_space(bytes);
    let head = &bytes[..bytes.len().min(1024)];
    if text.len() >= 5 && text[..5].eq_ignore_ascii_case(b"solid") {
        // A binary STL with a "solid" header and a wrong size: report it as binary, where the
        // size mismatch is the useful message.
        if head
            .iter()
            .any(|&c| c < 0x20 && !matches!(c, b'\t' | b'\n' | b'\r'))
        {
            return Ok(MeshFormat::StlBinary);
        }
        return Ok(MeshFormat::StlAscii);
    }
    match ext.as_str() {
        "stl" => return Ok(MeshFormat::StlBinary),
        "ply" => {
            return Err(MeshError::new(
                file,
                Place::Byte(0),
                MeshErrorKind::Malformed,
                format!(
                    "a PLY file starts with the line `ply`, this one starts with `{}`; \
                     the file is damaged or not a PLY file",
                    preview(bytes)
                ),
            ))
        }
        "obj" => return Ok(MeshFormat::Obj),
        _ => {}
    }
    if obj::looks_like_obj(bytes) {
        return Ok(MeshFormat::Obj);
    }
    Err(MeshError::new(
        file,
        Place::File,
        MeshErrorKind::UnknownFormat,
        format!(
            "not a mesh format this server reads: expected binary STL (84-byte header, then 50 \
             bytes per triangle), ASCII STL (starting with `solid`), PLY (starting with `ply`) or \
             OBJ (`v` and `f` lines); the file starts with `{}`",
            preview(bytes)
        ),
    ))
}

/// The first bytes of a file, escaped, for messages.
fn preview(bytes: &[u8]) -> String {
    let head = &bytes[..bytes.len().min(24)];
    if head.is_empty() {
        return "(nothing: the file is empty)".into();
    }
    head.escape_ascii().to_string()
}

fn skip_bom_and_space(bytes: &[u8]) -> &[u8] {
    let b = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let start = b
        .iter()
        .position(|c| !c.is_ascii_whitespace())
        .unwrap_or(b.len());
    &b[start..]
}

/// A polygon (an OBJ face, a PLY face list) as a fan of triangles around its first vertex
/// into `triangles`, while they stay within the triangle limit; `place` is where the
/// polygon was read, for the error.
fn push_fan(
    file: &str,
    place: Place,
    poly: &[u32],
    triangles: &mut Vec<[u32; 3]>,
    limits: &Limits,
) -> Result<(), MeshError> {
    for k in 1..poly.len() - 1 {
        if triangles.len() >= limits.max_triangles_per_mesh {
            return Err(limit_error(
                file,
                place,
                format!(
                    "more than {} triangles after splitting polygons",
                    limits.max_triangles_per_mesh
                ),
                LimitName::MaxTrianglesPerMesh,
                limits.max_triangles_per_mesh as u64,
            ));
        }
        triangles.push([poly[0], poly[k], poly[k + 1]]);
    }
    Ok(())
}

pub(crate) fn limit_error(
    file: &str,
    place: Place,
    found: impl std::fmt::Display,
    limit: LimitName,
    max: u64,
) -> MeshError {
    MeshError::new(
        file,
        place,
        MeshErrorKind::LimitExceeded { limit, max },
        limit_detail(found, limit, max, LIMIT_ADVICE_MESH),
    )
}

/// Check one coordinate read at `place`.
pub(crate) fn check_coord(
    file: &str,
    place: Place,
    v: f64,
    what: impl FnOnce() -> String,
) -> Result<(), MeshError> {
    if v.is_finite() && v.abs() <= MAX_COORDINATE_MM {
        return Ok(());
    }
    let what = what();
    if !v.is_finite() {
        return Err(MeshError::new(
            file,
            place,
            MeshErrorKind::NonFinite,
            format!("{what} is {v}, not a finite number; repair or re-export the mesh"),
        ));
    }
    if v.abs() > MAX_COORDINATE_MM {
        return Err(MeshError::new(
            file,
            place,
            MeshErrorKind::OutOfRange,
            format!(
                "{what} is {v}, beyond ±{MAX_COORDINATE_MM} mm; coordinates must be millimetres \
                 of a bone"
            ),
        ));
    }
    Ok(())
}

/// The shared last step: a mesh must have triangles and a non-zero area.
fn finish(file: &str, mesh: Mesh) -> Result<Mesh, MeshError> {
    if mesh.triangles.is_empty() {
        return Err(MeshError::new(
            file,
            Place::File,
            MeshErrorKind::Empty,
            format!(
                "the mesh has no triangles ({} vertices); a fragment needs its surface as a \
                 triangle or polygon mesh, not a point cloud",
                mesh.vertices.len()
            ),
        ));
    }
    let area = area(&mesh);
    if area.is_nan() || area < MIN_MESH_AREA_MM2 {
        return Err(MeshError::new(
            file,
            Place::File,
            MeshErrorKind::ZeroArea,
            format!(
                "the {} triangles have a total area of {area:e} mm², below {MIN_MESH_AREA_MM2:e} \
                 mm²: every triangle is degenerate; check the export (units, scaling)",
                mesh.triangles.len()
            ),
        ));
    }
    Ok(mesh)
}

/// Like [`Mesh::area`], but never indexes out of bounds.
fn area(mesh: &Mesh) -> f64 {
    let v = |i: u32| mesh.vertices.get(i as usize).copied();
    mesh.triangles
        .iter()
        .filter_map(|t| Some((v(t[0])?, v(t[1])?, v(t[2])?)))
        .map(|(a, b, c)| (b - a).cross(&(c - a)).norm() * 0.5)
        .sum()
}

/// Merge vertices with exactly the same coordinates (+0 and -0 are one position: a soup
/// whose exporter wrote -0 on one side of an edge would otherwise stay cracked there) and
/// drop the triangles that collapse. What the STL readers do while reading, for a mesh in
/// memory (the generator's triangle soups).
pub fn weld_exact(mesh: &Mesh) -> Mesh {
    let mut welder = Welder::with_capacity(mesh.vertices.len());
    let remap: Vec<u32> = mesh
        .vertices
        .iter()
        .map(|p| welder.index([p.x, p.y, p.z]))
        .collect();
    let triangles = mesh
        .triangles
        .iter()
        .map(|t| t.map(|i| remap[i as usize]))
        .filter(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2])
        .collect();
    Mesh {
        vertices: welder.vertices,
        triangles,
    }
}

/// Merges vertices of a triangle soup by exact position (+0 and -0 are one position). The map
/// is only looked up: vertices are numbered in input order, whatever its per-process seed.
struct Welder {
    map: HashMap<[u64; 3], u32>,
    vertices: Vec<Point3<f64>>,
}

impl Welder {
    fn with_capacity(n: usize) -> Self {
        Welder {
            map: HashMap::with_capacity(n),
            vertices: Vec::with_capacity(n),
        }
    }

    fn index(&mut self, p: [f64; 3]) -> u32 {
        let key = p.map(|c| (c + 0.0).to_bits());
        let next = self.vertices.len() as u32;
        *self.map.entry(key).or_insert_with(|| {
            self.vertices.push(Point3::new(p[0], p[1], p[2]));
            next
        })
    }
}

/// Lines of a text file with their 1-based numbers; `\r\n` and `\n` both end a line.
pub(crate) struct Lines<'a> {
    bytes: &'a [u8],
    pos: usize,
    line: usize,
}

impl<'a> Lines<'a> {
    pub(crate) fn new(bytes: &'a [u8]) -> Self {
        Lines {
            bytes,
            pos: 0,
            line: 0,
        }
    }

    /// Byte offset just after the last line returned.
    pub(crate) fn pos(&self) -> usize {
        self.pos
    }
}

impl<'a> Iterator for Lines<'a> {
    type Item = (usize, &'a [u8]);

    fn next(&mut self) -> Option<Self::Item> {
        let rest = self.bytes.get(self.pos..)?;
        if rest.is_empty() {
            return None;
        }
        let (line, used) = match rest.iter().position(|&c| c == b'\n') {
            Some(i) => (&rest[..i], i + 1),
            None => (rest, rest.len()),
        };
        self.pos += used;
        self.line += 1;
        Some((self.line, line.strip_suffix(b"\r").unwrap_or(line)))
    }
}

/// A text line as `&str`, or an error saying the file is not text there.
pub(crate) fn line_text<'a>(
    file: &str,
    line: usize,
    bytes: &'a [u8],
) -> Result<&'a str, MeshError> {
    std::str::from_utf8(bytes).map_err(|e| {
        MeshError::new(
            file,
            Place::Line(line),
            MeshErrorKind::Malformed,
            format!(
                "binary data in a text file (byte {} of the line is not UTF-8 text); the file is \
                 damaged or not in the format its content starts with",
                e.valid_up_to() + 1
            ),
        )
    })
}

/// Parse a decimal number token of a text format (Rust's syntax accepts `nan`/`inf`, which
/// [`check_coord`] then rejects with a clear message).
/// `what` names the value for the message and is only called on an error (it allocates,
/// and a text mesh has millions of numbers).
pub(crate) fn parse_number(
    file: &str,
    line: usize,
    tok: &str,
    what: impl FnOnce() -> String,
) -> Result<f64, MeshError> {
    tok.parse::<f64>().map_err(|_| {
        MeshError::new(
            file,
            Place::Line(line),
            MeshErrorKind::Malformed,
            format!("{}: `{}` is not a number", what(), shorten(tok)),
        )
    })
}

/// A token cut to a readable length for messages.
pub(crate) fn shorten(s: &str) -> String {
    let mut out: String = s.chars().take(40).flat_map(char::escape_debug).collect();
    if s.chars().count() > 40 {
        out.push('…');
    }
    out
}
