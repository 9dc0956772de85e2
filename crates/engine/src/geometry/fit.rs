//! Shapes fitted to points and meshes: principal axes and oriented bounding boxes,
//! (weighted) sphere fits, triangle and vertex normals.

use nalgebra::{Matrix3, Matrix4, Point3, Vector3};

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
