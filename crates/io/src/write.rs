//! Mesh writers, for the synthetic case generator, the service's model downloads and tests. Text formats print coordinates
//! with Rust's shortest round-trip formatting, so they read back exactly; binary STL and binary
//! PLY store `f32`.

use crate::mesh::MeshFormat;
use boneset_engine::Mesh;
use nalgebra::Point3;
use std::io::{self, Write};

/// Write `mesh` in `format` to `w`.
///
/// Fails (`InvalidInput`) on a triangle index out of range or, for binary STL, more than
/// `u32::MAX` triangles; otherwise only on `w`'s errors.
pub fn write_mesh(w: &mut dyn Write, mesh: &Mesh, format: MeshFormat) -> io::Result<()> {
    check(mesh)?;
    match format {
        MeshFormat::StlBinary => stl_binary(w, mesh),
        MeshFormat::StlAscii => stl_ascii(w, mesh),
        MeshFormat::PlyAscii => ply(w, mesh, None),
        MeshFormat::PlyBinaryLittleEndian => ply(w, mesh, Some(false)),
        MeshFormat::PlyBinaryBigEndian => ply(w, mesh, Some(true)),
        MeshFormat::Obj => obj(w, mesh),
    }
}

/// Encode `mesh` in `format` into bytes (see [`write_mesh`]).
pub fn encode_mesh(mesh: &Mesh, format: MeshFormat) -> io::Result<Vec<u8>> {
    let mut out = Vec::new();
    write_mesh(&mut out, mesh, format)?;
    Ok(out)
}

fn check(mesh: &Mesh) -> io::Result<()> {
    let n = mesh.vertices.len();
    if let Some(t) = mesh
        .triangles
        .iter()
        .find(|t| t.iter().any(|&i| i as usize >= n))
    {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("triangle {t:?} refers to a vertex beyond the {n} vertices"),
        ));
    }
    Ok(())
}

fn corners(mesh: &Mesh, t: &[u32; 3]) -> [Point3<f64>; 3] {
    t.map(|i| mesh.vertices[i as usize])
}

fn normal(p: &[Point3<f64>; 3]) -> [f64; 3] {
    let n = (p[1] - p[0]).cross(&(p[2] - p[0]));
    let len = n.norm();
    if len > 0.0 && len.is_finite() {
        [n.x / len, n.y / len, n.z / len]
    } else {
        [0.0; 3]
    }
}

fn stl_binary(w: &mut dyn Write, mesh: &Mesh) -> io::Result<()> {
    let n = u32::try_from(mesh.triangles.len()).map_err(|_| {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            "binary STL holds at most u32::MAX triangles",
        )
    })?;
    // Not starting with "solid", so naive readers do not take it for ASCII.
    let mut header = [b' '; 80];
    let text = b"boneset binary STL (mm)";
    header[..text.len()].copy_from_slice(text);
    // Buffered, not collected: the service streams models of millions of triangles.
    let mut out = io::BufWriter::with_capacity(64 * 1024, w);
    out.write_all(&header)?;
    out.write_all(&n.to_le_bytes())?;
    for t in &mesh.triangles {
        let p = corners(mesh, t);
        let mut rec = [0u8; 50];
        let values = normal(&p)
            .into_iter()
            .chain(p.iter().flat_map(|v| [v.x, v.y, v.z]));
        for (k, c) in values.enumerate() {
            rec[4 * k..4 * k + 4].copy_from_slice(&(c as f32).to_le_bytes());
        }
        out.write_all(&rec)?;
    }
    out.flush()
}

fn stl_ascii(w: &mut dyn Write, mesh: &Mesh) -> io::Result<()> {
    let mut w = io::BufWriter::new(w);
    writeln!(w, "solid boneset")?;
    for t in &mesh.triangles {
        let p = corners(mesh, t);
        let n = normal(&p);
        writeln!(w, "  facet normal {} {} {}", n[0], n[1], n[2])?;
        writeln!(w, "    outer loop")?;
        for v in &p {
            writeln!(w, "      vertex {} {} {}", v.x, v.y, v.z)?;
        }
        writeln!(w, "    endloop")?;
        writeln!(w, "  endfacet")?;
    }
    writeln!(w, "endsolid boneset")?;
    w.flush()
}

/// `big_endian`: `None` for ASCII.
fn ply(w: &mut dyn Write, mesh: &Mesh, big_endian: Option<bool>) -> io::Result<()> {
    if mesh.vertices.len() > i32::MAX as usize {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "PLY `int` indices address at most i32::MAX vertices",
        ));
    }
    let mut w = io::BufWriter::new(w);
    let (format, ty) = match big_endian {
        None => ("ascii", "double"),
        Some(false) => ("binary_little_endian", "float"),
        Some(true) => ("binary_big_endian", "float"),
    };
    write!(
        w,
        "ply\nformat {format} 1.0\ncomment boneset (mm)\nelement vertex {}\n\
         property {ty} x\nproperty {ty} y\nproperty {ty} z\nelement face {}\n\
         property list uchar int vertex_indices\nend_header\n",
        mesh.vertices.len(),
        mesh.triangles.len()
    )?;
    match big_endian {
        None => {
            for v in &mesh.vertices {
                writeln!(w, "{} {} {}", v.x, v.y, v.z)?;
            }
            for t in &mesh.triangles {
                writeln!(w, "3 {} {} {}", t[0], t[1], t[2])?;
            }
        }
        Some(be) => {
            let f = |x: f64| {
                let x = x as f32;
                if be {
                    x.to_be_bytes()
                } else {
                    x.to_le_bytes()
                }
            };
            let i = |x: u32| {
                if be {
                    (x as i32).to_be_bytes()
                } else {
                    (x as i32).to_le_bytes()
                }
            };
            for v in &mesh.vertices {
                for c in [v.x, v.y, v.z] {
                    w.write_all(&f(c))?;
                }
            }
            for t in &mesh.triangles {
                w.write_all(&[3])?;
                for &k in t {
                    w.write_all(&i(k))?;
                }
            }
        }
    }
    w.flush()
}

fn obj(w: &mut dyn Write, mesh: &Mesh) -> io::Result<()> {
    let mut w = io::BufWriter::new(w);
    writeln!(w, "# boneset (mm)")?;
    for v in &mesh.vertices {
        writeln!(w, "v {} {} {}", v.x, v.y, v.z)?;
    }
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| u64::from(i) + 1);
        writeln!(w, "f {a} {b} {c}")?;
    }
    w.flush()
}
