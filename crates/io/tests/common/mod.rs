//! Helpers shared by the integration tests.
#![allow(dead_code)]

use boneset_engine::Mesh;
use boneset_io::{FractureLineSpec, FragmentSpec, Manifest};
use nalgebra::Point3;
use std::path::PathBuf;

/// A closed cube `[o, o + s]^3`, 8 vertices, 12 outward-facing triangles.
pub fn cube(o: [f64; 3], s: f64) -> Mesh {
    let v = |x: f64, y: f64, z: f64| Point3::new(o[0] + x * s, o[1] + y * s, o[2] + z * s);
    Mesh {
        vertices: vec![
            v(0., 0., 0.),
            v(1., 0., 0.),
            v(1., 1., 0.),
            v(0., 1., 0.),
            v(0., 0., 1.),
            v(1., 0., 1.),
            v(1., 1., 1.),
            v(0., 1., 1.),
        ],
        triangles: vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ],
    }
}

/// A loop of `n` points around the middle of `cube(o, s)`.
pub fn ring(o: [f64; 3], s: f64, n: usize) -> Vec<[f64; 3]> {
    (0..n)
        .map(|k| {
            let a = k as f64 / n as f64 * std::f64::consts::TAU;
            let c = s / 2.0;
            [
                o[0] + c + 0.45 * s * a.cos(),
                o[1] + c + 0.45 * s * a.sin(),
                o[2] + c,
            ]
        })
        .collect()
}

/// A fragment spec on `cube(o, 20)`.
pub fn fragment(id: &str, mesh: &str, o: [f64; 3]) -> FragmentSpec {
    FragmentSpec {
        id: id.into(),
        mesh: Some(mesh.into()),
        label: None,
        role: None,
        fracture_lines: vec![FractureLineSpec {
            points: ring(o, 20.0, 24),
            closed: true,
        }],
    }
}

pub fn manifest(fragments: Vec<FragmentSpec>) -> Manifest {
    Manifest::new(fragments)
}

/// The triangles of a mesh as corner positions, for comparisons independent of vertex order.
pub fn soup(m: &Mesh) -> Vec<[[f64; 3]; 3]> {
    m.triangles
        .iter()
        .map(|t| {
            t.map(|i| {
                let p = m.vertices[i as usize];
                [p.x, p.y, p.z]
            })
        })
        .collect()
}

/// A fresh, empty temporary directory for one test.
pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("boneset-io-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A binary STL from triangles given as corner positions.
pub fn stl_bytes(header: &[u8], tris: &[[[f32; 3]; 3]]) -> Vec<u8> {
    let mut b = vec![b' '; 80];
    b[..header.len()].copy_from_slice(header);
    b.extend_from_slice(&(tris.len() as u32).to_le_bytes());
    for t in tris {
        b.extend_from_slice(&[0u8; 12]);
        for p in t {
            for c in p {
                b.extend_from_slice(&c.to_le_bytes());
            }
        }
        b.extend_from_slice(&[0, 0]);
    }
    b
}

/// Signed volume enclosed by a mesh (positive when it is closed and wound outwards).
pub fn signed_volume(m: &Mesh) -> f64 {
    m.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| m.vertices[i as usize].coords);
            a.dot(&b.cross(&c)) / 6.0
        })
        .sum()
}

/// Every edge in exactly two triangles, once in each direction: closed, manifold, oriented.
pub fn assert_closed_oriented(m: &Mesh, what: &str) {
    let mut edges: std::collections::HashMap<(u32, u32), usize> = Default::default();
    for t in &m.triangles {
        for e in 0..3 {
            *edges.entry((t[e], t[(e + 1) % 3])).or_default() += 1;
        }
    }
    for (&(a, b), &n) in &edges {
        assert_eq!(n, 1, "{what}: directed edge {a}->{b} used {n} times");
        assert_eq!(
            edges.get(&(b, a)),
            Some(&1),
            "{what}: edge {a}-{b} is a border"
        );
    }
}

/// Area-weighted centroid of a closed surface.
pub fn surface_centroid(m: &Mesh) -> nalgebra::Vector3<f64> {
    let (mut sum, mut area) = (nalgebra::Vector3::zeros(), 0.0);
    for t in &m.triangles {
        let [a, b, c] = t.map(|i| m.vertices[i as usize].coords);
        let w = (b - a).cross(&(c - a)).norm() * 0.5;
        sum += (a + b + c) / 3.0 * w;
        area += w;
    }
    sum / area
}
