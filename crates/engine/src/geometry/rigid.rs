//! Rigid transforms: the result document's 4x4 rows, the rotation angle, Horn's absolute
//! orientation and its RMSE.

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
