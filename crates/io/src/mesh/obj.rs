//! Wavefront OBJ, geometry only: `v` and `f` (with `i`, `i/j`, `i/j/k`, `i//k`, negative
//! relative indices). Texture, normal, grouping and material statements are ignored.

use super::{check_coord, limit_error, line_text, parse_number, push_fan, shorten, Lines};
use crate::error::{MeshError, MeshErrorKind, Place};
use crate::limits::{LimitName, Limits};
use boneset_engine::Mesh;
use nalgebra::Point3;

const AXES: [char; 3] = ['x', 'y', 'z'];

/// Whether the first statement of a text file is a typical OBJ one.
pub(super) fn looks_like_obj(bytes: &[u8]) -> bool {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    for (_, raw) in Lines::new(bytes).take(200) {
        let Ok(text) = std::str::from_utf8(raw) else {
            return false;
        };
        let text = text.trim_start();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let kw = text.split_ascii_whitespace().next().unwrap_or("");
        return matches!(
            kw,
            "v" | "vt" | "vn" | "f" | "o" | "g" | "s" | "mtllib" | "usemtl"
        );
    }
    false
}

/// Read an OBJ's vertices and faces (polygons split into fans), every line checked.
pub(super) fn read(file: &str, bytes: &[u8], limits: &Limits) -> Result<Mesh, MeshError> {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let mut vertices: Vec<Point3<f64>> = Vec::new();
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    let mut poly: Vec<u32> = Vec::new();
    let max_vertices = limits.max_vertices_per_mesh();
    for (ln, raw) in Lines::new(bytes) {
        let text = line_text(file, ln, raw)?;
        let text = text.split('#').next().unwrap_or("");
        let mut toks = text.split_ascii_whitespace();
        let Some(kw) = toks.next() else { continue };
        match kw {
            "v" => {
                let p = vertex(file, ln, toks)?;
                // Extra values (w, or per-vertex colour) are allowed and ignored.
                if vertices.len() >= max_vertices {
                    return Err(limit_error(
                        file,
                        Place::Line(ln),
                        format!("more than {max_vertices} vertices (3 per allowed triangle)"),
                        LimitName::MaxTrianglesPerMesh,
                        limits.max_triangles_per_mesh as u64,
                    ));
                }
                vertices.push(p);
            }
            "f" => {
                face(file, ln, toks, vertices.len() as i64, &mut poly)?;
                push_fan(file, Place::Line(ln), &poly, &mut triangles, limits)?;
            }
            // vt vn vp g o s usemtl mtllib l p and the free-form statements: not geometry we use.
            _ if kw.starts_with(|c: char| c.is_ascii_alphabetic())
                && kw.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') => {}
            _ => {
                return Err(line_error(
                    file,
                    ln,
                    MeshErrorKind::Malformed,
                    format!(
                        "a line starts with `{}`; OBJ lines start with a keyword such as `v` or \
                         `f`, so the file is damaged or not an OBJ file",
                        shorten(kw)
                    ),
                ))
            }
        }
    }
    Ok(Mesh {
        vertices,
        triangles,
    })
}

/// An error at line `ln`.
fn line_error(file: &str, ln: usize, kind: MeshErrorKind, msg: String) -> MeshError {
    MeshError::new(file, Place::Line(ln), kind, msg)
}

/// The point of a `v` line: its first three numbers, each a valid coordinate.
fn vertex(
    file: &str,
    ln: usize,
    mut toks: std::str::SplitAsciiWhitespace<'_>,
) -> Result<Point3<f64>, MeshError> {
    let mut p = [0f64; 3];
    for (a, c) in p.iter_mut().enumerate() {
        let what = || format!("vertex coordinate {}", AXES[a]);
        let tok = toks.next().ok_or_else(|| {
            line_error(
                file,
                ln,
                MeshErrorKind::Malformed,
                "a `v` line needs 3 numbers x y z".into(),
            )
        })?;
        *c = parse_number(file, ln, tok, what)?;
        check_coord(file, Place::Line(ln), *c, what)?;
    }
    Ok(Point3::new(p[0], p[1], p[2]))
}

/// The vertex indices of an `f` line into `poly` (0-based), each referring to one of the
/// `n` vertices defined before the line; a face needs at least 3.
fn face(
    file: &str,
    ln: usize,
    toks: std::str::SplitAsciiWhitespace<'_>,
    n: i64,
    poly: &mut Vec<u32>,
) -> Result<(), MeshError> {
    poly.clear();
    for tok in toks {
        poly.push(face_vertex(file, ln, tok, n)?);
    }
    if poly.len() < 3 {
        return Err(line_error(
            file,
            ln,
            MeshErrorKind::Malformed,
            format!("a face has {} vertices, it needs at least 3", poly.len()),
        ));
    }
    Ok(())
}

/// One face vertex `i`, `i/j`, `i/j/k` or `i//k`: its vertex index, 0-based.
fn face_vertex(file: &str, ln: usize, tok: &str, n: i64) -> Result<u32, MeshError> {
    let mut parts = tok.split('/');
    let first = parts.next().unwrap_or("");
    if parts.count() > 2 {
        return Err(line_error(
            file,
            ln,
            MeshErrorKind::Malformed,
            format!(
                "face vertex `{}` has more than 3 parts; expected i, i/j, i/j/k \
                 or i//k",
                shorten(tok)
            ),
        ));
    }
    let i = first.parse::<i64>().map_err(|_| {
        line_error(
            file,
            ln,
            MeshErrorKind::Malformed,
            format!(
                "face vertex `{}` does not start with a vertex index",
                shorten(tok)
            ),
        )
    })?;
    // 1-based; negative counts back from the last vertex defined so far.
    let idx = if i > 0 { i - 1 } else { n + i };
    if i == 0 || idx < 0 || idx >= n {
        return Err(line_error(
            file,
            ln,
            MeshErrorKind::IndexOutOfRange,
            format!(
                "face refers to vertex {i}, but {n} vertices are defined before \
                 this line (valid: 1 to {n}, or -1 to -{n})"
            ),
        ));
    }
    Ok(idx as u32)
}
