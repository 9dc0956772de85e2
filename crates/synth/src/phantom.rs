//! A procedural proximal humerus: a signed distance function built from smooth unions of
//! simple shapes, polygonised by surface nets on a regular grid.
//!
//! Coordinates are the bone frame (see [`crate::Anatomy`]): millimetres, `z` along the shaft
//! pointing to the head, `x` lateral, origin on the shaft axis level with the head centre.

use crate::meshops;
use crate::Anatomy;
use boneset_engine::Mesh;
use nalgebra::{Point3, Vector3};
use rand::Rng;

/// The shape parameters of a phantom. [`PhantomParams::random`] varies them a little per seed.
#[derive(Debug, Clone, PartialEq)]
pub struct PhantomParams {
    /// Overall scale of head and tuberosities (1 = average adult).
    pub scale: f64,
    /// Radius of the head sphere, mm.
    pub head_radius: f64,
    /// Neck-shaft angle, degrees (about 135).
    pub neck_shaft_angle_deg: f64,
    /// Retroversion of the head axis, degrees (about 20-30).
    pub retroversion_deg: f64,
    /// Medial offset of the head centre from the shaft axis, mm.
    pub head_offset: f64,
    /// Shaft radius, mm.
    pub shaft_radius: f64,
    /// Shaft length below the head centre level, mm (the distal end is closed and rounded).
    pub shaft_length: f64,
    /// Angle of the bicipital groove from lateral toward anterior, degrees.
    pub groove_angle_deg: f64,
    /// A right humerus (left ones are mirrored).
    pub right: bool,
    /// Grid spacing of the polygonisation, mm (edges come out about this long).
    pub grid: f64,
}

impl Default for PhantomParams {
    fn default() -> Self {
        PhantomParams {
            scale: 1.0,
            head_radius: 23.0,
            neck_shaft_angle_deg: 135.0,
            retroversion_deg: 25.0,
            head_offset: 6.0,
            shaft_radius: 11.5,
            shaft_length: 110.0,
            groove_angle_deg: 42.0,
            right: true,
            grid: 1.05,
        }
    }
}

impl PhantomParams {
    /// Parameters drawn around the defaults, so that phantoms of different seeds differ a
    /// little in size and proportions.
    pub fn random<R: Rng>(rng: &mut R) -> Self {
        let scale = rng.random_range(0.92..1.08);
        PhantomParams {
            scale,
            head_radius: scale * rng.random_range(21.5..24.5),
            neck_shaft_angle_deg: rng.random_range(130.0..140.0),
            retroversion_deg: rng.random_range(15.0..35.0),
            head_offset: scale * rng.random_range(4.5..7.5),
            shaft_radius: rng.random_range(10.8..12.3),
            shaft_length: rng.random_range(100.0..125.0),
            groove_angle_deg: rng.random_range(36.0..48.0),
            right: rng.random_bool(0.5),
            grid: 1.05,
        }
    }
}

/// A generated phantom: its closed outward-oriented surface and its anatomy.
#[derive(Debug, Clone)]
pub struct Phantom {
    /// The surface, in the bone frame.
    pub mesh: Mesh,
    /// Where head, groove and tuberosities are.
    pub anatomy: Anatomy,
    /// The parameters it was made from.
    pub params: PhantomParams,
}

fn smin(a: f64, b: f64, k: f64) -> f64 {
    let h = (k - (a - b).abs()).max(0.0) / k;
    a.min(b) - h * h * k * 0.25
}

fn smax(a: f64, b: f64, k: f64) -> f64 {
    -smin(-a, -b, k)
}

fn capsule(q: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>, r: f64) -> f64 {
    let ab = b - a;
    let t = ((q - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
    (q - (a + ab * t)).norm() - r
}

/// A cylinder along `axis` through `c`, axial offsets [lo, hi], radius `r`, edges rounded by `rr`.
fn rounded_cylinder(
    q: &Point3<f64>,
    c: &Point3<f64>,
    axis: &Vector3<f64>,
    lo: f64,
    hi: f64,
    r: f64,
    rr: f64,
) -> f64 {
    let v = q - c;
    let t = v.dot(axis);
    let rho = (v - axis * t).norm();
    let dx = rho - (r - rr);
    let dy = (t - 0.5 * (lo + hi)).abs() - (0.5 * (hi - lo) - rr);
    Vector3::new(dx.max(0.0), dy.max(0.0), 0.0).norm() + dx.max(dy).min(0.0) - rr
}

fn ellipsoid(q: &Point3<f64>, c: &Point3<f64>, r: &Vector3<f64>) -> f64 {
    // Quilez' bound: exact on the surface, close to a distance near it.
    let d = q - c;
    let k0 = Vector3::new(d.x / r.x, d.y / r.y, d.z / r.z).norm();
    let k1 = Vector3::new(d.x / (r.x * r.x), d.y / (r.y * r.y), d.z / (r.z * r.z)).norm();
    if k1 < 1e-12 {
        return -r.min();
    }
    k0 * (k0 - 1.0) / k1
}

/// The signed distance function of a right-side phantom (negative inside).
struct Sdf {
    head_c: Point3<f64>,
    head_r: f64,
    head_axis: Vector3<f64>,
    rim: f64,
    /// The neck: a rounded cylinder along the head axis under the cap, offsets [lo, hi].
    neck_lo: f64,
    neck_hi: f64,
    neck_r: f64,
    meta_c: Point3<f64>,
    meta_r: Vector3<f64>,
    shaft_a: Point3<f64>,
    shaft_b: Point3<f64>,
    shaft_r: f64,
    gt_c: Point3<f64>,
    gt_r: Vector3<f64>,
    lt_c: Point3<f64>,
    lt_r: Vector3<f64>,
    groove_a: Point3<f64>,
    groove_b: Point3<f64>,
    groove_r: f64,
    s: f64,
}

impl Sdf {
    fn new(p: &PhantomParams) -> Sdf {
        let s = p.scale;
        let beta = (180.0 - p.neck_shaft_angle_deg).to_radians();
        let ret = p.retroversion_deg.to_radians();
        // Medial is -x, posterior is -y for a right humerus in this frame.
        let (sb, cb) = (libm::sin(beta), libm::cos(beta));
        let head_axis = Vector3::new(-sb * libm::cos(ret), -sb * libm::sin(ret), cb);
        let head_c = Point3::new(-p.head_offset, -0.3 * p.head_offset, 0.0);
        let r = p.head_radius;
        let rim = 0.2 * r;
        let g = p.groove_angle_deg.to_radians();
        let rho = 16.5 * s;
        Sdf {
            head_c,
            head_r: r,
            head_axis,
            rim,
            neck_lo: rim - 0.45 * r,
            neck_hi: rim,
            neck_r: 0.9 * r,
            meta_c: Point3::new(1.0 * s, 0.0, -8.0 * s),
            meta_r: Vector3::new(18.0, 17.0, 28.0) * s,
            shaft_a: Point3::new(0.0, 0.0, -p.shaft_length + p.shaft_radius),
            shaft_b: Point3::new(0.0, 0.0, -10.0 * s),
            shaft_r: p.shaft_radius,
            gt_c: Point3::new(15.0 * s, -3.0 * s, -3.0 * s),
            gt_r: Vector3::new(8.0, 12.0, 15.0) * s,
            lt_c: Point3::new(2.0 * s, 14.0 * s, -9.0 * s),
            lt_r: Vector3::new(6.0, 6.0, 10.0) * s,
            groove_a: Point3::new(rho * libm::cos(g), rho * libm::sin(g), -45.0 * s),
            groove_b: Point3::new(rho * libm::cos(g), rho * libm::sin(g), 30.0 * s),
            groove_r: 3.0 * s,
            s,
        }
    }

    fn eval(&self, q: &Point3<f64>) -> f64 {
        let s = self.s;
        let sphere = (q - self.head_c).norm() - self.head_r;
        let below_rim = self.rim - (q - self.head_c).dot(&self.head_axis);
        let cap = smax(sphere, below_rim, 3.0 * s);
        let neck = rounded_cylinder(
            q,
            &self.head_c,
            &self.head_axis,
            self.neck_lo,
            self.neck_hi,
            self.neck_r,
            4.0 * s,
        );
        let meta = ellipsoid(q, &self.meta_c, &self.meta_r);
        let shaft = capsule(q, &self.shaft_a, &self.shaft_b, self.shaft_r);
        let gt = ellipsoid(q, &self.gt_c, &self.gt_r);
        let lt = ellipsoid(q, &self.lt_c, &self.lt_r);
        let mut body = smin(meta, shaft, 10.0 * s);
        body = smin(body, neck, 5.0 * s);
        body = smin(body, gt, 5.0 * s);
        body = smin(body, lt, 4.0 * s);
        body = smin(body, cap, 4.0 * s);
        let groove = capsule(q, &self.groove_a, &self.groove_b, self.groove_r);
        smax(body, -groove, 3.0 * s)
    }

    /// Value and forward-difference gradient.
    fn value_gradient(&self, q: &Point3<f64>) -> (f64, Vector3<f64>) {
        let h = 1e-4;
        let f0 = self.eval(q);
        let d = |v: Vector3<f64>| (self.eval(&(q + v)) - f0) / h;
        (
            f0,
            Vector3::new(
                d(Vector3::new(h, 0.0, 0.0)),
                d(Vector3::new(0.0, h, 0.0)),
                d(Vector3::new(0.0, 0.0, h)),
            ),
        )
    }
}

/// Builds the phantom of the given parameters.
pub fn phantom(params: &PhantomParams) -> Phantom {
    let sdf = Sdf::new(params);
    let s = params.scale;
    let lo = Point3::new(-36.0 * s, -34.0 * s, -params.shaft_length - 3.0);
    let hi = Point3::new(30.0 * s, 30.0 * s, params.head_radius + 6.0);
    let mut mesh = surface_nets(
        &|q| sdf.eval(q),
        &|q| sdf.value_gradient(q),
        lo,
        hi,
        params.grid,
    );
    let mut anatomy = Anatomy {
        head_centre: sdf.head_c,
        head_radius: sdf.head_r,
        head_axis: sdf.head_axis,
        rim_offset: sdf.rim,
        groove_angle: params.groove_angle_deg.to_radians(),
        // From the anterolateral groove the greater tuberosity extends posteriorly (-y).
        gt_direction: -1.0,
    };
    if !params.right {
        for v in &mut mesh.vertices {
            v.y = -v.y;
        }
        for t in &mut mesh.triangles {
            t.swap(1, 2);
        }
        anatomy.head_centre.y = -anatomy.head_centre.y;
        anatomy.head_axis.y = -anatomy.head_axis.y;
        anatomy.groove_angle = -anatomy.groove_angle;
        anatomy.gt_direction = 1.0;
    }
    Phantom {
        mesh,
        anatomy,
        params: params.clone(),
    }
}

/// A function returning its value and gradient at a point.
pub(crate) type ValueGradient<'a> = dyn Fn(&Point3<f64>) -> (f64, Vector3<f64>) + 'a;

/// Surface nets (one vertex per sign-changing cell, one quad per sign-changing grid edge) of
/// `f < 0` on the box [lo, hi]. Quads are oriented outward (toward `f > 0`) and split along
/// their shorter diagonal; vertices are projected onto the zero level by Newton steps.
fn surface_nets(
    f: &dyn Fn(&Point3<f64>) -> f64,
    grad: &ValueGradient<'_>,
    lo: Point3<f64>,
    hi: Point3<f64>,
    h: f64,
) -> Mesh {
    let n = [0, 1, 2].map(|k| ((hi[k] - lo[k]) / h).ceil() as usize + 1);
    let idx = |i: usize, j: usize, k: usize| i + n[0] * (j + n[1] * k);
    let pos = |i: usize, j: usize, k: usize| {
        Point3::new(
            lo.x + i as f64 * h,
            lo.y + j as f64 * h,
            lo.z + k as f64 * h,
        )
    };
    // Narrow band: evaluate blocks of B³ points only where the surface may pass (the SDF is
    // about 1-Lipschitz; 1.5 for safety), elsewhere copy the block centre's value.
    const B: usize = 4;
    let mut val = vec![0.0f64; n[0] * n[1] * n[2]];
    let reach = 1.5 * (0.5 * (B as f64) * h * 3f64.sqrt() + h);
    for bk in (0..n[2]).step_by(B) {
        for bj in (0..n[1]).step_by(B) {
            for bi in (0..n[0]).step_by(B) {
                let c = Point3::new(
                    lo.x + (bi as f64 + 0.5 * (B - 1) as f64) * h,
                    lo.y + (bj as f64 + 0.5 * (B - 1) as f64) * h,
                    lo.z + (bk as f64 + 0.5 * (B - 1) as f64) * h,
                );
                let fc = f(&c);
                let far = fc.abs() > reach;
                for k in bk..(bk + B).min(n[2]) {
                    for j in bj..(bj + B).min(n[1]) {
                        for i in bi..(bi + B).min(n[0]) {
                            val[idx(i, j, k)] = if far { fc } else { f(&pos(i, j, k)) };
                        }
                    }
                }
            }
        }
    }
    surface_nets_grid(&mut val, n, lo, h, Some(grad))
}

/// Surface nets of `val < 0` on the grid of `n` points from `lo` at spacing `h` (`val` indexed
/// `i + n[0] * (j + n[1] * k)`; ambiguous faces are resolved in place). Vertices are the mean
/// of their cell's edge crossings, then, with `project`, moved onto its zero level by two
/// Newton steps of at most h/2. Quads lie only between interior cells, so a surface that keeps
/// one grid point away from the box is closed.
pub(crate) fn surface_nets_grid(
    val: &mut [f64],
    n: [usize; 3],
    lo: Point3<f64>,
    h: f64,
    project: Option<&ValueGradient<'_>>,
) -> Mesh {
    resolve_ambiguous_faces(val, n);
    let val: &[f64] = val;
    let (cell_vertex, vertices) = cell_vertices(val, n, lo, h, project);
    let triangles = dual_quads(val, n, &cell_vertex, &vertices);
    let mesh = Mesh {
        vertices,
        triangles,
    };
    // Drop vertices no quad used (cells touching the surface only at a corner).
    let (m, _) = meshops::submesh(&mesh.vertices, &mesh.triangles);
    m
}

/// The corners of a grid cell, offsets from its lowest one.
const CELL_CORNERS: [[usize; 3]; 8] = [
    [0, 0, 0],
    [1, 0, 0],
    [0, 1, 0],
    [1, 1, 0],
    [0, 0, 1],
    [1, 0, 1],
    [0, 1, 1],
    [1, 1, 1],
];

/// The edges of a grid cell, as pairs of [`CELL_CORNERS`].
const CELL_EDGES: [[usize; 2]; 12] = [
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

/// One vertex per cell whose corners change sign, the mean of its edge crossings (moved onto
/// the level with `project`): per grid point the vertex of the cell it is the lowest corner
/// of (`u32::MAX`: none), and the vertices.
fn cell_vertices(
    val: &[f64],
    n: [usize; 3],
    lo: Point3<f64>,
    h: f64,
    project: Option<&ValueGradient<'_>>,
) -> (Vec<u32>, Vec<Point3<f64>>) {
    let idx = |i: usize, j: usize, k: usize| i + n[0] * (j + n[1] * k);
    let pos = |i: usize, j: usize, k: usize| {
        Point3::new(
            lo.x + i as f64 * h,
            lo.y + j as f64 * h,
            lo.z + k as f64 * h,
        )
    };
    let inside = |v: f64| v < 0.0;
    let mut cell_vertex = vec![u32::MAX; n[0] * n[1] * n[2]];
    let mut vertices = Vec::new();
    for k in 0..n[2] - 1 {
        for j in 0..n[1] - 1 {
            for i in 0..n[0] - 1 {
                let c = CELL_CORNERS.map(|o| val[idx(i + o[0], j + o[1], k + o[2])]);
                let ins = c.iter().filter(|&&v| inside(v)).count();
                if ins == 0 || ins == 8 {
                    continue;
                }
                let mut sum = Vector3::zeros();
                let mut cnt = 0.0;
                for e in CELL_EDGES {
                    let (a, b) = (c[e[0]], c[e[1]]);
                    if inside(a) != inside(b) {
                        let t = a / (a - b);
                        let corner = |q: usize| {
                            let o = CELL_CORNERS[q];
                            pos(i + o[0], j + o[1], k + o[2])
                        };
                        let (pa, pb) = (corner(e[0]), corner(e[1]));
                        sum += pa.coords + (pb - pa) * t;
                        cnt += 1.0;
                    }
                }
                let mut p = Point3::from(sum / cnt);
                if let Some(grad) = project {
                    p = onto_level(p, grad, h);
                }
                cell_vertex[idx(i, j, k)] = vertices.len() as u32;
                vertices.push(p);
            }
        }
    }
    (cell_vertex, vertices)
}

/// `p` moved toward the zero level of `grad`'s value by two Newton steps of at most h/2, so a
/// vertex stays within its cell's reach.
fn onto_level(mut p: Point3<f64>, grad: &ValueGradient<'_>, h: f64) -> Point3<f64> {
    for _ in 0..2 {
        let (fp, g) = grad(&p);
        let g2 = g.norm_squared();
        if g2 < 1e-12 {
            break;
        }
        let mut step = g * (fp / g2);
        let l = step.norm();
        if l > 0.5 * h {
            step *= 0.5 * h / l;
        }
        p -= step;
    }
    p
}

/// Two triangles per sign-changing grid edge between interior points: the quad of the four
/// cells around it, counter-clockwise seen from outside, split along its shorter diagonal.
fn dual_quads(
    val: &[f64],
    n: [usize; 3],
    cell_vertex: &[u32],
    vertices: &[Point3<f64>],
) -> Vec<[u32; 3]> {
    let idx = |i: usize, j: usize, k: usize| i + n[0] * (j + n[1] * k);
    let inside = |v: f64| v < 0.0;
    let mut triangles = Vec::new();
    for k in 1..n[2] - 1 {
        for j in 1..n[1] - 1 {
            for i in 1..n[0] - 1 {
                let here = val[idx(i, j, k)];
                for a in 0..3 {
                    let mut o = [i, j, k];
                    o[a] += 1;
                    let there = val[idx(o[0], o[1], o[2])];
                    if inside(here) == inside(there) {
                        continue;
                    }
                    let (b, c) = ((a + 1) % 3, (a + 2) % 3);
                    let cell = |db: usize, dc: usize| {
                        let mut q = [i, j, k];
                        q[b] -= db;
                        q[c] -= dc;
                        cell_vertex[idx(q[0], q[1], q[2])]
                    };
                    // Counter-clockwise around +a: (b-1,c-1), (b,c-1), (b,c), (b-1,c).
                    let mut quad = [cell(1, 1), cell(0, 1), cell(0, 0), cell(1, 0)];
                    if !inside(here) {
                        quad.reverse();
                    }
                    let d02 =
                        (vertices[quad[0] as usize] - vertices[quad[2] as usize]).norm_squared();
                    let d13 =
                        (vertices[quad[1] as usize] - vertices[quad[3] as usize]).norm_squared();
                    if d02 <= d13 {
                        triangles.push([quad[0], quad[1], quad[2]]);
                        triangles.push([quad[0], quad[2], quad[3]]);
                    } else {
                        triangles.push([quad[0], quad[1], quad[3]]);
                        triangles.push([quad[1], quad[2], quad[3]]);
                    }
                }
            }
        }
    }
    triangles
}

/// A grid face whose corners alternate in sign would give its dual edge four quads (a
/// non-manifold edge). Flip the corner nearest the level on every such face, a sub-grid change
/// of the surface, until none is left.
fn resolve_ambiguous_faces(val: &mut [f64], n: [usize; 3]) {
    let idx = |i: usize, j: usize, k: usize| i + n[0] * (j + n[1] * k);
    for _ in 0..10 {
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
                                .min_by(|&&x, &&y| val[x].abs().total_cmp(&val[y].abs()))
                                .unwrap();
                            val[m] = if val[m] < 0.0 { 1e-9 } else { -1e-9 };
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
