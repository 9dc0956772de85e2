//! STL, binary and ASCII. STL stores a triangle soup; vertices are merged by exact position.

use super::{check_coord, limit_error, line_text, parse_number, shorten, Lines, Welder};
use crate::error::{MeshError, MeshErrorKind, Place};
use crate::limits::{LimitName, Limits};
use boneset_engine::Mesh;

const AXES: [char; 3] = ['x', 'y', 'z'];

/// The triangle count of a binary STL header, if the file is long enough to have one.
pub(super) fn binary_count(bytes: &[u8]) -> Option<u32> {
    let c = bytes.get(80..84)?;
    Some(u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}

/// Read a binary STL: its size checked against the declared count before anything is allocated.
pub(super) fn read_binary(file: &str, bytes: &[u8], limits: &Limits) -> Result<Mesh, MeshError> {
    let len = bytes.len() as u64;
    let Some(n) = binary_count(bytes) else {
        return Err(MeshError::new(
            file,
            Place::Byte(len),
            MeshErrorKind::Truncated,
            format!(
                "a binary STL starts with an 84-byte header, this file has only {len} bytes; \
                 it is truncated or not an STL file"
            ),
        ));
    };
    // Size first: a header claiming a billion triangles must not allocate anything.
    let expected = 84 + 50 * u64::from(n);
    if expected != len {
        let (kind, what) = if expected > len {
            (MeshErrorKind::Truncated, "the file is truncated")
        } else {
            (
                MeshErrorKind::Malformed,
                "extra bytes follow the triangles (or the count is wrong)",
            )
        };
        return Err(MeshError::new(
            file,
            Place::Byte(80),
            kind,
            format!(
                "the binary STL header declares {n} triangles, which take {expected} bytes, but \
                 the file has {len} bytes: {what}; re-export the mesh (an ASCII STL must start \
                 with `solid`)"
            ),
        ));
    }
    if n as usize > limits.max_triangles_per_mesh {
        return Err(limit_error(
            file,
            Place::Byte(80),
            format!("{n} triangles"),
            LimitName::MaxTrianglesPerMesh,
            limits.max_triangles_per_mesh as u64,
        ));
    }
    let mut welder = Welder::with_capacity(n as usize / 2 + 3);
    let mut triangles = Vec::with_capacity(n as usize);
    for (t, rec) in bytes[84..].chunks_exact(50).enumerate() {
        let base = 84 + 50 * t as u64;
        let mut tri = [0u32; 3];
        for (k, corner) in tri.iter_mut().enumerate() {
            let mut p = [0f64; 3];
            for (a, c) in p.iter_mut().enumerate() {
                let off = 12 + 12 * k + 4 * a;
                let v = f32::from_le_bytes([rec[off], rec[off + 1], rec[off + 2], rec[off + 3]]);
                *c = f64::from(v);
                check_coord(file, Place::Byte(base + off as u64), *c, || {
                    format!("coordinate {} of vertex {} of triangle {t}", AXES[a], k + 1)
                })?;
            }
            *corner = welder.index(p);
        }
        triangles.push(tri);
    }
    Ok(Mesh {
        vertices: welder.vertices,
        triangles,
    })
}

/// Where an ASCII STL reader is in the `solid` / `facet` / `outer loop` nesting.
#[derive(Clone, Copy, PartialEq)]
enum State {
    Outside,
    InSolid,
    InFacet,
    InLoop,
    AfterLoop,
}

impl State {
    /// The keywords allowed next, for the message about a line that is none of them.
    fn expected(self) -> &'static str {
        match self {
            State::Outside => "`solid`",
            State::InSolid => "`facet` or `endsolid`",
            State::InFacet => "`outer loop`",
            State::InLoop => "`vertex` or `endloop`",
            State::AfterLoop => "`endfacet`",
        }
    }
}

/// Read an ASCII STL, line by line through the nesting of its keywords.
pub(super) fn read_ascii(file: &str, bytes: &[u8], limits: &Limits) -> Result<Mesh, MeshError> {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let mut welder = Welder::with_capacity(1024);
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    let mut corners: Vec<u32> = Vec::with_capacity(3);
    let mut state = State::Outside;
    let mut last_line = 0;
    for (ln, raw) in Lines::new(bytes) {
        last_line = ln;
        let text = line_text(file, ln, raw)?;
        let mut toks = text.split_ascii_whitespace();
        let Some(word) = toks.next() else { continue };
        let kw = word.to_ascii_lowercase();
        state = match (state, kw.as_str()) {
            (State::Outside, "solid") => State::InSolid,
            (State::InSolid, "facet") => State::InFacet,
            (State::InSolid, "endsolid") => State::Outside,
            (State::InFacet, "outer") => {
                if !toks.next().is_some_and(|w| w.eq_ignore_ascii_case("loop")) {
                    return Err(unexpected(file, ln, state, word));
                }
                corners.clear();
                State::InLoop
            }
            (State::InLoop, "vertex") => {
                corners.push(welder.index(ascii_vertex(file, ln, toks)?));
                State::InLoop
            }
            (State::InLoop, "endloop") => {
                push_facet(file, ln, &corners, &mut triangles, limits)?;
                State::AfterLoop
            }
            (State::AfterLoop, "endfacet") => State::InSolid,
            _ => return Err(unexpected(file, ln, state, word)),
        };
    }
    if state != State::Outside {
        return Err(MeshError::new(
            file,
            Place::Line(last_line.max(1)),
            MeshErrorKind::Truncated,
            "the file ends inside a `solid` (no `endsolid`): it is truncated",
        ));
    }
    Ok(Mesh {
        vertices: welder.vertices,
        triangles,
    })
}

/// A line whose keyword does not belong where it is.
fn unexpected(file: &str, ln: usize, state: State, word: &str) -> MeshError {
    MeshError::new(
        file,
        Place::Line(ln),
        MeshErrorKind::Malformed,
        format!(
            "expected {}, found `{}`; the ASCII STL is damaged",
            state.expected(),
            shorten(word)
        ),
    )
}

/// The point of a `vertex` line, each coordinate valid.
fn ascii_vertex(
    file: &str,
    ln: usize,
    mut toks: std::str::SplitAsciiWhitespace<'_>,
) -> Result<[f64; 3], MeshError> {
    let mut p = [0f64; 3];
    for (a, c) in p.iter_mut().enumerate() {
        let what = || format!("vertex coordinate {}", AXES[a]);
        let tok = toks.next().ok_or_else(|| {
            MeshError::new(
                file,
                Place::Line(ln),
                MeshErrorKind::Malformed,
                "a `vertex` line needs 3 numbers",
            )
        })?;
        *c = parse_number(file, ln, tok, what)?;
        check_coord(file, Place::Line(ln), *c, what)?;
    }
    Ok(p)
}

/// A facet's triangles at its `endloop`, within the triangle limit.
fn push_facet(
    file: &str,
    ln: usize,
    corners: &[u32],
    triangles: &mut Vec<[u32; 3]>,
    limits: &Limits,
) -> Result<(), MeshError> {
    if corners.len() < 3 {
        return Err(MeshError::new(
            file,
            Place::Line(ln),
            MeshErrorKind::Malformed,
            format!("a facet has {} vertices, a triangle needs 3", corners.len()),
        ));
    }
    // Some exporters write polygons: fan-triangulate them.
    for i in 1..corners.len() - 1 {
        if triangles.len() >= limits.max_triangles_per_mesh {
            return Err(limit_error(
                file,
                Place::Line(ln),
                format!("more than {} triangles", limits.max_triangles_per_mesh),
                LimitName::MaxTrianglesPerMesh,
                limits.max_triangles_per_mesh as u64,
            ));
        }
        triangles.push([corners[0], corners[i], corners[i + 1]]);
    }
    Ok(())
}
