//! Triangle-mesh utilities the generator needs: closedness checks, normals, components,
//! boundary loops, OBB area, edge subdivision, triangle splitting templates, closest points.

use boneset_engine::Mesh;
use nalgebra::{Point3, Vector3};
use std::collections::HashMap;

/// What is wrong (if anything) with a mesh that should be closed and consistently oriented.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ClosedCheck {
    /// Directed edges whose reverse is missing (holes, or flipped neighbours).
    pub unmatched_edges: usize,
    /// Directed edges used by more than one triangle (non-manifold or inconsistent orientation).
    pub duplicate_edges: usize,
    /// Triangles with a repeated vertex index.
    pub degenerate_triangles: usize,
}

impl ClosedCheck {
    /// True when every edge is shared by exactly two triangles in opposite directions.
    pub fn is_closed_and_oriented(&self) -> bool {
        *self == ClosedCheck::default()
    }
}

/// Checks that every directed edge occurs once and its reverse once: watertight, manifold along
/// edges, consistently oriented.
pub fn check_closed(mesh: &Mesh) -> ClosedCheck {
    let mut count: HashMap<(u32, u32), u32> = HashMap::with_capacity(mesh.triangles.len() * 3);
    let mut check = ClosedCheck::default();
    for t in &mesh.triangles {
        if t[0] == t[1] || t[1] == t[2] || t[2] == t[0] {
            check.degenerate_triangles += 1;
        }
        for e in 0..3 {
            *count.entry((t[e], t[(e + 1) % 3])).or_insert(0) += 1;
        }
    }
    for (&(a, b), &n) in &count {
        if n > 1 {
            check.duplicate_edges += 1;
        }
        if !count.contains_key(&(b, a)) {
            check.unmatched_edges += 1;
        }
    }
    check
}

/// Signed enclosed volume (mm³); positive for a closed mesh oriented outward.
pub fn signed_volume(mesh: &Mesh) -> f64 {
    mesh.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize].coords);
            a.dot(&b.cross(&c)) / 6.0
        })
        .sum()
}

/// Vertex normals averaged over the 1-ring `iterations` times: the offset inner cortex then
/// follows the bone's shape, not its facets.
pub fn smoothed_normals(
    vertices: &[Point3<f64>],
    triangles: &[[u32; 3]],
    iterations: usize,
) -> Vec<Vector3<f64>> {
    let mut n = boneset_engine::geometry::vertex_normals(vertices, triangles);
    let nb = vertex_neighbours(vertices.len(), triangles);
    for _ in 0..iterations {
        let next: Vec<Vector3<f64>> = (0..n.len())
            .map(|i| {
                let mut s = n[i] * 2.0;
                for &j in &nb[i] {
                    s += n[j as usize];
                }
                let l = s.norm();
                if l > 0.0 {
                    s / l
                } else {
                    n[i]
                }
            })
            .collect();
        n = next;
    }
    n
}

/// Sorted unique 1-ring neighbours of every vertex.
pub fn vertex_neighbours(n_vertices: usize, triangles: &[[u32; 3]]) -> Vec<Vec<u32>> {
    let mut nb = vec![Vec::new(); n_vertices];
    for t in triangles {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            nb[a as usize].push(b);
            nb[b as usize].push(a);
        }
    }
    for l in &mut nb {
        l.sort_unstable();
        l.dedup();
    }
    nb
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let p = parent[parent[i as usize] as usize];
        parent[i as usize] = p;
        i = p;
    }
    i
}

/// Connected components of triangles joined by shared edges: (count, component per triangle,
/// numbered in order of first triangle).
pub fn edge_components(triangles: &[[u32; 3]]) -> (usize, Vec<u32>) {
    let mut parent: Vec<u32> = (0..triangles.len() as u32).collect();
    let mut owner: HashMap<(u32, u32), u32> = HashMap::with_capacity(triangles.len() * 2);
    for (ti, t) in triangles.iter().enumerate() {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            let key = (a.min(b), a.max(b));
            if let Some(&other) = owner.get(&key) {
                let (ra, rb) = (find(&mut parent, ti as u32), find(&mut parent, other));
                if ra != rb {
                    parent[ra.max(rb) as usize] = ra.min(rb);
                }
            } else {
                owner.insert(key, ti as u32);
            }
        }
    }
    let mut id = vec![u32::MAX; triangles.len()];
    let mut label: HashMap<u32, u32> = HashMap::new();
    for (ti, slot) in id.iter_mut().enumerate() {
        let r = find(&mut parent, ti as u32);
        let next = label.len() as u32;
        *slot = *label.entry(r).or_insert(next);
    }
    (label.len(), id)
}

/// Boundary loops of a triangle set, each in the direction its edges run in the triangles
/// (counter-clockwise around the patch seen from outside, for an outward-oriented patch).
/// Fails when the boundary pinches (a vertex with two outgoing boundary edges).
pub fn boundary_loops(triangles: &[[u32; 3]]) -> Result<Vec<Vec<u32>>, String> {
    let mut directed: HashMap<(u32, u32), u32> = HashMap::with_capacity(triangles.len() * 3);
    for t in triangles {
        for e in 0..3 {
            *directed.entry((t[e], t[(e + 1) % 3])).or_insert(0) += 1;
        }
    }
    let mut next: HashMap<u32, u32> = HashMap::new();
    let mut starts: Vec<u32> = Vec::new();
    for t in triangles {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            if directed[&(a, b)] > 1 {
                return Err("non-manifold or inconsistently oriented edge".into());
            }
            if !directed.contains_key(&(b, a)) {
                if next.insert(a, b).is_some() {
                    return Err(format!("boundary pinches at vertex {a}"));
                }
                starts.push(a);
            }
        }
    }
    let mut seen: HashMap<u32, bool> = HashMap::new();
    let mut loops = Vec::new();
    for &s in &starts {
        if seen.contains_key(&s) {
            continue;
        }
        let mut lp = vec![s];
        seen.insert(s, true);
        let mut cur = next[&s];
        while cur != s {
            if seen.insert(cur, true).is_some() {
                return Err("boundary is not a set of simple loops".into());
            }
            lp.push(cur);
            cur = *next
                .get(&cur)
                .ok_or_else(|| "open boundary chain".to_string())?;
        }
        loops.push(lp);
    }
    Ok(loops)
}

/// The paper's fragment area: product of the two longest sides of the PCA-oriented bounding
/// box — the engine's own measure, so a generated fragment passes its area filter exactly
/// when the engine's check says so.
pub fn obb_area(points: &[Point3<f64>]) -> f64 {
    if points.len() < 3 {
        return 0.0;
    }
    boneset_engine::geometry::Obb::of(points).area()
}

/// Splits one triangle given optional new vertices on its edges (edge i runs from corner i to
/// corner i+1), keeping the orientation. With two split edges the quad is split along its
/// shorter diagonal.
pub fn split_triangle(
    t: [u32; 3],
    mids: [Option<u32>; 3],
    pos: &[Point3<f64>],
    out: &mut Vec<[u32; 3]>,
) {
    let n = mids.iter().filter(|m| m.is_some()).count();
    match n {
        0 => out.push(t),
        1 => {
            let i = mids.iter().position(|m| m.is_some()).unwrap();
            let (a, b, c) = (t[i], t[(i + 1) % 3], t[(i + 2) % 3]);
            let m = mids[i].unwrap();
            out.push([a, m, c]);
            out.push([m, b, c]);
        }
        2 => {
            // Corner vertex shared by both split edges: edges i and i+1 meet at corner i+1.
            let i = (0..3)
                .find(|&i| mids[i].is_some() && mids[(i + 1) % 3].is_some())
                .unwrap();
            let (a, b, c) = (t[i], t[(i + 1) % 3], t[(i + 2) % 3]);
            let (m1, m2) = (mids[i].unwrap(), mids[(i + 1) % 3].unwrap());
            out.push([m1, b, m2]);
            let d_am2 = (pos[a as usize] - pos[m2 as usize]).norm_squared();
            let d_m1c = (pos[m1 as usize] - pos[c as usize]).norm_squared();
            if d_am2 <= d_m1c {
                out.push([a, m1, m2]);
                out.push([a, m2, c]);
            } else {
                out.push([a, m1, c]);
                out.push([m1, m2, c]);
            }
        }
        _ => {
            let (m0, m1, m2) = (mids[0].unwrap(), mids[1].unwrap(), mids[2].unwrap());
            out.push([t[0], m0, m2]);
            out.push([m0, t[1], m1]);
            out.push([m2, m1, t[2]]);
            out.push([m0, m1, m2]);
        }
    }
}

/// Splits edges longer than `max_len` at their midpoints until none is left (at most 20
/// passes), keeping the mesh closed and its orientation.
pub fn subdivide_long_edges(mesh: &Mesh, max_len: f64) -> Mesh {
    let mut v = mesh.vertices.clone();
    let mut tris = mesh.triangles.clone();
    let max2 = max_len * max_len;
    for _ in 0..20 {
        let mut mids: HashMap<(u32, u32), u32> = HashMap::new();
        for t in &tris {
            for e in 0..3 {
                let (a, b) = (t[e], t[(e + 1) % 3]);
                let key = (a.min(b), a.max(b));
                if !mids.contains_key(&key) && (v[a as usize] - v[b as usize]).norm_squared() > max2
                {
                    let m =
                        Point3::from((v[key.0 as usize].coords + v[key.1 as usize].coords) * 0.5);
                    v.push(m);
                    mids.insert(key, (v.len() - 1) as u32);
                }
            }
        }
        if mids.is_empty() {
            break;
        }
        let mut out = Vec::with_capacity(tris.len() * 2);
        for t in &tris {
            let m = [0, 1, 2].map(|e| {
                let (a, b) = (t[e], t[(e + 1) % 3]);
                mids.get(&(a.min(b), a.max(b))).copied()
            });
            split_triangle(*t, m, &v, &mut out);
        }
        tris = out;
    }
    Mesh {
        vertices: v,
        triangles: tris,
    }
}

/// Closest point to `p` on triangle (a, b, c) (Ericson, Real-Time Collision Detection 5.1.5).
pub fn closest_point_on_triangle(
    p: &Point3<f64>,
    a: &Point3<f64>,
    b: &Point3<f64>,
    c: &Point3<f64>,
) -> Point3<f64> {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = 1.0 / (va + vb + vc);
    a + ab * (vb * denom) + ac * (vc * denom)
}

/// Closest-point queries on a triangle mesh: a k-d tree of its vertices, then the triangles
/// around the nearest few. Exact while the mesh's triangles are not much larger than the
/// distance asked about (the generator's meshes have edges of 2 mm at most).
pub struct SurfaceIndex {
    mesh: Mesh,
    tree: kiddo::ImmutableKdTree<f64, 3>,
    vertex_faces: Vec<Vec<u32>>,
}

impl SurfaceIndex {
    /// Indexes `mesh`.
    pub fn new(mesh: &Mesh) -> SurfaceIndex {
        let pts: Vec<[f64; 3]> = mesh.vertices.iter().map(|p| [p.x, p.y, p.z]).collect();
        let tree = kiddo::ImmutableKdTree::new_from_slice(&pts);
        let mut vertex_faces = vec![Vec::new(); mesh.vertices.len()];
        for (i, t) in mesh.triangles.iter().enumerate() {
            for &v in t {
                vertex_faces[v as usize].push(i as u32);
            }
        }
        SurfaceIndex {
            mesh: mesh.clone(),
            tree,
            vertex_faces,
        }
    }

    /// The indexed mesh.
    pub fn mesh(&self) -> &Mesh {
        &self.mesh
    }

    /// The closest point to `q` on the mesh, its distance and its triangle.
    pub fn closest(&self, q: &Point3<f64>) -> (Point3<f64>, f64, u32) {
        let near = self.tree.nearest_n::<kiddo::SquaredEuclidean>(
            &[q.x, q.y, q.z],
            std::num::NonZero::new(6).expect("6 > 0"),
        );
        let mut best = (*q, f64::INFINITY, u32::MAX);
        for n in near {
            for &f in &self.vertex_faces[n.item as usize] {
                let [a, b, c] =
                    self.mesh.triangles[f as usize].map(|i| self.mesh.vertices[i as usize]);
                let p = closest_point_on_triangle(q, &a, &b, &c);
                let d = (p - q).norm();
                if d < best.1 {
                    best = (p, d, f);
                }
            }
        }
        best
    }

    /// Distance from `q` to the mesh.
    pub fn distance(&self, q: &Point3<f64>) -> f64 {
        self.closest(q).1
    }

    /// Distance from `q` to the nearest vertex: an upper bound of [`SurfaceIndex::distance`],
    /// and cheaper.
    pub fn nearest_vertex_distance(&self, q: &Point3<f64>) -> f64 {
        self.tree
            .nearest_one::<kiddo::SquaredEuclidean>(&[q.x, q.y, q.z])
            .distance
            .sqrt()
    }
}

/// Mean edge length of a mesh (each undirected edge counted from both sides).
pub fn mean_edge_length(mesh: &Mesh) -> f64 {
    let mut s = 0.0;
    let mut n = 0usize;
    for t in &mesh.triangles {
        for e in 0..3 {
            s += (mesh.vertices[t[e] as usize] - mesh.vertices[t[(e + 1) % 3] as usize]).norm();
            n += 1;
        }
    }
    if n == 0 {
        0.0
    } else {
        s / n as f64
    }
}

/// The sub-mesh made of the given triangles, vertices renumbered in order of first use.
/// Returns the mesh and, per local vertex, its index in the parent.
pub fn submesh(vertices: &[Point3<f64>], triangles: &[[u32; 3]]) -> (Mesh, Vec<u32>) {
    let mut map: HashMap<u32, u32> = HashMap::new();
    let mut parent = Vec::new();
    let mut tris = Vec::with_capacity(triangles.len());
    for t in triangles {
        tris.push(t.map(|i| {
            *map.entry(i).or_insert_with(|| {
                parent.push(i);
                (parent.len() - 1) as u32
            })
        }));
    }
    let verts = parent.iter().map(|&i| vertices[i as usize]).collect();
    (
        Mesh {
            vertices: verts,
            triangles: tris,
        },
        parent,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tetra() -> Mesh {
        Mesh {
            vertices: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(1.0, 0.0, 0.0),
                Point3::new(0.0, 1.0, 0.0),
                Point3::new(0.0, 0.0, 1.0),
            ],
            triangles: vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]],
        }
    }

    #[test]
    fn tetra_is_closed_and_positive() {
        let m = tetra();
        assert!(check_closed(&m).is_closed_and_oriented());
        assert!((signed_volume(&m) - 1.0 / 6.0).abs() < 1e-12);
        let s = subdivide_long_edges(&m, 0.3);
        assert!(check_closed(&s).is_closed_and_oriented());
        assert!((signed_volume(&s) - 1.0 / 6.0).abs() < 1e-12);
        assert!(mean_edge_length(&s) < 0.3);
    }

    #[test]
    fn open_patch_has_one_loop() {
        let m = tetra();
        let loops = boundary_loops(&m.triangles[..3]).unwrap();
        assert_eq!(loops.len(), 1);
        assert_eq!(loops[0].len(), 3);
        assert_eq!(edge_components(&m.triangles[..3]).0, 1);
    }

    #[test]
    fn closest_point_cases() {
        let (a, b, c) = (
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(0.0, 1.0, 0.0),
        );
        let q = closest_point_on_triangle(&Point3::new(0.2, 0.2, 1.0), &a, &b, &c);
        assert!((q - Point3::new(0.2, 0.2, 0.0)).norm() < 1e-12);
        let q = closest_point_on_triangle(&Point3::new(2.0, 2.0, 0.0), &a, &b, &c);
        assert!((q - Point3::new(0.5, 0.5, 0.0)).norm() < 1e-12);
    }
}
