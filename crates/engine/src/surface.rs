//! The fragment's outer cortex, found from its mesh: outward normals near the fracture line,
//! the direction "away from the fragment", and surface samples for the interpenetration test
//! and the head's sphere fit.
//!
//! Works for both mesh kinds of the case format: closed cortical shells (outer and inner cortex
//! joined by the narrow fracture surface) and open outer-surface patches whose boundary is the
//! fracture. Following method-notes.md, the outer surface of a shell is the largest piece left
//! after dropping faces near the fracture line and cutting at sharp (> 60°) edges.

use crate::geometry::{triangle_normal, PointIndex};
use crate::Mesh;
use nalgebra::{Point3, Vector3};
use std::collections::HashMap;

/// Faces whose centroid lies closer than this to the fracture line belong to the fracture
/// surface (or its rim) and are dropped before looking for the outer cortex, mm.
const RIM_RADIUS: f64 = 2.5;
/// Dihedral angle above which an edge separates two surface pieces, degrees.
const SHARP_EDGE_DEG: f64 = 60.0;
/// Surface samples closer than this to the fragment's own fracture line are "rim" samples,
/// exempt from the interpenetration test, mm.
const INTERIOR_MARGIN: f64 = 4.0;
/// Grid cell for thinning surface samples, mm.
const SAMPLE_CELL: f64 = 2.0;

/// Closed-mesh faces with an opposite wall behind them within this distance belong to a
/// cortical shell (cortex 0.75-4 mm thick), mm.
const SHELL_WALL_MM: f64 = 4.5;
/// A closed mesh is a shell when at least this fraction of its area has such a wall behind it;
/// a solid (marrow filled) fragment has it only at its thin edges.
const SHELL_PAIRED_FRACTION: f64 = 0.5;
/// Components smaller than this fraction of the largest are not candidates for the outer
/// cortex.
const OUTER_MIN_AREA_FRACTION: f64 = 0.25;

/// The kind of mesh a fragment came as, detected from its geometry (the client need not say).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MeshKind {
    /// A closed cortical layer: outer and inner cortex joined by the narrow fracture surface.
    Shell,
    /// A closed, marrow-filled fragment (a threshold segmentation meshed by marching cubes):
    /// its fracture face is a broad surface through the bone, meeting the outer cortex at the
    /// fracture line.
    Solid,
    /// An open outer-surface patch whose boundary runs along the fracture.
    Open,
}

/// What the engine knows about a fragment's surface.
pub struct Surface {
    /// The kind of mesh.
    pub kind: MeshKind,
    /// Centroids of the outer-cortex faces (the largest smooth piece away from the line).
    pub outer_points: Vec<Point3<f64>>,
    /// Outward unit normals of those faces.
    pub outer_normals: Vec<Vector3<f64>>,
    /// Areas of those faces.
    pub outer_areas: Vec<f64>,
    outer_index: PointIndex,
    /// Centroids and consistently oriented normals of all faces (the paper's sign vector).
    all_points: Vec<Point3<f64>>,
    all_normals: Vec<Vector3<f64>>,
    all_index: PointIndex,
    /// Thinned outer samples with normals and whether they lie away from the fracture line.
    pub samples: Vec<SurfaceSample>,
}

/// One thinned sample of the outer cortex.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceSample {
    /// Position.
    pub point: Point3<f64>,
    /// Outward normal.
    pub normal: Vector3<f64>,
    /// True when the sample is farther than a few mm from the fragment's fracture lines.
    pub interior: bool,
}

impl Surface {
    /// Analyse `mesh` given the (resampled, any direction) fracture line points.
    pub fn new(mesh: &Mesh, line_points: &[Point3<f64>]) -> Surface {
        let nt = mesh.triangles.len();
        let mut normals = Vec::with_capacity(nt);
        let mut areas = Vec::with_capacity(nt);
        let mut centroids = Vec::with_capacity(nt);
        for t in &mesh.triangles {
            let (n, a) = triangle_normal(&mesh.vertices, t);
            normals.push(n);
            areas.push(a);
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize].coords);
            centroids.push(Point3::from((a + b + c) / 3.0));
        }
        let adjacency = edge_adjacency(mesh);
        let flip = consistent_orientation(mesh, &adjacency);
        for (n, f) in normals.iter_mut().zip(&flip) {
            if *f {
                *n = -*n;
            }
        }

        let line_index = PointIndex::new(line_points);
        let near_line: Vec<bool> = centroids
            .iter()
            .map(|c| line_index.nearest(c).is_some_and(|(_, d)| d < RIM_RADIUS))
            .collect();
        let cos_sharp = SHARP_EDGE_DEG.to_radians().cos();
        let comp = components(nt, &adjacency, |a, b| {
            !near_line[a] && !near_line[b] && normals[a].dot(&normals[b]) > cos_sharp
        });
        let mut comp_area: HashMap<usize, f64> = HashMap::new();
        for t in 0..nt {
            if !near_line[t] {
                *comp_area.entry(comp[t]).or_default() += areas[t];
            }
        }
        // Outward: a closed shell's winding is right when its signed volume is positive; an
        // open patch keeps the winding most of its area was uploaded with (meshes are written
        // outward-facing by convention, and the outer cortex alone cannot tell: a patch in the
        // bicipital groove is concave).
        let flipped_area: f64 = (0..nt).filter(|&t| flip[t]).map(|t| areas[t]).sum();
        let total_area: f64 = areas.iter().sum();
        let closed = adjacency.iter().all(|a| a.len() == 3);
        let invert = if closed {
            let mut vol = 0.0;
            for (t, tri) in mesh.triangles.iter().enumerate() {
                let [a, b, c] = tri.map(|i| mesh.vertices[i as usize].coords);
                let v = a.dot(&b.cross(&c));
                vol += if flip[t] { -v } else { v };
            }
            vol < 0.0
        } else {
            flipped_area > total_area / 2.0
        };
        if invert {
            for n in normals.iter_mut() {
                *n = -*n;
            }
        }
        let kind = if !closed {
            MeshKind::Open
        } else if paired_fraction(&centroids, &normals, &areas) >= SHELL_PAIRED_FRACTION {
            MeshKind::Shell
        } else {
            MeshKind::Solid
        };

        // The outer cortex. An open patch: its largest piece. A closed mesh: of the large
        // pieces, the most convex one; the inner cortex of a shell faces inwards and the
        // fracture face of a solid is a cut through the bone (flat, wavy or a ridge), while the
        // outer cortex bulges out. Ties broken by the smallest component id (determinism).
        let largest = comp_area.values().fold(0.0f64, |m, &a| m.max(a));
        let mut pieces: Vec<(usize, f64)> = comp_area
            .iter()
            .filter(|(_, &a)| a >= OUTER_MIN_AREA_FRACTION * largest)
            .map(|(&c, &a)| (c, a))
            .collect();
        pieces.sort_unstable_by_key(|p| p.0);
        let outer = if closed {
            let (near_line, comp) = (&near_line, &comp);
            let faces_of = |c: usize| (0..nt).filter(move |&t| !near_line[t] && comp[t] == c);
            pieces
                .iter()
                .map(|&(c, _)| (c, convexity(faces_of(c), &centroids, &normals, &areas)))
                .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
                .map(|(c, _)| c)
        } else {
            pieces
                .iter()
                .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
                .map(|&(c, _)| c)
        };
        let outer_faces: Vec<usize> = match outer {
            Some(c) => (0..nt).filter(|&t| !near_line[t] && comp[t] == c).collect(),
            // Everything is near the line (a tiny fragment): use all faces.
            None => (0..nt).collect(),
        };

        let outer_points: Vec<_> = outer_faces.iter().map(|&t| centroids[t]).collect();
        let outer_normals: Vec<_> = outer_faces.iter().map(|&t| normals[t]).collect();
        let outer_areas: Vec<_> = outer_faces.iter().map(|&t| areas[t]).collect();

        // Thin the outer samples to one per SAMPLE_CELL mm, greedily in face order, so the
        // interpenetration test costs the same whatever the mesh resolution. Only distances
        // decide (the hash grid just finds neighbours), so the choice does not depend on the
        // fragment's pose.
        let mut cells: HashMap<(i64, i64, i64), Vec<usize>> = HashMap::new();
        let mut samples: Vec<SurfaceSample> = Vec::new();
        let cell = |p: &Point3<f64>| {
            (
                (p.x / SAMPLE_CELL).floor() as i64,
                (p.y / SAMPLE_CELL).floor() as i64,
                (p.z / SAMPLE_CELL).floor() as i64,
            )
        };
        for (k, p) in outer_points.iter().enumerate() {
            let (cx, cy, cz) = cell(p);
            let crowded = (-1..=1).any(|dx| {
                (-1..=1).any(|dy| {
                    (-1..=1).any(|dz| {
                        cells.get(&(cx + dx, cy + dy, cz + dz)).is_some_and(|v| {
                            v.iter()
                                .any(|&i| (samples[i].point - p).norm() < SAMPLE_CELL)
                        })
                    })
                })
            });
            if crowded {
                continue;
            }
            cells.entry((cx, cy, cz)).or_default().push(samples.len());
            let interior = line_index
                .nearest(p)
                .is_none_or(|(_, d)| d > INTERIOR_MARGIN);
            samples.push(SurfaceSample {
                point: *p,
                normal: outer_normals[k],
                interior,
            });
        }

        Surface {
            kind,
            outer_index: PointIndex::new(&outer_points),
            outer_points,
            outer_normals,
            outer_areas,
            all_index: PointIndex::new(&centroids),
            all_points: centroids,
            all_normals: normals,
            samples,
        }
    }

    /// Outward normal of the outer cortex near `p` (area-weighted over a few mm).
    pub fn outer_normal(&self, p: &Point3<f64>) -> Vector3<f64> {
        let Some((_, d0)) = self.outer_index.nearest(p) else {
            return Vector3::zeros();
        };
        let mut n = Vector3::zeros();
        for k in self.outer_index.within(p, d0 + 3.0) {
            n += self.outer_normals[k] * self.outer_areas[k];
        }
        n.try_normalize(1e-12).unwrap_or_else(Vector3::zeros)
    }

    /// Direction from the fragment's nearby outer cortex towards `p` (points away from the
    /// fragment when `p` is on its rim), not normalised.
    pub fn away_direction(&self, p: &Point3<f64>) -> Vector3<f64> {
        let Some((_, d0)) = self.outer_index.nearest(p) else {
            return Vector3::zeros();
        };
        let mut c = Vector3::zeros();
        let mut w = 0.0;
        for k in self.outer_index.within(p, d0 + 6.0) {
            c += self.outer_points[k].coords * self.outer_areas[k];
            w += self.outer_areas[k];
        }
        if w <= 0.0 {
            return Vector3::zeros();
        }
        p.coords - c / w
    }

    /// The paper's sign vector: the oriented normal of the nearest mesh face.
    pub fn nearest_face_normal(&self, p: &Point3<f64>) -> Vector3<f64> {
        match self.all_index.nearest(p) {
            Some((k, _)) => self.all_normals[k],
            None => Vector3::zeros(),
        }
    }

    /// Number of mesh faces analysed (for diagnostics).
    pub fn face_count(&self) -> usize {
        self.all_points.len()
    }
}

/// Area-weighted mean of n · (p - c) / |p - c| over the faces, c their area-weighted centroid:
/// near 1 for a dome, about 0.5 for a tube, 0 for a flat cut, negative for a surface facing
/// inwards.
fn convexity(
    faces: impl Iterator<Item = usize> + Clone,
    centroids: &[Point3<f64>],
    normals: &[Vector3<f64>],
    areas: &[f64],
) -> f64 {
    let (mut c, mut w) = (Vector3::zeros(), 0.0);
    for t in faces.clone() {
        c += centroids[t].coords * areas[t];
        w += areas[t];
    }
    if w <= 0.0 {
        return f64::NEG_INFINITY;
    }
    let c = c / w;
    let mut s = 0.0;
    for t in faces {
        let d = centroids[t].coords - c;
        let len = d.norm();
        if len > 1e-9 {
            s += areas[t] * normals[t].dot(&d) / len;
        }
    }
    s / w
}

/// Fraction of a closed mesh's area that has an opposite wall (a face facing the other way)
/// straight behind it within [`SHELL_WALL_MM`]: most of it for a cortical shell, little for a
/// solid fragment. Every face is looked at up to about 4000 (the estimate needs no more).
fn paired_fraction(centroids: &[Point3<f64>], normals: &[Vector3<f64>], areas: &[f64]) -> f64 {
    let index = PointIndex::new(centroids);
    let step = (centroids.len() / 4000).max(1);
    let (mut paired, mut total) = (0.0, 0.0);
    for t in (0..centroids.len()).step_by(step) {
        let (p, n) = (centroids[t], normals[t]);
        total += areas[t];
        // Look around the point half a wall behind, so the query stays small.
        let probe = p - n * (SHELL_WALL_MM / 2.0);
        let found = index
            .within(&probe, SHELL_WALL_MM / 2.0 + 0.5)
            .into_iter()
            .any(|q| {
                let off = p - centroids[q];
                let depth = off.dot(&n);
                normals[q].dot(&n) < -0.7
                    && depth > 0.3
                    && depth <= SHELL_WALL_MM
                    && (off - n * depth).norm() < 2.0
            });
        if found {
            paired += areas[t];
        }
    }
    if total > 0.0 {
        paired / total
    } else {
        0.0
    }
}

/// For each triangle, its neighbours across manifold edges (edges shared by exactly two
/// triangles), with whether the shared edge runs the same way in both (an orientation flip).
fn edge_adjacency(mesh: &Mesh) -> Vec<Vec<(usize, bool)>> {
    let mut edges: HashMap<(u32, u32), Vec<(usize, bool)>> = HashMap::new();
    for (t, tri) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            if a == b {
                continue;
            }
            let key = (a.min(b), a.max(b));
            edges.entry(key).or_default().push((t, a < b));
        }
    }
    let mut adj = vec![Vec::new(); mesh.triangles.len()];
    let mut keys: Vec<_> = edges.into_iter().collect();
    keys.sort_unstable_by_key(|(k, _)| *k);
    for (_, users) in keys {
        if let [(t1, d1), (t2, d2)] = users[..] {
            if t1 != t2 {
                // Consistently oriented neighbours traverse the shared edge in opposite directions.
                let same_dir = d1 == d2;
                adj[t1].push((t2, same_dir));
                adj[t2].push((t1, same_dir));
            }
        }
    }
    adj
}

/// Per-triangle flip flags that make the winding consistent within each connected piece.
fn consistent_orientation(mesh: &Mesh, adj: &[Vec<(usize, bool)>]) -> Vec<bool> {
    let n = mesh.triangles.len();
    let mut flip = vec![false; n];
    let mut seen = vec![false; n];
    let mut stack = Vec::new();
    for s in 0..n {
        if seen[s] {
            continue;
        }
        seen[s] = true;
        stack.push(s);
        while let Some(t) = stack.pop() {
            for &(u, same_dir) in &adj[t] {
                if !seen[u] {
                    seen[u] = true;
                    flip[u] = flip[t] ^ same_dir;
                    stack.push(u);
                }
            }
        }
    }
    flip
}

/// Connected components of triangles over adjacency edges accepted by `joins`.
fn components(
    n: usize,
    adj: &[Vec<(usize, bool)>],
    joins: impl Fn(usize, usize) -> bool,
) -> Vec<usize> {
    let mut comp = vec![usize::MAX; n];
    let mut stack = Vec::new();
    for s in 0..n {
        if comp[s] != usize::MAX {
            continue;
        }
        comp[s] = s;
        stack.push(s);
        while let Some(t) = stack.pop() {
            for &(u, _) in &adj[t] {
                if comp[u] == usize::MAX && joins(t, u) {
                    comp[u] = s;
                    stack.push(u);
                }
            }
        }
    }
    comp
}
