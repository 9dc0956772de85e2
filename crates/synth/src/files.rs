//! Minimal mesh writers and an STL reader, private to this crate until `boneset-io` provides
//! its own (then this module goes). Coordinates are written as f32, which the generator
//! already rounds to, so files and in-memory cases agree exactly.

use boneset_engine::Mesh;
use nalgebra::Point3;
use std::io::{self, BufWriter, Write};
use std::path::Path;

/// Binary little-endian STL with facet normals.
pub(crate) fn write_stl_binary(path: &Path, mesh: &Mesh, header: &str) -> io::Result<()> {
    let mut w = BufWriter::new(std::fs::File::create(path)?);
    let mut h = [b' '; 80];
    for (d, s) in h.iter_mut().zip(header.bytes()) {
        *d = s;
    }
    w.write_all(&h)?;
    w.write_all(&(mesh.triangles.len() as u32).to_le_bytes())?;
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
        let n = (b - a).cross(&(c - a));
        let n = if n.norm() > 0.0 { n.normalize() } else { n };
        for x in [n.x, n.y, n.z] {
            w.write_all(&(x as f32).to_le_bytes())?;
        }
        for p in [a, b, c] {
            for x in [p.x, p.y, p.z] {
                w.write_all(&(x as f32).to_le_bytes())?;
            }
        }
        w.write_all(&0u16.to_le_bytes())?;
    }
    w.flush()
}

/// Binary little-endian PLY (float x y z, int vertex_indices).
pub(crate) fn write_ply_binary(path: &Path, mesh: &Mesh, comments: &[&str]) -> io::Result<()> {
    let mut w = BufWriter::new(std::fs::File::create(path)?);
    writeln!(w, "ply")?;
    writeln!(w, "format binary_little_endian 1.0")?;
    for c in comments {
        writeln!(w, "comment {c}")?;
    }
    writeln!(w, "element vertex {}", mesh.vertices.len())?;
    writeln!(w, "property float x")?;
    writeln!(w, "property float y")?;
    writeln!(w, "property float z")?;
    writeln!(w, "element face {}", mesh.triangles.len())?;
    writeln!(w, "property list uchar int vertex_indices")?;
    writeln!(w, "end_header")?;
    for p in &mesh.vertices {
        for x in [p.x, p.y, p.z] {
            w.write_all(&(x as f32).to_le_bytes())?;
        }
    }
    for t in &mesh.triangles {
        w.write_all(&[3u8])?;
        for &i in t {
            w.write_all(&(i as i32).to_le_bytes())?;
        }
    }
    w.flush()
}

/// Wavefront OBJ (vertices as shortest round-trip f32, 1-based faces).
pub(crate) fn write_obj(path: &Path, mesh: &Mesh, comments: &[&str]) -> io::Result<()> {
    let mut w = BufWriter::new(std::fs::File::create(path)?);
    for c in comments {
        writeln!(w, "# {c}")?;
    }
    for p in &mesh.vertices {
        writeln!(w, "v {} {} {}", p.x as f32, p.y as f32, p.z as f32)?;
    }
    for t in &mesh.triangles {
        writeln!(w, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1)?;
    }
    w.flush()
}

/// Reads a binary or ASCII STL into a triangle soup welded on identical coordinates.
pub(crate) fn read_stl(path: &Path) -> io::Result<Mesh> {
    let data = std::fs::read(path)?;
    let bad = |m: &str| io::Error::new(io::ErrorKind::InvalidData, format!("{}: {m}", path.display()));
    let mut soup = Mesh::default();
    let binary_len = |n: usize| 84 + 50 * n;
    let n = if data.len() >= 84 {
        u32::from_le_bytes([data[80], data[81], data[82], data[83]]) as usize
    } else {
        0
    };
    if data.len() >= 84 && binary_len(n) == data.len() {
        for k in 0..n {
            let o = 84 + 50 * k + 12;
            let f = |i: usize| {
                let b = &data[o + 4 * i..o + 4 * i + 4];
                f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64
            };
            let base = soup.vertices.len() as u32;
            for v in 0..3 {
                soup.vertices.push(Point3::new(f(3 * v), f(3 * v + 1), f(3 * v + 2)));
            }
            soup.triangles.push([base, base + 1, base + 2]);
        }
    } else {
        let text = std::str::from_utf8(&data).map_err(|_| bad("neither binary nor ASCII STL"))?;
        let mut cur = Vec::new();
        for line in text.lines() {
            let mut it = line.split_whitespace();
            if it.next() == Some("vertex") {
                let c: Vec<f64> = it.filter_map(|s| s.parse().ok()).collect();
                if c.len() != 3 {
                    return Err(bad("bad vertex line"));
                }
                cur.push(Point3::new(c[0], c[1], c[2]));
                if cur.len() == 3 {
                    let base = soup.vertices.len() as u32;
                    soup.vertices.append(&mut cur);
                    soup.triangles.push([base, base + 1, base + 2]);
                }
            }
        }
    }
    if soup.triangles.is_empty() {
        return Err(bad("no triangles"));
    }
    Ok(crate::meshops::weld_exact(&soup))
}
