//! One label of a volume to a closed fragment surface: the label's largest 26-connected part,
//! made well-composed (no two voxels touching only along an edge or at a corner, so the
//! surface is a 2-manifold), meshed by surface nets, then smoothed (Taubin's non-shrinking
//! λ|μ passes) with every vertex kept inside its own grid cell (as VTK's SurfaceNets3D
//! constrains it): voxel steps, which would look like fracture edges to the engine, are gone,
//! and the surface stays within one voxel of the segmentation.
//!
//! Everything is done in voxel index coordinates, where the grid is uniform, and mapped to
//! world mm at the end: the umbrella smoothing commutes with the affine, so anisotropic and
//! oblique grids need nothing special.

use super::LabelVolume;
use boneset_engine::Mesh;
use nalgebra::{Matrix3, Point3, Vector3};
use rayon::prelude::*;
use std::fmt;

/// Fewest voxels a label's largest part must have; fewer is noise, not a fragment.
pub const MIN_LABEL_VOXELS: usize = 27;
/// Smallest volume a label's largest part must have, mm³ (a 2.7 mm cube); smaller is noise.
pub const MIN_LABEL_MM3: f64 = 20.0;
/// Share of a label's surface lying on the volume's border from which the label is refused:
/// a background or body mask, or a label map that is inverted, not a bone fragment.
pub const MAX_EDGE_SHARE: f64 = 0.5;
/// A second part of a label with at least this share of the largest part's voxels (and not
/// noise itself) means two fragments share the label.
const SPLIT_SHARE: f64 = 0.1;
/// Smoothing passes, alternately λ (towards the neighbours' mean) and μ (away from it,
/// undoing the shrinkage), each followed by clamping into the vertex's cell.
const SMOOTHING_PASSES: usize = 20;
const LAMBDA: f64 = 0.5;
const MU: f64 = -0.53;

/// Why a label gives no fragment surface.
#[derive(Debug, Clone, PartialEq)]
pub enum LabelFault {
    /// No voxel has the label.
    Empty {
        /// The label.
        label: u16,
    },
    /// The label's largest connected part is too small to be a fragment.
    Noise {
        /// The label.
        label: u16,
        /// Voxels of the largest part.
        voxels: usize,
        /// Its volume, mm³.
        volume_mm3: f64,
        /// All voxels of the label.
        total: usize,
    },
    /// Most of the label's surface is the volume's border.
    AtEdge {
        /// The label.
        label: u16,
        /// Share of its surface on the border (0-1).
        share: f64,
    },
    /// The label has two or more large separate parts.
    Split {
        /// The label.
        label: u16,
        /// Voxels of the largest part.
        largest: usize,
        /// Voxels of the second largest.
        second: usize,
        /// Parts that are not noise.
        parts: usize,
    },
}

impl LabelFault {
    /// A stable machine-readable code: `empty_label`, `noise_label`, `label_at_edge`,
    /// `split_label`.
    pub fn code(&self) -> &'static str {
        match self {
            LabelFault::Empty { .. } => "empty_label",
            LabelFault::Noise { .. } => "noise_label",
            LabelFault::AtEdge { .. } => "label_at_edge",
            LabelFault::Split { .. } => "split_label",
        }
    }

    /// The label at fault.
    pub fn label(&self) -> u16 {
        match self {
            LabelFault::Empty { label }
            | LabelFault::Noise { label, .. }
            | LabelFault::AtEdge { label, .. }
            | LabelFault::Split { label, .. } => *label,
        }
    }
}

impl fmt::Display for LabelFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LabelFault::Empty { label } => write!(
                f,
                "label {label} has no voxels in the volume; check the label value (the volume's labels are listed by any viewer) or remove the fragment"
            ),
            LabelFault::Noise { label, voxels, volume_mm3, total } => write!(
                f,
                "label {label} is noise, not a fragment: its largest connected part has {voxels} voxels ({volume_mm3:.1} mm³; {total} voxels in all), at least {MIN_LABEL_VOXELS} voxels and {MIN_LABEL_MM3} mm³ are needed"
            ),
            LabelFault::AtEdge { label, share } => write!(
                f,
                "label {label} touches the volume's edge on {:.0} % of its surface: a background or body mask rather than a bone fragment (is the label map inverted?)",
                share * 100.0
            ),
            LabelFault::Split { label, largest, second, parts } => write!(
                f,
                "label {label} has {parts} separate parts ({largest} and {second} voxels, the largest two): give each fragment its own label"
            ),
        }
    }
}

/// Figures about the voxels behind a label's surface.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelStats {
    /// Voxels of the label in the volume.
    pub voxels: usize,
    /// Voxels of the part that was meshed.
    pub kept_voxels: usize,
    /// Connected parts (26-connectivity) of the label.
    pub parts: usize,
    /// Voxels added to make the part well-composed (a manifold surface).
    pub filled_voxels: usize,
    /// Share of the surface on the volume's border (0-1): there the surface is a flat cap.
    pub edge_share: f64,
}

/// The bounding box (inclusive voxel indices) and voxel count of one label.
#[derive(Debug, Clone, Copy)]
pub(super) struct LabelBox {
    lo: [usize; 3],
    hi: [usize; 3],
    count: usize,
}

impl LabelBox {
    fn empty() -> Self {
        LabelBox {
            lo: [usize::MAX; 3],
            hi: [0; 3],
            count: 0,
        }
    }
    fn add(&mut self, p: [usize; 3]) {
        for (a, &x) in p.iter().enumerate() {
            self.lo[a] = self.lo[a].min(x);
            self.hi[a] = self.hi[a].max(x);
        }
        self.count += 1;
    }
    fn merge(mut self, o: &LabelBox) -> Self {
        for a in 0..3 {
            self.lo[a] = self.lo[a].min(o.lo[a]);
            self.hi[a] = self.hi[a].max(o.hi[a]);
        }
        self.count += o.count;
        self
    }
}

/// Bounding boxes of the `wanted` labels, one pass over the volume (slices in parallel).
pub(super) fn label_boxes(v: &LabelVolume, wanted: &[u16]) -> Vec<LabelBox> {
    let mut slot = vec![u16::MAX; usize::from(u16::MAX) + 1];
    for (s, &l) in wanted.iter().enumerate() {
        if slot[usize::from(l)] == u16::MAX {
            slot[usize::from(l)] = s as u16;
        }
    }
    let [nx, ny, nz] = v.dims;
    let per_slice = nx * ny;
    let found = (0..nz)
        .into_par_iter()
        .fold(
            || vec![LabelBox::empty(); wanted.len()],
            |mut acc, k| {
                let slice = &v.labels[k * per_slice..(k + 1) * per_slice];
                for j in 0..ny {
                    let row = &slice[j * nx..(j + 1) * nx];
                    for (i, &l) in row.iter().enumerate() {
                        if l != 0 {
                            let s = slot[usize::from(l)];
                            if s != u16::MAX {
                                acc[usize::from(s)].add([i, j, k]);
                            }
                        }
                    }
                }
                acc
            },
        )
        .reduce(
            || vec![LabelBox::empty(); wanted.len()],
            |a, b| a.iter().zip(&b).map(|(x, y)| x.merge(y)).collect(),
        );
    // A label named twice gets the same box both times.
    wanted
        .iter()
        .map(|&l| found[usize::from(slot[usize::from(l)])])
        .collect()
}

/// The surface of `label` in world mm with figures about its voxels, or why there is none.
///
/// The label's largest 26-connected part is meshed; smaller parts are dropped as noise unless
/// one holds a tenth of the largest's voxels ([`LabelFault::Split`]). Where the label reaches
/// the volume's border the surface is closed by a flat cap. Triangles are oriented outwards
/// in world coordinates.
pub fn label_mesh(volume: &LabelVolume, label: u16) -> Result<(Mesh, LabelStats), LabelFault> {
    let b = label_boxes(volume, &[label]);
    mesh_in_box(volume, label, &b[0])
}

/// Background voxels around a label's box: two, so that every grid edge from background to
/// label has its four cells inside the grid (the mesher visits edges from index 1 on).
const PAD: usize = 2;

/// A label's voxels on a padded sub-grid: `mask[i + n0 * (j + n1 * k)]` for the voxel
/// `(i, j, k) + origin` of the volume, [`PAD`] voxels of background all round.
struct Grid {
    n: [usize; 3],
    /// Volume index of grid voxel (0, 0, 0) (the padding: [`PAD`] less than the box).
    origin: [isize; 3],
    mask: Vec<u8>,
}

impl Grid {
    fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.n[0] * (j + self.n[1] * k)
    }
    /// The 26 neighbour offsets in index space.
    fn offsets26(&self) -> Vec<isize> {
        let (sx, sy, sz) = (1isize, self.n[0] as isize, (self.n[0] * self.n[1]) as isize);
        let mut out = Vec::with_capacity(26);
        for dk in -1..=1 {
            for dj in -1..=1 {
                for di in -1..=1 {
                    if (di, dj, dk) != (0, 0, 0) {
                        out.push(di * sx + dj * sy + dk * sz);
                    }
                }
            }
        }
        out
    }
}

pub(super) fn mesh_in_box(
    v: &LabelVolume,
    label: u16,
    b: &LabelBox,
) -> Result<(Mesh, LabelStats), LabelFault> {
    if b.count == 0 {
        return Err(LabelFault::Empty { label });
    }
    let n = [0, 1, 2].map(|a| b.hi[a] - b.lo[a] + 1 + 2 * PAD);
    let origin = [0, 1, 2].map(|a| b.lo[a] as isize - PAD as isize);
    let mut g = Grid {
        n,
        origin,
        mask: vec![0u8; n[0] * n[1] * n[2]],
    };
    let [nx, ny, _] = v.dims;
    for k in b.lo[2]..=b.hi[2] {
        for j in b.lo[1]..=b.hi[1] {
            let row = &v.labels[nx * (j + ny * k)..][b.lo[0]..=b.hi[0]];
            let at = g.idx(PAD, j - b.lo[1] + PAD, k - b.lo[2] + PAD);
            for (m, &l) in g.mask[at..at + row.len()].iter_mut().zip(row) {
                *m = u8::from(l == label);
            }
        }
    }
    let (parts, kept) = keep_largest_part(&mut g, v.voxel_volume(), label, b.count)?;
    let edge_share = edge_share(&g, v.dims);
    if edge_share >= MAX_EDGE_SHARE {
        return Err(LabelFault::AtEdge {
            label,
            share: edge_share,
        });
    }
    let filled = make_well_composed(&mut g);
    let mesh = surface_nets(&g, &v.affine.fixed_view::<3, 3>(0, 0).into_owned(), v);
    Ok((
        mesh,
        LabelStats {
            voxels: b.count,
            kept_voxels: kept,
            parts,
            filled_voxels: filled,
            edge_share,
        },
    ))
}

/// Keeps the label's largest 26-connected part in the mask (1), clearing the rest; returns
/// the number of parts and the voxels kept.
fn keep_largest_part(
    g: &mut Grid,
    voxel_mm3: f64,
    label: u16,
    total: usize,
) -> Result<(usize, usize), LabelFault> {
    let off = g.offsets26();
    let mut stack: Vec<usize> = Vec::new();
    // Flood fill marking `to`, from `seed` over voxels marked `from`; the voxels filled.
    let fill = |mask: &mut [u8], stack: &mut Vec<usize>, seed: usize, from: u8, to: u8| {
        let mut count = 0usize;
        mask[seed] = to;
        stack.push(seed);
        while let Some(p) = stack.pop() {
            count += 1;
            for &o in &off {
                // The padding keeps every marked voxel's neighbours inside the grid.
                let q = (p as isize + o) as usize;
                if mask[q] == from {
                    mask[q] = to;
                    stack.push(q);
                }
            }
        }
        count
    };
    let mut parts: Vec<(usize, usize)> = Vec::new(); // (voxels, seed)
    for s in 0..g.mask.len() {
        if g.mask[s] == 1 {
            let c = fill(&mut g.mask, &mut stack, s, 1, 2);
            parts.push((c, s));
        }
    }
    parts.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
    let (largest, seed) = parts[0];
    let noise = |c: usize| c < MIN_LABEL_VOXELS || (c as f64) * voxel_mm3 < MIN_LABEL_MM3;
    if noise(largest) {
        return Err(LabelFault::Noise {
            label,
            voxels: largest,
            volume_mm3: largest as f64 * voxel_mm3,
            total,
        });
    }
    if let Some(&(second, _)) = parts.get(1) {
        if !noise(second) && second as f64 >= SPLIT_SHARE * largest as f64 {
            return Err(LabelFault::Split {
                label,
                largest,
                second,
                parts: parts.iter().filter(|p| !noise(p.0)).count(),
            });
        }
    }
    fill(&mut g.mask, &mut stack, seed, 2, 3);
    for m in &mut g.mask {
        *m = u8::from(*m == 3);
    }
    Ok((parts.len(), largest))
}

/// Share of the mask's boundary faces that lie on the volume's border.
fn edge_share(g: &Grid, dims: [usize; 3]) -> f64 {
    let (mut all, mut border) = (0usize, 0usize);
    let strides = [1, g.n[0], g.n[0] * g.n[1]];
    for k in 1..g.n[2] - 1 {
        for j in 1..g.n[1] - 1 {
            for i in 1..g.n[0] - 1 {
                let p = g.idx(i, j, k);
                if g.mask[p] == 0 {
                    continue;
                }
                let c = [i, j, k];
                for a in 0..3 {
                    let vol = g.origin[a] + c[a] as isize;
                    for (q, at_border) in [
                        (p - strides[a], vol == 0),
                        (p + strides[a], vol == dims[a] as isize - 1),
                    ] {
                        if g.mask[q] == 0 {
                            all += 1;
                            border += usize::from(at_border);
                        }
                    }
                }
            }
        }
    }
    if all == 0 {
        0.0
    } else {
        border as f64 / all as f64
    }
}

/// Adds voxels until no 2x2 square has only its diagonal set (either diagonal) and no 2x2x2
/// cube has only two opposite corners set or only two opposite corners clear: the
/// configurations whose surface-nets surface is not a 2-manifold. Returns the voxels added.
/// Every voxel added lies between set voxels, so the padding stays clear.
fn make_well_composed(g: &mut Grid) -> usize {
    let n = g.n;
    let mut added = 0usize;
    for _ in 0..64 {
        let mut changed = 0usize;
        for k in 0..n[2] - 1 {
            for j in 0..n[1] - 1 {
                for i in 0..n[0] - 1 {
                    let c = [0usize, 1, 2, 3, 4, 5, 6, 7]
                        .map(|q| g.idx(i + (q & 1), j + ((q >> 1) & 1), k + ((q >> 2) & 1)));
                    let mut bits = 0u8;
                    for (q, &p) in c.iter().enumerate() {
                        bits |= g.mask[p] << q;
                    }
                    if bits == 0 || bits == 0xff {
                        continue;
                    }
                    if let Some(fix) = fix_cube(bits) {
                        for (q, &p) in c.iter().enumerate() {
                            if fix & (1 << q) != 0 && g.mask[p] == 0 {
                                g.mask[p] = 1;
                                changed += 1;
                            }
                        }
                    }
                }
            }
        }
        added += changed;
        if changed == 0 {
            break;
        }
    }
    added
}

/// For a 2x2x2 cube (corner q at (q & 1, q >> 1 & 1, q >> 2 & 1)), the corners to set to
/// remove a critical configuration, if it has one.
fn fix_cube(bits: u8) -> Option<u8> {
    // The six faces as corner quadruples in cyclic order.
    const FACES: [[usize; 4]; 6] = [
        [0, 1, 3, 2],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 3, 7, 6],
        [0, 2, 6, 4],
        [1, 3, 7, 5],
    ];
    let on = |q: usize| bits & (1 << q) != 0;
    for f in FACES {
        let s = f.map(on);
        if s[0] == s[2] && s[1] == s[3] && s[0] != s[1] {
            // Set one clear corner of the face: the face's set diagonal gets connected.
            let clear = if s[0] { f[1] } else { f[0] };
            return Some(1 << clear);
        }
    }
    let count = bits.count_ones();
    for q in 0..4usize {
        let opp = 7 - q;
        let pair = (1u8 << q) | (1u8 << opp);
        if count == 2 && bits == pair {
            // Two corners meeting at a point: join them by a path through the cube.
            let a = q ^ 1;
            let b = a ^ 2;
            return Some((1 << a) | (1 << b));
        }
        if count == 6 && !bits == pair {
            return Some(1 << q);
        }
    }
    None
}

/// Surface nets on the mask, smoothed within the cells, mapped to world mm.
fn surface_nets(g: &Grid, lin: &Matrix3<f64>, v: &LabelVolume) -> Mesh {
    let n = g.n;
    // Vertices of two cell slices at a time: cells (i, j, k) span voxels i..=i+1 etc.
    let slice = n[0] * n[1];
    let mut ring = vec![u32::MAX; 2 * slice];
    let mut pos: Vec<Vector3<f64>> = Vec::new();
    let mut cell: Vec<[u32; 3]> = Vec::new();
    let mut quads: Vec<[u32; 4]> = Vec::new();
    for k in 0..n[2] - 1 {
        let cur = (k % 2) * slice;
        ring[cur..cur + slice]
            .iter_mut()
            .for_each(|x| *x = u32::MAX);
        slice_vertices(g, k, &mut ring[cur..cur + slice], &mut pos, &mut cell);
        let prev = ((k + 1) % 2) * slice;
        let (cur, prev) = (&ring[cur..cur + slice], &ring[prev..prev + slice]);
        slice_quads(g, k, cur, prev, &mut quads);
    }
    smooth(&mut pos, &cell, &quads);
    world_mesh(g, lin, v, &pos, &quads)
}

/// Corner `q` of a cell (or of a 2x2x2 cube) as offsets (q & 1, q >> 1 & 1, q >> 2 & 1).
fn corner(q: usize) -> [usize; 3] {
    [(q & 1), (q >> 1) & 1, (q >> 2) & 1]
}

/// The vertices of cell slice `k`: one per cell the surface crosses, its index kept in
/// `slab` (the slice's cells) for the quads that join them.
fn slice_vertices(
    g: &Grid,
    k: usize,
    slab: &mut [u32],
    pos: &mut Vec<Vector3<f64>>,
    cell: &mut Vec<[u32; 3]>,
) {
    let n = g.n;
    let on = |i: usize, j: usize, k: usize| g.mask[g.idx(i, j, k)] != 0;
    for j in 0..n[1] - 1 {
        for i in 0..n[0] - 1 {
            let s = [0, 1, 2, 3, 4, 5, 6, 7].map(|q| {
                let c = corner(q);
                on(i + c[0], j + c[1], k + c[2])
            });
            let ins = s.iter().filter(|&&x| x).count();
            if ins == 0 || ins == 8 {
                continue;
            }
            slab[i + n[0] * j] = pos.len() as u32;
            pos.push(Vector3::new(i as f64, j as f64, k as f64) + cell_offset(&s));
            cell.push([i as u32, j as u32, k as u32]);
        }
    }
}

/// Where a crossed cell's vertex lies within it: the mean of the midpoints of the cell
/// edges whose ends differ (`s`: which corners are inside).
fn cell_offset(s: &[bool; 8]) -> Vector3<f64> {
    const EDGES: [[usize; 2]; 12] = [
        [0, 1],
        [2, 3],
        [4, 5],
        [6, 7],
        [0, 2],
        [1, 3],
        [4, 6],
        [5, 7],
        [0, 4],
        [1, 5],
        [2, 6],
        [3, 7],
    ];
    let mut sum = Vector3::zeros();
    let mut cnt = 0.0;
    for e in EDGES {
        if s[e[0]] != s[e[1]] {
            let (a, b) = (corner(e[0]), corner(e[1]));
            sum += Vector3::new(
                (a[0] + b[0]) as f64 * 0.5,
                (a[1] + b[1]) as f64 * 0.5,
                (a[2] + b[2]) as f64 * 0.5,
            );
            cnt += 1.0;
        }
    }
    sum / cnt
}

/// The quads of the voxel edges whose four cells are now known: edges along z from voxel
/// slice k to k + 1 (cells of slice k), and edges along x and y in voxel slice k (cells of
/// slices k - 1 and k, in `prev` and `cur`), each wound with the inside behind it.
fn slice_quads(g: &Grid, k: usize, cur: &[u32], prev: &[u32], quads: &mut Vec<[u32; 4]>) {
    let n = g.n;
    let on = |i: usize, j: usize, k: usize| g.mask[g.idx(i, j, k)] != 0;
    let cell_at = |ci: usize, cj: usize, ck: usize| {
        let slab = if ck == k { cur } else { prev };
        slab[ci + n[0] * cj]
    };
    for j in 1..n[1] - 1 {
        for i in 1..n[0] - 1 {
            let here = on(i, j, k);
            // Along z: voxel (i, j, k) to (i, j, k + 1); cells (i-1..i, j-1..j, k).
            if here != on(i, j, k + 1) {
                let mut q = [
                    cell_at(i - 1, j - 1, k),
                    cell_at(i, j - 1, k),
                    cell_at(i, j, k),
                    cell_at(i - 1, j, k),
                ];
                if !here {
                    q.reverse();
                }
                quads.push(q);
            }
            if k == 0 {
                continue;
            }
            // Along x: voxel (i, j, k) to (i + 1, j, k); cells (i, j-1..j, k-1..k).
            if here != on(i + 1, j, k) {
                let mut q = [
                    cell_at(i, j - 1, k - 1),
                    cell_at(i, j, k - 1),
                    cell_at(i, j, k),
                    cell_at(i, j - 1, k),
                ];
                if !here {
                    q.reverse();
                }
                quads.push(q);
            }
            // Along y: voxel (i, j, k) to (i, j + 1, k); cells (i-1..i, j, k-1..k).
            if here != on(i, j + 1, k) {
                let mut q = [
                    cell_at(i - 1, j, k - 1),
                    cell_at(i - 1, j, k),
                    cell_at(i, j, k),
                    cell_at(i, j, k - 1),
                ];
                if !here {
                    q.reverse();
                }
                quads.push(q);
            }
        }
    }
}

/// The net in world mm; each quad split into two triangles along its shorter world
/// diagonal, wound outwards (a mirroring transform reverses the winding).
fn world_mesh(
    g: &Grid,
    lin: &Matrix3<f64>,
    v: &LabelVolume,
    pos: &[Vector3<f64>],
    quads: &[[u32; 4]],
) -> Mesh {
    let t = v.affine.fixed_view::<3, 1>(0, 3).into_owned();
    let o = Vector3::new(g.origin[0] as f64, g.origin[1] as f64, g.origin[2] as f64);
    let vertices: Vec<Point3<f64>> = pos
        .iter()
        .map(|p| Point3::from(lin * (p + o) + t))
        .collect();
    let flip = lin.determinant() < 0.0;
    let mut triangles = Vec::with_capacity(quads.len() * 2);
    for q in quads {
        let d02 = (vertices[q[0] as usize] - vertices[q[2] as usize]).norm_squared();
        let d13 = (vertices[q[1] as usize] - vertices[q[3] as usize]).norm_squared();
        let (a, b) = if d02 <= d13 {
            ([q[0], q[1], q[2]], [q[0], q[2], q[3]])
        } else {
            ([q[0], q[1], q[3]], [q[1], q[2], q[3]])
        };
        for mut tri in [a, b] {
            if flip {
                tri.swap(1, 2);
            }
            triangles.push(tri);
        }
    }
    Mesh {
        vertices,
        triangles,
    }
}

/// Taubin smoothing (umbrella operator over the quads' edges), each vertex clamped to its
/// cell.
fn smooth(pos: &mut [Vector3<f64>], cell: &[[u32; 3]], quads: &[[u32; 4]]) {
    let nv = pos.len();
    let mut edges: Vec<(u32, u32)> = Vec::with_capacity(quads.len() * 8);
    for q in quads {
        for e in 0..4 {
            let (a, b) = (q[e], q[(e + 1) % 4]);
            edges.push((a, b));
            edges.push((b, a));
        }
    }
    edges.par_sort_unstable();
    edges.dedup();
    let mut start = vec![0u32; nv + 1];
    for &(a, _) in &edges {
        start[a as usize + 1] += 1;
    }
    for i in 0..nv {
        start[i + 1] += start[i];
    }
    let mut next = pos.to_vec();
    for pass in 0..SMOOTHING_PASSES {
        let factor = if pass % 2 == 0 { LAMBDA } else { MU };
        next.par_iter_mut().enumerate().for_each(|(i, out)| {
            let (s, e) = (start[i] as usize, start[i + 1] as usize);
            if s == e {
                *out = pos[i];
                return;
            }
            let mut mean = Vector3::zeros();
            for &(_, b) in &edges[s..e] {
                mean += pos[b as usize];
            }
            mean /= (e - s) as f64;
            let p = pos[i] + (mean - pos[i]) * factor;
            let c = cell[i];
            *out = Vector3::new(
                p.x.clamp(f64::from(c[0]), f64::from(c[0]) + 1.0),
                p.y.clamp(f64::from(c[1]), f64::from(c[1]) + 1.0),
                p.z.clamp(f64::from(c[2]), f64::from(c[2]) + 1.0),
            );
        });
        pos.copy_from_slice(&next);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::{VolumeFormat, WorldFrame};
    use nalgebra::Matrix4;
    use std::collections::HashMap;

    fn volume(
        dims: [usize; 3],
        affine: Matrix4<f64>,
        f: impl Fn(usize, usize, usize) -> u16,
    ) -> LabelVolume {
        let mut labels = Vec::with_capacity(dims.iter().product());
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    labels.push(f(i, j, k));
                }
            }
        }
        LabelVolume {
            dims,
            affine,
            frame: WorldFrame::Unspecified,
            format: VolumeFormat::Nrrd,
            labels,
            segments: Vec::new(),
            study: None,
        }
    }

    fn closed_oriented(m: &Mesh) -> bool {
        let mut edges: HashMap<(u32, u32), usize> = HashMap::new();
        for t in &m.triangles {
            for e in 0..3 {
                *edges.entry((t[e], t[(e + 1) % 3])).or_default() += 1;
            }
        }
        edges
            .iter()
            .all(|(&(a, b), &n)| n == 1 && edges.get(&(b, a)) == Some(&1))
    }

    fn signed_volume(m: &Mesh) -> f64 {
        m.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| m.vertices[i as usize].coords);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    #[test]
    fn a_ball_is_closed_outward_and_its_size() {
        let v = volume([30, 30, 30], Matrix4::identity(), |i, j, k| {
            let d = [i, j, k].map(|x| x as f64 - 14.5);
            u16::from(d.iter().map(|x| x * x).sum::<f64>() <= 100.0) * 7
        });
        let (m, s) = label_mesh(&v, 7).unwrap();
        assert!(closed_oriented(&m));
        assert_eq!(s.parts, 1);
        let vol = signed_volume(&m);
        let truth = 4.0 / 3.0 * std::f64::consts::PI * 1000.0;
        assert!((vol / truth - 1.0).abs() < 0.04, "{vol} vs {truth}");
        for p in &m.vertices {
            let r = (p.coords - Vector3::repeat(14.5)).norm();
            assert!((r - 10.0).abs() < 0.9, "vertex at radius {r}");
        }
    }

    #[test]
    fn a_mirrored_grid_still_winds_outwards() {
        let mut a = Matrix4::identity();
        a[(0, 0)] = -0.8;
        a[(2, 2)] = 2.0;
        let v = volume([20, 20, 12], a, |i, j, k| {
            u16::from((4..16).contains(&i) && (5..14).contains(&j) && (3..9).contains(&k))
        });
        let (m, _) = label_mesh(&v, 1).unwrap();
        assert!(closed_oriented(&m));
        let vol = signed_volume(&m);
        assert!(vol > 0.0 && vol < 12.0 * 9.0 * 6.0 * 1.6, "{vol}");
    }

    #[test]
    fn voxels_touching_at_edges_and_corners_give_a_manifold() {
        // A checkerboard block: every voxel touches its same-label neighbours only along edges
        // and at corners, the worst case for surface nets.
        let v = volume([12, 12, 12], Matrix4::identity(), |i, j, k| {
            let inner = (2..10).contains(&i) && (2..10).contains(&j) && (2..10).contains(&k);
            u16::from(inner && (i + j + k) % 2 == 0)
        });
        let (m, s) = label_mesh(&v, 1).unwrap();
        assert!(s.filled_voxels > 0);
        assert!(closed_oriented(&m), "not a closed oriented manifold");
        // Two voxels meeting at one corner only.
        let v = volume([8, 8, 8], Matrix4::identity(), |i, j, k| {
            let a = (1..4).contains(&i) && (1..4).contains(&j) && (1..4).contains(&k);
            let b = (4..7).contains(&i) && (4..7).contains(&j) && (4..7).contains(&k);
            u16::from(a || b)
        });
        let (m, s) = label_mesh(&v, 1).unwrap();
        assert_eq!(s.parts, 1, "26-connected");
        assert!(closed_oriented(&m));
    }

    #[test]
    fn bad_labels_are_named() {
        let v = volume([20, 20, 20], Matrix4::identity(), |i, j, k| {
            match (i, j, k) {
                (5, 5, 5) | (5, 6, 5) => 2,
                _ if (8..12).contains(&i) && (8..12).contains(&j) && (8..12).contains(&k) => 3,
                _ if (14..18).contains(&i) && (14..18).contains(&j) && (2..6).contains(&k) => 3,
                _ if k == 0 || k == 19 || i == 0 || j == 0 => 4,
                _ => 0,
            }
        });
        assert_eq!(
            label_mesh(&v, 1).unwrap_err(),
            LabelFault::Empty { label: 1 }
        );
        let e = label_mesh(&v, 2).unwrap_err();
        assert_eq!(e.code(), "noise_label");
        assert!(
            e.to_string().contains("label 2") && e.to_string().contains("2 voxels"),
            "{e}"
        );
        let e = label_mesh(&v, 3).unwrap_err();
        assert!(
            matches!(
                e,
                LabelFault::Split {
                    largest: 64,
                    second: 64,
                    parts: 2,
                    ..
                }
            ),
            "{e:?}"
        );
        let e = label_mesh(&v, 4).unwrap_err();
        assert_eq!(e.code(), "label_at_edge", "{e}");
    }

    #[test]
    fn specks_are_dropped_and_a_label_at_the_border_is_capped() {
        // A slab reaching the bottom of the volume (a shaft cut by the scan's field of view)
        // and a speck of the same label.
        let v = volume([16, 16, 20], Matrix4::identity(), |i, j, k| {
            let shaft = (4..12).contains(&i) && (4..12).contains(&j) && k < 14;
            u16::from(shaft || (i, j, k) == (1, 1, 18))
        });
        let (m, s) = label_mesh(&v, 1).unwrap();
        assert_eq!(
            (s.parts, s.kept_voxels, s.voxels),
            (2, 8 * 8 * 14, 8 * 8 * 14 + 1)
        );
        assert!(s.edge_share > 0.0 && s.edge_share < MAX_EDGE_SHARE);
        assert!(closed_oriented(&m));
        let zmin = m.vertices.iter().map(|p| p.z).fold(f64::INFINITY, f64::min);
        // The cap lies about half a voxel below the first slice, inside the last cell.
        assert!((-0.7..-0.3).contains(&zmin), "cap at {zmin}");
    }
}
