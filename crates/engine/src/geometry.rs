//! Geometry shared by every stage: rigid transforms (with the result document's 4x4 rows and
//! the rotation angle), Horn's absolute orientation and its RMSE, principal axes and
//! oriented bounding boxes, (weighted) sphere fits, triangle and vertex normals, and a point
//! index for nearest-neighbour and radius queries.

use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};

/// A rigid transform (rotation then translation).
pub type Rigid = Isometry3<f64>;

/// A rigid transform as the result document's row-major 4x4 matrix.
pub fn to_rows(t: &Rigid) -> [[f64; 4]; 4] {
    let m = t.to_homogeneous();
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

/// A row-major 4x4 matrix as a rigid transform; the rotation part is re-orthonormalised.
pub fn from_rows(rows: &[[f64; 4]; 4]) -> Rigid {
    let m = Matrix4::from_fn(|r, c| rows[r][c]);
    let rot = Matrix3::from_fn(|r, c| m[(r, c)]);
    let rot = Rotation3::from_matrix(&rot);
    Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// Rotation angle of a transform, degrees.
pub fn rotation_deg(t: &Rigid) -> f64 {
    t.rotation.angle().to_degrees()
}

/// Horn's closed-form absolute orientation (unit quaternions, 1987): the rigid transform that
/// maps `src` onto `dst` in the (weighted) least-squares sense. No iterations, always a proper
/// rotation (det = +1). Returns the identity for fewer than one point.
pub fn horn(src: &[Point3<f64>], dst: &[Point3<f64>], weights: Option<&[f64]>) -> Rigid {
    let n = src.len().min(dst.len());
    if n == 0 {
        return Rigid::identity();
    }
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let mut wsum = 0.0;
    let mut cs = Vector3::zeros();
    let mut cd = Vector3::zeros();
    for i in 0..n {
        let wi = w(i);
        wsum += wi;
        cs += src[i].coords * wi;
        cd += dst[i].coords * wi;
    }
    if wsum <= 0.0 {
        return Rigid::identity();
    }
    cs /= wsum;
    cd /= wsum;
    let mut s = Matrix3::zeros();
    for i in 0..n {
        s += (src[i].coords - cs) * (dst[i].coords - cd).transpose() * w(i);
    }
    let nmat = horn_matrix(&s);
    let eig = nmat.symmetric_eigen();
    let mut best = 0;
    for k in 1..4 {
        if eig.eigenvalues[k] > eig.eigenvalues[best] {
            best = k;
        }
    }
    let q = eig.eigenvectors.column(best);
    let quat = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
    let t = cd - quat * cs;
    Isometry3::from_parts(Translation3::from(t), quat)
}

/// The RMSE that [`horn`] followed by [`rmse`] gives for `src` onto `dst` (unweighted),
/// without the transform: RMSE² = (Σ|s - s̄|² + Σ|d - d̄|² - 2 λ_max) / n, with λ_max the largest
/// eigenvalue of Horn's 4x4 matrix, found by Newton's method on its characteristic polynomial
/// from an upper bound (Theobald's QCP, Acta Cryst. A 2005). The matching stage ranks every
/// interval by this and computes the rotation only for the few it keeps; a full symmetric
/// eigen-decomposition per interval was a fifth of a 5-fragment search.
pub fn aligned_rmse(src: &[Point3<f64>], dst: &[Point3<f64>]) -> f64 {
    let n = src.len().min(dst.len());
    if n == 0 {
        return 0.0;
    }
    let inv = 1.0 / n as f64;
    let cs = src[..n].iter().fold(Vector3::zeros(), |a, p| a + p.coords) * inv;
    let cd = dst[..n].iter().fold(Vector3::zeros(), |a, p| a + p.coords) * inv;
    let mut m = Matrix3::zeros();
    let (mut gs, mut gd) = (0.0, 0.0);
    for i in 0..n {
        let a = src[i].coords - cs;
        let b = dst[i].coords - cd;
        gs += a.norm_squared();
        gd += b.norm_squared();
        m += a * b.transpose();
    }
    let nmat = horn_matrix(&m);
    // P(λ) = λ⁴ + c2 λ² + c1 λ + c0 (Horn's matrix is traceless).
    let c2 = -2.0 * m.norm_squared();
    let c1 = -8.0 * m.determinant();
    let c0 = det4(&nmat);
    // λ_max <= (gs + gd) / 2; Newton from there descends monotonically onto the largest root.
    let mut lambda = (gs + gd) / 2.0;
    let mut converged = false;
    for _ in 0..60 {
        let l2 = lambda * lambda;
        let p = (l2 + c2) * l2 + c1 * lambda + c0;
        let dp = (4.0 * l2 + 2.0 * c2) * lambda + c1;
        if dp.abs() < f64::MIN_POSITIVE {
            break;
        }
        let next = lambda - p / dp;
        if (next - lambda).abs() <= 1e-13 * lambda.abs().max(1e-300) {
            lambda = next;
            converged = true;
            break;
        }
        lambda = next;
    }
    if !converged || !lambda.is_finite() {
        // A (near) double root: Newton crawls. The eigen-decomposition is exact there.
        let eig = nmat.symmetric_eigen();
        lambda = eig.eigenvalues.max();
    }
    ((gs + gd - 2.0 * lambda).max(0.0) * inv).sqrt()
}

/// Horn's symmetric 4x4 matrix of the cross-covariance `s` (Σ (src - s̄)(dst - d̄)ᵀ): its
/// eigenvector of the largest eigenvalue is the best rotation's quaternion.
fn horn_matrix(s: &Matrix3<f64>) -> Matrix4<f64> {
    let (sxx, sxy, sxz) = (s[(0, 0)], s[(0, 1)], s[(0, 2)]);
    let (syx, syy, syz) = (s[(1, 0)], s[(1, 1)], s[(1, 2)]);
    let (szx, szy, szz) = (s[(2, 0)], s[(2, 1)], s[(2, 2)]);
    Matrix4::new(
        sxx + syy + szz,
        syz - szy,
        szx - sxz,
        sxy - syx,
        syz - szy,
        sxx - syy - szz,
        sxy + syx,
        szx + sxz,
        szx - sxz,
        sxy + syx,
        -sxx + syy - szz,
        syz + szy,
        sxy - syx,
        szx + sxz,
        syz + szy,
        -sxx - syy + szz,
    )
}

/// Determinant of a 4x4 matrix by cofactors of its first two rows.
fn det4(a: &Matrix4<f64>) -> f64 {
    let s0 = a[(0, 0)] * a[(1, 1)] - a[(1, 0)] * a[(0, 1)];
    let s1 = a[(0, 0)] * a[(1, 2)] - a[(1, 0)] * a[(0, 2)];
    let s2 = a[(0, 0)] * a[(1, 3)] - a[(1, 0)] * a[(0, 3)];
    let s3 = a[(0, 1)] * a[(1, 2)] - a[(1, 1)] * a[(0, 2)];
    let s4 = a[(0, 1)] * a[(1, 3)] - a[(1, 1)] * a[(0, 3)];
    let s5 = a[(0, 2)] * a[(1, 3)] - a[(1, 2)] * a[(0, 3)];
    let c5 = a[(2, 2)] * a[(3, 3)] - a[(3, 2)] * a[(2, 3)];
    let c4 = a[(2, 1)] * a[(3, 3)] - a[(3, 1)] * a[(2, 3)];
    let c3 = a[(2, 1)] * a[(3, 2)] - a[(3, 1)] * a[(2, 2)];
    let c2 = a[(2, 0)] * a[(3, 3)] - a[(3, 0)] * a[(2, 3)];
    let c1 = a[(2, 0)] * a[(3, 2)] - a[(3, 0)] * a[(2, 2)];
    let c0 = a[(2, 0)] * a[(3, 1)] - a[(3, 0)] * a[(2, 1)];
    s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
}

/// Root mean square distance between corresponding points after applying `t` to `src`.
pub fn rmse(t: &Rigid, src: &[Point3<f64>], dst: &[Point3<f64>]) -> f64 {
    let n = src.len().min(dst.len());
    if n == 0 {
        return 0.0;
    }
    let s: f64 = (0..n).map(|i| (t * src[i] - dst[i]).norm_squared()).sum();
    (s / n as f64).sqrt()
}

/// Principal axes of a point set: its centroid and the unit eigenvectors of its covariance,
/// by decreasing variance (an empty set: the origin and the axes of a zero covariance).
pub fn principal_axes(points: &[Point3<f64>]) -> (Point3<f64>, [Vector3<f64>; 3]) {
    let n = points.len().max(1) as f64;
    let c = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p.coords - c;
        cov += d * d.transpose();
    }
    let eig = (cov / n).symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let axes = order.map(|k| eig.eigenvectors.column(k).into_owned());
    (Point3::from(c), axes)
}

/// An oriented bounding box from the principal axes of a point set.
#[derive(Debug, Clone)]
pub struct Obb {
    /// Box centre.
    pub center: Point3<f64>,
    /// Unit axes, longest first.
    pub axes: [Vector3<f64>; 3],
    /// Full side lengths along `axes`, longest first.
    pub sides: [f64; 3],
}

impl Obb {
    /// Principal-axes OBB of `points` (an empty set gives a zero box).
    pub fn of(points: &[Point3<f64>]) -> Obb {
        let (c, axes) = principal_axes(points);
        let c = c.coords;
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            let d = p.coords - c;
            for k in 0..3 {
                let v = d.dot(&axes[k]);
                lo[k] = lo[k].min(v);
                hi[k] = hi[k].max(v);
            }
        }
        let sides = [0, 1, 2].map(|k| {
            if points.is_empty() {
                0.0
            } else {
                hi[k] - lo[k]
            }
        });
        let mid = [0, 1, 2].map(|k| {
            if points.is_empty() {
                0.0
            } else {
                (hi[k] + lo[k]) / 2.0
            }
        });
        let center = Point3::from(c + axes[0] * mid[0] + axes[1] * mid[1] + axes[2] * mid[2]);
        Obb {
            center,
            axes,
            sides,
        }
    }

    /// The paper's fragment area (section 3.2): product of the two longest sides, mm².
    pub fn area(&self) -> f64 {
        self.sides[0] * self.sides[1]
    }

    /// Elongation: longest side over the second longest.
    pub fn elongation(&self) -> f64 {
        self.sides[0] / self.sides[1].max(1e-9)
    }
}

/// A least-squares sphere: centre, radius and RMS residual (mm).
#[derive(Debug, Clone, Copy)]
pub struct Sphere {
    /// Centre.
    pub center: Point3<f64>,
    /// Radius.
    pub radius: f64,
    /// RMS of |p - c| - r.
    pub rms: f64,
}

/// Algebraic least-squares sphere fit (|p|² = 2c·p + k). `None` for degenerate input.
pub fn fit_sphere(points: &[Point3<f64>]) -> Option<Sphere> {
    fit_sphere_weighted(points, None)
}

/// [`fit_sphere`] with a weight per point (area-weighted surface samples, say; `None`: every
/// point weighs 1, bit for bit the unweighted fit). `None` for degenerate input, weights
/// that do not sum to a positive number, or a weight count other than the point count.
pub fn fit_sphere_weighted(points: &[Point3<f64>], weights: Option<&[f64]>) -> Option<Sphere> {
    if points.len() < 4 || weights.is_some_and(|w| w.len() != points.len()) {
        return None;
    }
    let w = |i: usize| weights.map_or(1.0, |w| w[i]);
    let wsum: f64 = (0..points.len()).map(w).sum();
    if wsum.is_nan() || wsum <= 0.0 {
        return None;
    }
    // Centre the data first: the normal equations are badly conditioned far from the origin.
    let m = points
        .iter()
        .enumerate()
        .fold(Vector3::zeros(), |a, (i, p)| a + p.coords * w(i))
        / wsum;
    let mut ata = Matrix4::zeros();
    let mut atb = nalgebra::Vector4::zeros();
    for (i, p) in points.iter().enumerate() {
        let d = p.coords - m;
        let row = nalgebra::Vector4::new(2.0 * d.x, 2.0 * d.y, 2.0 * d.z, 1.0);
        ata += row * row.transpose() * w(i);
        atb += row * (d.norm_squared() * w(i));
    }
    let x = ata.lu().solve(&atb)?;
    let c = Vector3::new(x[0], x[1], x[2]);
    let r2 = x[3] + c.norm_squared();
    if !(r2.is_finite() && r2 > 0.0) {
        return None;
    }
    let r = r2.sqrt();
    let rms = (points
        .iter()
        .enumerate()
        .map(|(i, p)| w(i) * ((p.coords - m - c).norm() - r).powi(2))
        .sum::<f64>()
        / wsum)
        .sqrt();
    Some(Sphere {
        center: Point3::from(c + m),
        radius: r,
        rms,
    })
}

/// Area-weighted unit vertex normals of a triangle mesh (zero for a vertex without a
/// triangle of non-zero area, or whose sum overflows).
pub fn vertex_normals(vertices: &[Point3<f64>], triangles: &[[u32; 3]]) -> Vec<Vector3<f64>> {
    let mut n = vec![Vector3::zeros(); vertices.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| vertices[i as usize]);
        // The cross product's length is twice the triangle's area: the weight comes free.
        let f = (b - a).cross(&(c - a));
        for &i in t {
            n[i as usize] += f;
        }
    }
    for v in &mut n {
        let l = v.norm();
        *v = if l > 0.0 && l.is_finite() {
            *v / l
        } else {
            Vector3::zeros()
        };
    }
    n
}

/// Unit normal of triangle `t` (zero for a degenerate triangle) and its area.
pub fn triangle_normal(vertices: &[Point3<f64>], t: &[u32; 3]) -> (Vector3<f64>, f64) {
    let [a, b, c] = t.map(|i| vertices[i as usize]);
    let n = (b - a).cross(&(c - a));
    let len = n.norm();
    if len > 0.0 {
        (n / len, len / 2.0)
    } else {
        (Vector3::zeros(), 0.0)
    }
}

/// A static nearest-neighbour index over points: a uniform grid for queries bounded by a
/// radius of a few cells (the contact and refinement queries, which look only a few mm
/// around a point and mostly find nothing), and a k-d tree from the `kiddo` crate, built on
/// the first query the grid cannot answer (an unbounded nearest neighbour far away).
pub struct PointIndex {
    points: Vec<[f64; 3]>,
    grid: Grid,
    tree: std::sync::OnceLock<Option<KdTree>>,
}

/// Cells the grid may have per indexed point: few enough that building it stays linear and
/// small, enough that an occupied cell holds a handful of points.
const GRID_CELLS_PER_POINT: usize = 2;
/// A bounded query that would visit more cells than this goes to the k-d tree instead.
const GRID_MAX_VISIT: usize = 125;

/// The grid's cell grows by this factor until the cell budget holds.
const GRID_CELL_GROWTH: f64 = 1.25;

/// The k-d tree behind the grid (32 points a leaf, kiddo's default bucket).
type KdTree = ImmutableKdTree<f64, u32, 3, 32>;

/// Points bucketed by cube cells (counting sort: each cell's points are contiguous).
struct Grid {
    lo: [f64; 3],
    inv_cell: f64,
    dims: [usize; 3],
    /// Start of each cell's points in `pts`; one entry more than there are cells.
    starts: Vec<u32>,
    pts: Vec<[f64; 3]>,
    ids: Vec<u32>,
}

impl Grid {
    fn new(points: &[[f64; 3]]) -> Grid {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        if points.is_empty() {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        let ext = [0, 1, 2].map(|k| (hi[k] - lo[k]).max(0.0));
        let budget = (GRID_CELLS_PER_POINT * points.len()).max(1);
        let count = |c: f64| -> [usize; 3] { ext.map(|e| (e / c).floor() as usize + 1) };
        // Start from the cell of a uniformly filled box, grow until the budget holds (flat or
        // thin sets fill far less than their box).
        let vol = ext.iter().map(|e| e.max(1e-3)).product::<f64>();
        let mut cell = libm::cbrt(vol / budget as f64).max(1e-6);
        let mut dims = count(cell);
        while dims.iter().product::<usize>() > budget {
            cell *= GRID_CELL_GROWTH;
            dims = count(cell);
        }
        let inv_cell = 1.0 / cell;
        let n_cells = dims.iter().product::<usize>();
        let cell_of = |p: &[f64; 3]| -> usize {
            let c = [0, 1, 2].map(|k| (((p[k] - lo[k]) * inv_cell) as usize).min(dims[k] - 1));
            (c[2] * dims[1] + c[1]) * dims[0] + c[0]
        };
        let mut starts = vec![0u32; n_cells + 1];
        let cells: Vec<usize> = points.iter().map(cell_of).collect();
        for &c in &cells {
            starts[c + 1] += 1;
        }
        for c in 0..n_cells {
            starts[c + 1] += starts[c];
        }
        let mut fill: Vec<u32> = starts[..n_cells].to_vec();
        let mut pts = vec![[0.0; 3]; points.len()];
        let mut ids = vec![0u32; points.len()];
        for (i, &c) in cells.iter().enumerate() {
            let slot = fill[c] as usize;
            fill[c] += 1;
            pts[slot] = points[i];
            ids[slot] = i as u32;
        }
        Grid {
            lo,
            inv_cell,
            dims,
            starts,
            pts,
            ids,
        }
    }

    /// Inclusive cell ranges per axis covering the ball (p, r), clipped to the grid; `None`
    /// when the ball misses the grid.
    #[inline]
    fn range(&self, p: &[f64; 3], r: f64) -> Option<[(usize, usize); 3]> {
        let mut out = [(0, 0); 3];
        for k in 0..3 {
            let a = (p[k] - r - self.lo[k]) * self.inv_cell;
            let b = (p[k] + r - self.lo[k]) * self.inv_cell;
            if b < 0.0 || a >= self.dims[k] as f64 || a.is_nan() || b.is_nan() {
                return None;
            }
            out[k] = (
                (a.max(0.0) as usize).min(self.dims[k] - 1),
                (b as usize).min(self.dims[k] - 1),
            );
        }
        Some(out)
    }

    fn cells_in(range: &[(usize, usize); 3]) -> usize {
        range.iter().map(|(a, b)| b - a + 1).product()
    }

    /// Calls `f(id, squared distance)` for every point within `r` of `p` until it returns
    /// true; returns whether it did.
    #[inline]
    fn visit(
        &self,
        p: &[f64; 3],
        range: &[(usize, usize); 3],
        r: f64,
        mut f: impl FnMut(u32, f64) -> bool,
    ) -> bool {
        let r2 = r * r;
        let [(x0, x1), (y0, y1), (z0, z1)] = *range;
        for z in z0..=z1 {
            for y in y0..=y1 {
                if self.scan_row(p, z, y, x0, x1, r2, &mut f) {
                    return true;
                }
            }
        }
        false
    }
}

impl Grid {
    /// The points of cells x0..=x1 of row (z, y) within sqrt(r2) of `p`, to `f` until it
    /// returns true (then true): the inner loop of both visiting orders.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    fn scan_row(
        &self,
        p: &[f64; 3],
        z: usize,
        y: usize,
        x0: usize,
        x1: usize,
        r2: f64,
        f: &mut impl FnMut(u32, f64) -> bool,
    ) -> bool {
        let row = (z * self.dims[1] + y) * self.dims[0];
        let (s, e) = (
            self.starts[row + x0] as usize,
            self.starts[row + x1 + 1] as usize,
        );
        // Zipped slices: one bounds check per row, not two per point.
        for (q, &id) in self.pts[s..e].iter().zip(&self.ids[s..e]) {
            let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2);
            if d2 <= r2 && f(id, d2) {
                return true;
            }
        }
        false
    }

    /// As [`Grid::visit`], the rows of cells (z, y) in order of their distance from the
    /// query's row, the nearest first.
    #[inline]
    fn visit_centre_out(
        &self,
        p: &[f64; 3],
        range: &[(usize, usize); 3],
        r: f64,
        mut f: impl FnMut(u32, f64) -> bool,
    ) -> bool {
        let r2 = r * r;
        let [(x0, x1), (y0, y1), (z0, z1)] = *range;
        let centre = |k: usize, a: usize, b: usize| {
            let c = ((p[k] - self.lo[k]) * self.inv_cell).max(0.0) as usize;
            c.clamp(a, b)
        };
        let (yc, zc) = (centre(1, y0, y1), centre(2, z0, z1));
        for z in CentreOut::new(zc, z0, z1) {
            for y in CentreOut::new(yc, y0, y1) {
                if self.scan_row(p, z, y, x0, x1, r2, &mut f) {
                    return true;
                }
            }
        }
        false
    }
}

/// The integers of `lo..=hi` from `c` outwards: c, c + 1, c - 1, c + 2, ...
struct CentreOut {
    c: usize,
    lo: usize,
    hi: usize,
    step: usize,
}

impl CentreOut {
    fn new(c: usize, lo: usize, hi: usize) -> CentreOut {
        CentreOut { c, lo, hi, step: 0 }
    }
}

impl Iterator for CentreOut {
    type Item = usize;
    fn next(&mut self) -> Option<usize> {
        // Steps 0, 1, 2, 3, ... are c, c + 1, c - 1, c + 2, c - 2, ...; skip those outside.
        loop {
            let k = self.step;
            let off = k.div_ceil(2);
            if off > (self.hi - self.lo) {
                return None;
            }
            self.step += 1;
            let v = if k % 2 == 1 {
                self.c.checked_add(off).filter(|&v| v <= self.hi)
            } else {
                self.c.checked_sub(off).filter(|&v| v >= self.lo)
            };
            if v.is_some() {
                return v;
            }
        }
    }
}

impl PointIndex {
    /// Index `points`; item `i` of a query answer is `points[i]`.
    pub fn new(points: &[Point3<f64>]) -> Self {
        let arr: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        PointIndex {
            grid: Grid::new(&arr),
            points: arr,
            tree: std::sync::OnceLock::new(),
        }
    }

    fn tree(&self) -> Option<&KdTree> {
        self.tree
            .get_or_init(|| {
                (!self.points.is_empty()).then(|| ImmutableKdTree::new_from_slice(&self.points))
            })
            .as_ref()
    }

    /// The nearest indexed point: (index, distance). `None` when the index is empty.
    #[inline]
    pub fn nearest(&self, p: &Point3<f64>) -> Option<(usize, f64)> {
        if self.points.is_empty() {
            return None;
        }
        // Most queries lie near the points: try the grid's neighbourhood of the query first;
        // a point found within that radius is the nearest of all.
        let r = 1.0 / self.grid.inv_cell;
        if let Some(found) = self.nearest_within(p, r) {
            return Some(found);
        }
        let t = self.tree()?;
        let nn = t.nearest_one::<SquaredEuclidean>(&[p.x, p.y, p.z]);
        Some((nn.item as usize, nn.distance.sqrt()))
    }

    /// The nearest indexed point within `r` of `p` (distance at most `r`): (index, distance).
    /// Ties go to the smaller index.
    #[inline]
    pub fn nearest_within(&self, p: &Point3<f64>, r: f64) -> Option<(usize, f64)> {
        if self.points.is_empty() || r.is_nan() || r < 0.0 {
            return None;
        }
        let q = [p.x, p.y, p.z];
        let range = if r.is_finite() {
            self.grid.range(&q, r)
        } else {
            None
        };
        match range {
            None if r.is_finite() => None,
            Some(range) if Grid::cells_in(&range) <= GRID_MAX_VISIT => {
                let mut best: Option<(u32, f64)> = None;
                self.grid.visit(&q, &range, r, |id, d2| {
                    if best.is_none_or(|(b, bd)| d2 < bd || (d2 == bd && id < b)) {
                        best = Some((id, d2));
                    }
                    false
                });
                best.map(|(id, d2)| (id as usize, d2.sqrt()))
            }
            _ => {
                let t = self.tree()?;
                let nn = t.nearest_one::<SquaredEuclidean>(&q);
                let d = nn.distance.sqrt();
                (d <= r).then_some((nn.item as usize, d))
            }
        }
    }

    /// Whether some indexed point within `r` of `p` satisfies `pred` (given its index);
    /// stops at the first one. Rows of cells are visited from the query's outwards, where a
    /// point that satisfies it usually is (`pred` must not depend on the order).
    pub fn any_within(&self, p: &Point3<f64>, r: f64, mut pred: impl FnMut(usize) -> bool) -> bool {
        let q = [p.x, p.y, p.z];
        match self.grid.range(&q, r) {
            None => false,
            Some(range) => self
                .grid
                .visit_centre_out(&q, &range, r, |id, _| pred(id as usize)),
        }
    }

    /// Indices of all points within `r` of `p`, in no particular order (but always the same
    /// order for the same index and query).
    pub fn within(&self, p: &Point3<f64>, r: f64) -> Vec<usize> {
        let mut out = Vec::new();
        let q = [p.x, p.y, p.z];
        if let Some(range) = self.grid.range(&q, r) {
            self.grid.visit(&q, &range, r, |id, _| {
                out.push(id as usize);
                false
            });
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(crate) fn random_rigid(rng: &mut impl Rng, max_t: f64) -> Rigid {
        let axis = Vector3::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        );
        let angle = rng.random::<f64>() * std::f64::consts::PI;
        let t = Vector3::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        ) * 2.0
            * max_t;
        Isometry3::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle),
        )
    }

    #[test]
    fn horn_recovers_random_transforms() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let truth = random_rigid(&mut rng, 200.0);
            let n = rng.random_range(3..60);
            let src: Vec<Point3<f64>> = (0..n)
                .map(|_| {
                    Point3::new(
                        rng.random::<f64>() * 50.0,
                        rng.random::<f64>() * 30.0,
                        rng.random::<f64>() * 10.0,
                    )
                })
                .collect();
            let dst: Vec<Point3<f64>> = src.iter().map(|p| truth * p).collect();
            let est = horn(&src, &dst, None);
            let d = est.inverse() * truth;
            assert!(
                d.rotation.angle() < 1e-7,
                "rotation error {}",
                d.rotation.angle()
            );
            assert!(d.translation.vector.norm() < 1e-6);
            assert!(est.rotation.to_rotation_matrix().matrix().determinant() > 0.999);
            assert!(rmse(&est, &src, &dst) < 1e-6);
        }
    }

    #[test]
    fn aligned_rmse_equals_horn_then_rmse() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for case in 0..400 {
            let truth = random_rigid(&mut rng, 300.0);
            let n = rng.random_range(3..80);
            let noise = [0.0, 0.05, 0.5, 3.0][case % 4];
            // Curves like fracture lines (near collinear at times), and blobs.
            let src: Vec<Point3<f64>> = (0..n)
                .map(|i| {
                    let t = i as f64;
                    if case % 3 == 0 {
                        Point3::new(t, 0.01 * t * t, 0.0)
                    } else {
                        Point3::new(
                            rng.random::<f64>() * 40.0,
                            rng.random::<f64>() * 20.0,
                            rng.random::<f64>() * 5.0,
                        )
                    }
                })
                .collect();
            let dst: Vec<Point3<f64>> = src
                .iter()
                .map(|p| {
                    truth * p
                        + Vector3::new(
                            rng.random::<f64>() - 0.5,
                            rng.random::<f64>() - 0.5,
                            rng.random::<f64>() - 0.5,
                        ) * noise
                })
                .collect();
            let want = rmse(&horn(&src, &dst, None), &src, &dst);
            let got = aligned_rmse(&src, &dst);
            // RMSE² comes from a difference of sums of order n·extent², so a perfect fit
            // reads as up to ~1e-5 mm (the square root of the rounding); a residual of the
            // size the matching ranks (0.01 mm and up) agrees to 1e-8 relative.
            let tolerance = if want > 0.01 { 1e-8 * want } else { 1e-5 };
            assert!(
                (got - want).abs() <= tolerance,
                "case {case}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn horn_never_returns_a_reflection() {
        // A planar mirrored point set: the best orthogonal fit is a reflection, Horn must not.
        let src = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(0.0, 1.0, 0.0),
            Point3::new(1.0, 1.0, 0.0),
        ];
        let dst: Vec<_> = src.iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
        let est = horn(&src, &dst, None);
        assert!(est.rotation.to_rotation_matrix().matrix().determinant() > 0.999);
    }

    #[test]
    fn sphere_fit_and_obb() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let c = Point3::new(100.0, -40.0, 7.0);
        let pts: Vec<_> = (0..500)
            .map(|_| {
                let v = Vector3::new(
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>().abs(),
                )
                .normalize();
                c + v * 23.0
            })
            .collect();
        let s = fit_sphere(&pts).unwrap();
        assert!((s.radius - 23.0).abs() < 1e-6 && (s.center - c).norm() < 1e-6);
        let box_pts: Vec<_> = (0..1000)
            .map(|_| {
                Point3::new(
                    rng.random::<f64>() * 40.0,
                    rng.random::<f64>() * 10.0,
                    rng.random::<f64>() * 2.0,
                )
            })
            .collect();
        let obb = Obb::of(&box_pts);
        assert!((obb.sides[0] - 40.0).abs() < 1.0 && (obb.sides[1] - 10.0).abs() < 1.0);
        assert!((obb.area() - 400.0).abs() < 30.0);
    }

    #[test]
    fn centre_out_visits_each_once_nearest_first() {
        for (c, lo, hi) in [(0, 0, 0), (3, 0, 9), (0, 0, 5), (9, 2, 9), (5, 5, 6)] {
            let seq: Vec<usize> = CentreOut::new(c, lo, hi).collect();
            let mut sorted = seq.clone();
            sorted.sort();
            assert_eq!(sorted, (lo..=hi).collect::<Vec<_>>(), "{c} {lo} {hi}");
            let dist: Vec<usize> = seq.iter().map(|&v| v.abs_diff(c)).collect();
            assert!(dist.windows(2).all(|w| w[0] <= w[1]), "{seq:?}");
        }
    }

    #[test]
    fn point_index_matches_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<_> = (0..300)
            .map(|_| {
                Point3::new(
                    rng.random::<f64>(),
                    rng.random::<f64>(),
                    rng.random::<f64>(),
                ) * 10.0
            })
            .collect();
        let idx = PointIndex::new(&pts);
        for _ in 0..50 {
            let q = Point3::new(
                rng.random::<f64>(),
                rng.random::<f64>(),
                rng.random::<f64>(),
            ) * 10.0;
            let (i, d) = idx.nearest(&q).unwrap();
            let best = pts
                .iter()
                .map(|p| (p - q).norm())
                .fold(f64::INFINITY, f64::min);
            assert!((d - best).abs() < 1e-12 && ((pts[i] - q).norm() - best).abs() < 1e-12);
            let mut w = idx.within(&q, 2.0);
            w.sort();
            let brute: Vec<_> = (0..pts.len())
                .filter(|&k| (pts[k] - q).norm() <= 2.0)
                .collect();
            assert_eq!(w, brute);
            // Bounded queries: the nearest within r, or nothing; also from far outside.
            for r in [0.3, 1.0, 2.5, 40.0, f64::INFINITY] {
                for far in [0.0, 15.0] {
                    let q = q + Vector3::new(far, -far, far);
                    let best = (0..pts.len())
                        .map(|k| (k, (pts[k] - q).norm()))
                        .filter(|&(_, d)| d <= r)
                        .min_by(|a, b| a.1.total_cmp(&b.1));
                    let got = idx.nearest_within(&q, r);
                    assert_eq!(got.map(|g| g.0), best.map(|b| b.0), "r {r} far {far}");
                    let found = idx.any_within(&q, r, |_| true);
                    assert_eq!(found, best.is_some());
                }
            }
        }
        let empty = PointIndex::new(&[]);
        assert!(empty.nearest(&Point3::origin()).is_none());
        assert!(empty.nearest_within(&Point3::origin(), 1.0).is_none());
        assert!(empty.within(&Point3::origin(), 1.0).is_empty());
    }
}
