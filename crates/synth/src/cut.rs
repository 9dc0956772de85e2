//! Exact cutting of a labelled triangle mesh along implicit surfaces f(x) = 0.
//!
//! Triangles crossing the zero level are split at the root of f on each crossing edge (found
//! on f itself, not its linear interpolation), and a new edge vertex is shared by both
//! triangles of the edge, so the pieces on either side share their boundary exactly.

use crate::meshops::split_triangle;
use boneset_engine::Mesh;
use nalgebra::{Point3, Vector3};
use std::collections::HashMap;

/// A mesh being cut: per-vertex normals and "on a cut" flags, per-triangle labels.
#[derive(Debug, Clone)]
pub(crate) struct CutMesh {
    pub verts: Vec<Point3<f64>>,
    pub normals: Vec<Vector3<f64>>,
    pub tris: Vec<[u32; 3]>,
    pub labels: Vec<u8>,
    /// Vertices lying on an earlier cut: never moved again.
    pub locked: Vec<bool>,
}

fn gradient(f: &dyn Fn(&Point3<f64>) -> f64, p: &Point3<f64>) -> Vector3<f64> {
    let h = 1e-4;
    let d = |v: Vector3<f64>| (f(&(p + v)) - f(&(p - v))) / (2.0 * h);
    Vector3::new(
        d(Vector3::new(h, 0.0, 0.0)),
        d(Vector3::new(0.0, h, 0.0)),
        d(Vector3::new(0.0, 0.0, h)),
    )
}

/// Root of f on the segment [a, b] (f(a), f(b) of opposite signs), Illinois method.
fn edge_root(
    f: &dyn Fn(&Point3<f64>) -> f64,
    a: &Point3<f64>,
    b: &Point3<f64>,
    fa: f64,
    fb: f64,
) -> f64 {
    let (mut ta, mut tb, mut fa, mut fb) = (0.0f64, 1.0f64, fa, fb);
    let mut t = fa / (fa - fb);
    let mut side = 0i8;
    for _ in 0..40 {
        let ft = f(&(a + (b - a) * t));
        if ft.abs() < 1e-11 || (tb - ta).abs() < 1e-12 {
            break;
        }
        if (ft > 0.0) == (fb > 0.0) {
            tb = t;
            fb = ft;
            if side == -1 {
                fa *= 0.5;
            }
            side = -1;
        } else {
            ta = t;
            fa = ft;
            if side == 1 {
                fb *= 0.5;
            }
            side = 1;
        }
        t = (ta * fb - tb * fa) / (fb - fa);
    }
    t.clamp(0.0, 1.0)
}

impl CutMesh {
    /// A mesh with every triangle labelled `label`.
    pub fn new(mesh: &Mesh, normals: Vec<Vector3<f64>>, label: u8) -> Self {
        CutMesh {
            verts: mesh.vertices.clone(),
            normals,
            tris: mesh.triangles.clone(),
            labels: vec![label; mesh.triangles.len()],
            locked: vec![false; mesh.vertices.len()],
        }
    }

    /// Splits the triangles whose label is in `domain` (a bit mask of labels) along f = 0 and
    /// labels those on the positive side `pos_label`. Unlocked vertices within `snap` (in f
    /// units, about mm) of the level are first moved onto it along the surface, which avoids
    /// slivers; neighbours outside the domain are split where they share a crossing edge, so
    /// the mesh stays closed.
    pub fn cut(&mut self, domain: u32, f: &dyn Fn(&Point3<f64>) -> f64, pos_label: u8, snap: f64) {
        let in_dom: Vec<bool> = self
            .labels
            .iter()
            .map(|&l| domain & (1 << l) != 0)
            .collect();
        let mut phi = self.level_values(&in_dom, f, snap);
        let mids = self.split_edges(&in_dom, f, &mut phi);
        self.split_triangles(&in_dom, f, &phi, &mids, pos_label);
    }

    /// f at every vertex of a triangle in the domain (NaN elsewhere), the vertices within
    /// `snap` of the level moved onto it first (and locked there, at 0).
    fn level_values(
        &mut self,
        in_dom: &[bool],
        f: &dyn Fn(&Point3<f64>) -> f64,
        snap: f64,
    ) -> Vec<f64> {
        let nv = self.verts.len();
        let mut vdom = vec![false; nv];
        for (t, &d) in self.tris.iter().zip(in_dom) {
            if d {
                for &i in t {
                    vdom[i as usize] = true;
                }
            }
        }
        let mut phi = vec![f64::NAN; nv];
        for v in 0..nv {
            if !vdom[v] {
                continue;
            }
            let p = self.verts[v];
            let mut fv = f(&p);
            if self.locked[v] {
                if fv.abs() < 1e-9 {
                    fv = 0.0;
                }
            } else if fv.abs() < snap && self.snap_onto_level(v, f, fv, snap) {
                fv = 0.0;
            }
            phi[v] = fv;
        }
        phi
    }

    /// Moves vertex `v` (f = `fv` there) onto f = 0 by Newton steps along the surface (the
    /// gradient with its normal component removed) and locks it; false, and the vertex left
    /// where it was, when that does not land within `3 snap`.
    fn snap_onto_level(
        &mut self,
        v: usize,
        f: &dyn Fn(&Point3<f64>) -> f64,
        fv: f64,
        snap: f64,
    ) -> bool {
        let p = self.verts[v];
        let n = self.normals[v];
        let mut q = p;
        let mut fq = fv;
        for _ in 0..4 {
            let g = gradient(f, &q);
            let gt = g - n * g.dot(&n);
            let g2 = gt.norm_squared();
            if g2 < 1e-4 {
                break;
            }
            q -= gt * (fq / g2);
            fq = f(&q);
            if fq.abs() < 1e-10 {
                break;
            }
        }
        if fq.abs() < 1e-7 && (q - p).norm() < 3.0 * snap {
            self.verts[v] = q;
            self.locked[v] = true;
            true
        } else {
            false
        }
    }

    /// A new vertex at the root of f on every edge of a domain triangle whose ends f puts on
    /// opposite sides, shared by both triangles of the edge: (lower, higher end) -> vertex.
    fn split_edges(
        &mut self,
        in_dom: &[bool],
        f: &dyn Fn(&Point3<f64>) -> f64,
        phi: &mut Vec<f64>,
    ) -> HashMap<(u32, u32), u32> {
        let mut mids: HashMap<(u32, u32), u32> = HashMap::new();
        for (t, &d) in self.tris.iter().zip(in_dom) {
            if !d {
                continue;
            }
            for e in 0..3 {
                let (a, b) = (t[e].min(t[(e + 1) % 3]), t[e].max(t[(e + 1) % 3]));
                let (fa, fb) = (phi[a as usize], phi[b as usize]);
                if fa * fb < 0.0 && !mids.contains_key(&(a, b)) {
                    let (pa, pb) = (self.verts[a as usize], self.verts[b as usize]);
                    let s = edge_root(f, &pa, &pb, fa, fb);
                    let n = (self.normals[a as usize] * (1.0 - s) + self.normals[b as usize] * s)
                        .normalize();
                    self.verts.push(pa + (pb - pa) * s);
                    self.normals.push(n);
                    self.locked.push(true);
                    phi.push(0.0);
                    mids.insert((a, b), (self.verts.len() - 1) as u32);
                }
            }
        }
        mids
    }

    /// Replaces every triangle by its parts at the new edge vertices `mids`, the parts of a
    /// domain triangle on the positive side labelled `pos_label` (by the sign of f's sum at
    /// their corners, or at their centroid when that sum is 0).
    fn split_triangles(
        &mut self,
        in_dom: &[bool],
        f: &dyn Fn(&Point3<f64>) -> f64,
        phi: &[f64],
        mids: &HashMap<(u32, u32), u32>,
        pos_label: u8,
    ) {
        let mut tris = Vec::with_capacity(self.tris.len() + 2 * mids.len());
        let mut labels = Vec::with_capacity(tris.capacity());
        let mut sub = Vec::with_capacity(3);
        for (ti, t) in self.tris.iter().enumerate() {
            let m = [0, 1, 2].map(|e| {
                let (a, b) = (t[e].min(t[(e + 1) % 3]), t[e].max(t[(e + 1) % 3]));
                mids.get(&(a, b)).copied()
            });
            sub.clear();
            split_triangle(*t, m, &self.verts, &mut sub);
            let old = self.labels[ti];
            for s in &sub {
                let label = if in_dom[ti] {
                    let sum: f64 = s.iter().map(|&i| phi[i as usize]).sum();
                    let positive = if sum != 0.0 {
                        sum > 0.0
                    } else {
                        let c = Point3::from(
                            (self.verts[s[0] as usize].coords
                                + self.verts[s[1] as usize].coords
                                + self.verts[s[2] as usize].coords)
                                / 3.0,
                        );
                        f(&c) > 0.0
                    };
                    if positive {
                        pos_label
                    } else {
                        old
                    }
                } else {
                    old
                };
                tris.push(*s);
                labels.push(label);
            }
        }
        self.tris = tris;
        self.labels = labels;
    }

    /// Gives every triangle labelled `from` the label `to`.
    pub fn relabel(&mut self, from: u8, to: u8) {
        for l in &mut self.labels {
            if *l == from {
                *l = to;
            }
        }
    }

    /// The triangles carrying `label`.
    pub fn triangles_of(&self, label: u8) -> Vec<[u32; 3]> {
        self.tris
            .iter()
            .zip(&self.labels)
            .filter(|(_, &l)| l == label)
            .map(|(t, _)| *t)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::meshops;

    fn cube_sphere() -> Mesh {
        // An octahedron subdivided and pushed onto a sphere of radius 10.
        let v = vec![
            Point3::new(10.0, 0.0, 0.0),
            Point3::new(-10.0, 0.0, 0.0),
            Point3::new(0.0, 10.0, 0.0),
            Point3::new(0.0, -10.0, 0.0),
            Point3::new(0.0, 0.0, 10.0),
            Point3::new(0.0, 0.0, -10.0),
        ];
        let t = vec![
            [0, 2, 4],
            [2, 1, 4],
            [1, 3, 4],
            [3, 0, 4],
            [2, 0, 5],
            [1, 2, 5],
            [3, 1, 5],
            [0, 3, 5],
        ];
        let mut m = meshops::subdivide_long_edges(
            &Mesh {
                vertices: v,
                triangles: t,
            },
            1.0,
        );
        for p in &mut m.vertices {
            *p = Point3::from(p.coords.normalize() * 10.0);
        }
        m
    }

    #[test]
    fn cut_keeps_mesh_closed_and_shares_boundary() {
        let m = cube_sphere();
        let n = boneset_engine::geometry::vertex_normals(&m.vertices, &m.triangles);
        let mut c = CutMesh::new(&m, n, 0);
        let f = |p: &Point3<f64>| p.z - 1.3 + 0.8 * (0.5 * p.x).sin();
        c.cut(1, &f, 1, 0.2);
        let g = |p: &Point3<f64>| p.x - 0.7;
        c.cut(1 << 1, &g, 2, 0.2);
        let whole = Mesh {
            vertices: c.verts.clone(),
            triangles: c.tris.clone(),
        };
        assert!(meshops::check_closed(&whole).is_closed_and_oriented());
        for l in 0..3u8 {
            let tris = c.triangles_of(l);
            assert!(!tris.is_empty());
            let loops = meshops::boundary_loops(&tris).unwrap();
            assert_eq!(loops.len(), 1, "label {l}");
            for &v in &loops[0] {
                let p = c.verts[v as usize];
                assert!(f(&p).abs() < 1e-6 || g(&p).abs() < 1e-6);
            }
        }
    }
}
