//! CT-like fragments: the bone voxelised at a CT's voxel size, every voxel labelled
//! by the fracture plan that cut the surface, optionally blurred by a Gaussian point spread,
//! and each fragment meshed by surface nets at the half level, as a segmentation pipeline
//! (threshold, label, marching cubes) hands them over.
//!
//! Two kinds: SOLID fragments (the marrow filled: every voxel inside the outer surface, so a
//! fracture face is a broad surface through the bone) and CORTICAL SHELLS (only the voxels
//! within the cortical thickness of the outer surface: outer and inner cortex joined by a
//! narrow fracture band, the paper's kind of model, but with the voxel grid's smoothing).
//!
//! Written here rather than taken from a crate: the labelling must follow the generator's own
//! fracture plan voxel by voxel, and surface nets on a grid is already the phantom's mesher.

use crate::fracture::{self, Fractured, Step};
use crate::meshops::{self, SurfaceIndex};
use boneset_engine::Mesh;
use nalgebra::{Point3, Vector3};
use std::collections::VecDeque;

/// No fragment (outside the bone, or removed).
pub(crate) const EMPTY: u8 = u8::MAX;

/// How to make CT-like fragments.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CtOptions {
    /// Voxel edge, mm.
    pub voxel: f64,
    /// Standard deviation of the Gaussian point spread, mm (0: none; the meshes then show
    /// the voxel grid's steps smoothed only by surface nets' averaging).
    pub point_spread: f64,
    /// Solid fragments (marrow filled) rather than cortical shells.
    pub solid: bool,
    /// Cortical thickness of the shells, mm.
    pub thickness: f64,
    /// Width of bone removed on each side of every fracture face, mm.
    pub bone_loss: f64,
}

/// A labelled voxel grid over the bone: voxel centres at `lo + h·(i, j, k)`, each voxel the
/// index of its piece or [`EMPTY`].
#[derive(Debug, Clone)]
pub(crate) struct Grid {
    pub lo: Point3<f64>,
    pub h: f64,
    pub n: [usize; 3],
    pub label: Vec<u8>,
}

impl Grid {
    pub(crate) fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.n[0] * (j + self.n[1] * k)
    }
    pub(crate) fn pos(&self, i: usize, j: usize, k: usize) -> Point3<f64> {
        self.lo + Vector3::new(i as f64, j as f64, k as f64) * self.h
    }
    fn ijk(&self, v: usize) -> [usize; 3] {
        let i = v % self.n[0];
        let j = (v / self.n[0]) % self.n[1];
        [i, j, v / (self.n[0] * self.n[1])]
    }
    /// The 6 face neighbours of voxel `v` inside the grid.
    fn neighbours(&self, v: usize, out: &mut Vec<usize>) {
        out.clear();
        let [i, j, k] = self.ijk(v);
        let (sx, sy) = (1, self.n[0]);
        let sz = self.n[0] * self.n[1];
        if i > 0 {
            out.push(v - sx);
        }
        if i + 1 < self.n[0] {
            out.push(v + sx);
        }
        if j > 0 {
            out.push(v - sy);
        }
        if j + 1 < self.n[1] {
            out.push(v + sy);
        }
        if k > 0 {
            out.push(v - sz);
        }
        if k + 1 < self.n[2] {
            out.push(v + sz);
        }
    }
}

/// Voxels whose centre lies inside the closed `mesh`: per (x, y) column the crossings of a ray
/// along z with the triangles, filled between pairs. The grid is offset by an odd fraction of
/// a voxel so that no column passes exactly through a vertex or an edge of a mesh made on a
/// grid; a column with an odd number of crossings (a graze) is left empty and counted.
fn inside_voxels(mesh: &Mesh, lo: Point3<f64>, h: f64, n: [usize; 3]) -> (Vec<bool>, usize) {
    let mut cols: Vec<Vec<f64>> = vec![Vec::new(); n[0] * n[1]];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
        let (xmin, xmax) = (a.x.min(b.x).min(c.x), a.x.max(b.x).max(c.x));
        let (ymin, ymax) = (a.y.min(b.y).min(c.y), a.y.max(b.y).max(c.y));
        let i0 = ((xmin - lo.x) / h).ceil().max(0.0) as usize;
        let i1 = (((xmax - lo.x) / h).floor() as isize).min(n[0] as isize - 1);
        let j0 = ((ymin - lo.y) / h).ceil().max(0.0) as usize;
        let j1 = (((ymax - lo.y) / h).floor() as isize).min(n[1] as isize - 1);
        if i1 < 0 || j1 < 0 {
            continue;
        }
        let det = (b.x - a.x) * (c.y - a.y) - (c.x - a.x) * (b.y - a.y);
        if det.abs() < 1e-18 {
            continue;
        }
        for j in j0..=j1 as usize {
            let y = lo.y + j as f64 * h;
            for i in i0..=i1 as usize {
                let x = lo.x + i as f64 * h;
                let u = ((b.x - x) * (c.y - y) - (c.x - x) * (b.y - y)) / det;
                let v = ((c.x - x) * (a.y - y) - (a.x - x) * (c.y - y)) / det;
                let w = 1.0 - u - v;
                if u >= 0.0 && v >= 0.0 && w >= 0.0 {
                    cols[i + n[0] * j].push(u * a.z + v * b.z + w * c.z);
                }
            }
        }
    }
    let mut inside = vec![false; n[0] * n[1] * n[2]];
    let mut odd = 0;
    for (c, zs) in cols.iter_mut().enumerate() {
        if zs.is_empty() {
            continue;
        }
        if zs.len() % 2 == 1 {
            odd += 1;
            continue;
        }
        zs.sort_by(|a, b| a.total_cmp(b));
        for pair in zs.chunks(2) {
            let k0 = ((pair[0] - lo.z) / h).ceil().max(0.0) as usize;
            let k1 = (((pair[1] - lo.z) / h).floor() as isize).min(n[2] as isize - 1);
            for k in k0 as isize..=k1 {
                inside[c + n[0] * n[1] * k as usize] = true;
            }
        }
    }
    (inside, odd)
}

/// Per label, keeps the largest 6-connected component and gives every other one to the label
/// it touches most (or empties it when it touches none): a plan's wavy cuts leave islands in
/// the volume as on the surface.
fn absorb_islands(g: &mut Grid, labels: usize) {
    let mut comp = vec![u32::MAX; g.label.len()];
    let mut nb = Vec::with_capacity(6);
    for _ in 0..3 {
        comp.iter_mut().for_each(|c| *c = u32::MAX);
        // (label, size, voxels) per component.
        let mut comps: Vec<(u8, Vec<usize>)> = Vec::new();
        for start in 0..g.label.len() {
            if g.label[start] == EMPTY || comp[start] != u32::MAX {
                continue;
            }
            let l = g.label[start];
            let id = comps.len() as u32;
            let mut vox = vec![start];
            comp[start] = id;
            let mut queue = VecDeque::from([start]);
            while let Some(v) = queue.pop_front() {
                g.neighbours(v, &mut nb);
                for &w in &nb {
                    if g.label[w] == l && comp[w] == u32::MAX {
                        comp[w] = id;
                        vox.push(w);
                        queue.push_back(w);
                    }
                }
            }
            comps.push((l, vox));
        }
        let mut largest = vec![(0usize, u32::MAX); labels];
        for (id, (l, vox)) in comps.iter().enumerate() {
            let e = &mut largest[*l as usize];
            if vox.len() > e.0 {
                *e = (vox.len(), id as u32);
            }
        }
        let mut changed = false;
        for (id, (l, vox)) in comps.iter().enumerate() {
            if largest[*l as usize].1 == id as u32 {
                continue;
            }
            let mut votes = vec![0usize; labels];
            for &v in vox {
                g.neighbours(v, &mut nb);
                for &w in &nb {
                    let m = g.label[w];
                    if m != EMPTY && m != *l {
                        votes[m as usize] += 1;
                    }
                }
            }
            let best = (0..labels).max_by_key(|&m| (votes[m], std::cmp::Reverse(m)));
            let to = match best {
                Some(m) if votes[m] > 0 => m as u8,
                _ => EMPTY,
            };
            for &v in vox {
                g.label[v] = to;
            }
            changed = true;
        }
        if !changed {
            break;
        }
    }
}

/// Empties every voxel within `r` mm of a voxel of another fragment: `r` of bone lost on each
/// side of every fracture face.
fn remove_bone(g: &mut Grid, r: f64) {
    let m = (r / g.h).ceil() as isize;
    let mut offsets = Vec::new();
    for dk in -m..=m {
        for dj in -m..=m {
            for di in -m..=m {
                let d2 = ((di * di + dj * dj + dk * dk) as f64) * g.h * g.h;
                if d2 > 0.0 && d2 <= r * r + 1e-9 {
                    offsets.push([di, dj, dk]);
                }
            }
        }
    }
    let before = g.label.clone();
    for v in 0..before.len() {
        let l = before[v];
        if l == EMPTY {
            continue;
        }
        let [i, j, k] = g.ijk(v).map(|x| x as isize);
        let hit = offsets.iter().any(|o| {
            let (a, b, c) = (i + o[0], j + o[1], k + o[2]);
            if a < 0
                || b < 0
                || c < 0
                || a >= g.n[0] as isize
                || b >= g.n[1] as isize
                || c >= g.n[2] as isize
            {
                return false;
            }
            let m = before[g.idx(a as usize, b as usize, c as usize)];
            m != EMPTY && m != l
        });
        if hit {
            g.label[v] = EMPTY;
        }
    }
}

/// In-place separable Gaussian blur of a grid field, `sigma` in voxels.
fn blur(field: &mut [f64], n: [usize; 3], sigma: f64) {
    let r = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f64> = (-r..=r)
        .map(|x| libm::exp(-0.5 * (x as f64 / sigma).powi(2)))
        .collect();
    let sum: f64 = kernel.iter().sum();
    let kernel: Vec<f64> = kernel.iter().map(|k| k / sum).collect();
    let strides = [1, n[0], n[0] * n[1]];
    let mut line = Vec::new();
    for axis in 0..3 {
        let len = n[axis];
        let stride = strides[axis];
        for start in 0..field.len() {
            // Visit each line once, from its first voxel.
            if !(start / stride).is_multiple_of(len) {
                continue;
            }
            line.clear();
            line.extend((0..len).map(|t| field[start + t * stride]));
            for t in 0..len as isize {
                let mut acc = 0.0;
                for (q, w) in kernel.iter().enumerate() {
                    let s = t + q as isize - r;
                    if s >= 0 && s < len as isize {
                        acc += w * line[s as usize];
                    }
                }
                field[start + t as usize * stride] = acc;
            }
        }
    }
}

/// One fragment's CT-like mesh and figures about the voxels behind it.
pub(crate) struct CtFragment {
    /// Closed, outward oriented (its largest component).
    pub mesh: Mesh,
    /// Voxels labelled with the fragment.
    pub voxels: usize,
}

/// The CT-like meshes of the pieces of `fr` (one per piece, in piece order), made from the
/// bone surface `fr.original`, and the labelled grid they were meshed from (before the blur).
pub(crate) fn ct_fragments(
    fr: &Fractured,
    o: &CtOptions,
) -> Result<(Vec<CtFragment>, Grid), String> {
    let g = label_grid(fr, o)?;
    let out = mesh_grid(fr, o, &g)?;
    Ok((out, g))
}

/// The bone voxelised and every voxel labelled by the fracture plan (islands absorbed, bone
/// loss removed).
fn label_grid(fr: &Fractured, o: &CtOptions) -> Result<Grid, String> {
    let surface = &fr.original;
    let h = o.voxel;
    let (mut lo, mut hi) = (
        Vector3::repeat(f64::INFINITY),
        Vector3::repeat(f64::NEG_INFINITY),
    );
    for p in &surface.vertices {
        lo = lo.inf(&p.coords);
        hi = hi.sup(&p.coords);
    }
    // An odd fraction of a voxel off any grid the surface was made on (see `inside_voxels`).
    let lo = Point3::from(lo - Vector3::repeat(3.0 * h + std::f64::consts::FRAC_1_PI * h));
    let n = [0, 1, 2].map(|k| ((hi[k] - lo[k]) / h).ceil() as usize + 4);
    let (inside, odd) = inside_voxels(surface, lo, h, n);
    if odd > n[0] * n[1] / 100 {
        return Err(format!(
            "voxelisation: {odd} columns cross the surface an odd number of times; is the bone closed?"
        ));
    }
    let mut g = Grid {
        lo,
        h,
        n,
        label: vec![EMPTY; inside.len()],
    };
    let index = (!o.solid).then(|| SurfaceIndex::new(surface));
    let plan: &[Step] = &fr.plan;
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                let v = g.idx(i, j, k);
                if !inside[v] {
                    continue;
                }
                let p = g.pos(i, j, k);
                if let Some(ix) = &index {
                    // The cortex: within the thickness of the outer surface. The nearest
                    // vertex bounds the distance from above; most voxels are decided by it.
                    if ix.nearest_vertex_distance(&p) > o.thickness + 2.5
                        || ix.distance(&p) > o.thickness
                    {
                        continue;
                    }
                }
                g.label[v] = fracture::label_at(plan, &p);
            }
        }
    }
    let labels = fr.pieces.len();
    absorb_islands(&mut g, labels);
    if o.bone_loss > 0.0 {
        remove_bone(&mut g, o.bone_loss);
        absorb_islands(&mut g, labels);
    }
    Ok(g)
}

/// Each piece's voxels of `g` meshed by surface nets (after the point spread's blur).
fn mesh_grid(fr: &Fractured, o: &CtOptions, g: &Grid) -> Result<Vec<CtFragment>, String> {
    let (h, n) = (g.h, g.n);
    let labels = fr.pieces.len();
    let mut out = Vec::with_capacity(labels);
    for (li, piece) in fr.pieces.iter().enumerate() {
        let l = li as u8;
        let (mut bmin, mut bmax) = ([usize::MAX; 3], [0usize; 3]);
        let mut count = 0usize;
        for (v, &x) in g.label.iter().enumerate() {
            if x == l {
                let c = g.ijk(v);
                for a in 0..3 {
                    bmin[a] = bmin[a].min(c[a]);
                    bmax[a] = bmax[a].max(c[a]);
                }
                count += 1;
            }
        }
        if count < 8 {
            return Err(format!("fragment {}: no voxels at {h} mm", piece.id));
        }
        // The sub-grid: the fragment's voxels plus a margin for the blur and the mesher.
        let pad = 2 + (3.0 * o.point_spread / h).ceil() as usize;
        let sub_lo = [0, 1, 2].map(|a| bmin[a] as isize - pad as isize);
        let sn = [0, 1, 2].map(|a| bmax[a] - bmin[a] + 1 + 2 * pad);
        let mut field = vec![0.0f64; sn[0] * sn[1] * sn[2]];
        for k in 0..sn[2] {
            for j in 0..sn[1] {
                for i in 0..sn[0] {
                    let (gi, gj, gk) = (
                        sub_lo[0] + i as isize,
                        sub_lo[1] + j as isize,
                        sub_lo[2] + k as isize,
                    );
                    if gi < 0
                        || gj < 0
                        || gk < 0
                        || gi >= n[0] as isize
                        || gj >= n[1] as isize
                        || gk >= n[2] as isize
                    {
                        continue;
                    }
                    if g.label[g.idx(gi as usize, gj as usize, gk as usize)] == l {
                        field[i + sn[0] * (j + sn[1] * k)] = 1.0;
                    }
                }
            }
        }
        if o.point_spread > 0.0 {
            blur(&mut field, sn, o.point_spread / h);
        }
        // Negative inside; the margin voxels stay outside.
        for x in &mut field {
            *x = 0.5 - *x;
        }
        let origin = g.lo + Vector3::new(sub_lo[0] as f64, sub_lo[1] as f64, sub_lo[2] as f64) * h;
        fill_ambiguous_faces(&mut field, sn);
        let mesh = crate::phantom::surface_nets_grid(&mut field, sn, origin, h, None);
        let mesh = largest_component(&mesh);
        if mesh.triangles.len() < 100 {
            return Err(format!(
                "fragment {}: its CT surface has only {} triangles at {h} mm voxels",
                piece.id,
                mesh.triangles.len()
            ));
        }
        out.push(CtFragment {
            mesh,
            voxels: count,
        });
    }
    Ok(out)
}

/// Makes every grid face whose corners alternate in sign (which would give surface nets a
/// non-manifold edge) connect its inside corners, by moving its outside corner nearest the
/// level just inside. The inside only grows, so this ends; on a voxel field (many exact ties)
/// the phantom mesher's own resolution, which flips either way, may not.
fn fill_ambiguous_faces(val: &mut [f64], n: [usize; 3]) {
    let idx = |i: usize, j: usize, k: usize| i + n[0] * (j + n[1] * k);
    loop {
        let mut changed = false;
        for a in 0..3 {
            let (b, c) = ((a + 1) % 3, (a + 2) % 3);
            for k in 0..n[2] {
                for j in 0..n[1] {
                    for i in 0..n[0] {
                        let o = [i, j, k];
                        if o[b] + 1 >= n[b] || o[c] + 1 >= n[c] {
                            continue;
                        }
                        let corner = |db: usize, dc: usize| {
                            let mut q = o;
                            q[b] += db;
                            q[c] += dc;
                            idx(q[0], q[1], q[2])
                        };
                        let ids = [corner(0, 0), corner(1, 0), corner(1, 1), corner(0, 1)];
                        let s = ids.map(|x| val[x] < 0.0);
                        if s[0] == s[2] && s[1] == s[3] && s[0] != s[1] {
                            let m = *ids
                                .iter()
                                .filter(|&&x| val[x] >= 0.0)
                                .min_by(|&&x, &&y| val[x].total_cmp(&val[y]))
                                .expect("two corners are outside");
                            val[m] = -1e-9;
                            changed = true;
                        }
                    }
                }
            }
        }
        if !changed {
            break;
        }
    }
}

/// The largest edge-connected component of a mesh, vertices renumbered.
fn largest_component(mesh: &Mesh) -> Mesh {
    let (ncomp, comp) = meshops::edge_components(&mesh.triangles);
    let tris: Vec<[u32; 3]> = if ncomp > 1 {
        let mut count = vec![0usize; ncomp];
        for &c in &comp {
            count[c as usize] += 1;
        }
        let best = (0..ncomp).max_by_key(|&c| count[c]).expect("ncomp > 1") as u32;
        mesh.triangles
            .iter()
            .zip(&comp)
            .filter(|(_, &c)| c == best)
            .map(|(t, _)| *t)
            .collect()
    } else {
        mesh.triangles.clone()
    };
    meshops::submesh(&mesh.vertices, &tris).0
}
