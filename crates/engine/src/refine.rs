//! Refinement over all contacts (beyond the paper): every fragment's fracture line points
//! against its neighbours' nearest line points, all poses solved together (linearised
//! Gauss-Newton, Huber-weighted, trimmed), one fragment held fixed. The matched intervals alone
//! leave errors several times what the data allow (method-notes.md).

use crate::assembly::{members_of, nearest_line_point_index, normals_agree, Members};
use crate::fragments::PreparedFragment;
use crate::geometry::Rigid;
use nalgebra::{DMatrix, DVector, Matrix3, Translation3, UnitQuaternion, Vector3};

/// Correspondences farther apart than this (mm) are ignored, by iteration: wide at first to
/// pull in the whole contact, tight at the end to drop the neighbours that do not touch.
fn trim_distance(iteration: usize, start: f64) -> f64 {
    (start * 0.8f64.powi(iteration as i32)).max(1.5)
}

/// Huber weight: quadratic below `delta` mm, linear above.
#[inline]
fn huber(d: f64, delta: f64) -> f64 {
    if d <= delta {
        1.0
    } else {
        delta / d
    }
}

#[inline]
fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The Gauss-Newton normal equations of the contact residuals at the current poses.
struct Normal {
    h: DMatrix<f64>,
    g: DVector<f64>,
    /// Sum of squared correspondence distances, mm².
    sq: f64,
    /// Correspondences used.
    used: usize,
}

/// Centroid of all members' line points in the assembly frame: the linearisation point, so
/// rotations and translations are well conditioned.
fn centroid(frags: &[PreparedFragment], poses: &[Rigid], members: Members) -> Vector3<f64> {
    let mut c = Vector3::zeros();
    let mut cn = 0usize;
    for f in members_of(members) {
        for p in &frags[f].line_points {
            c += (poses[f] * p).coords;
            cn += 1;
        }
    }
    c / cn.max(1) as f64
}

/// Accumulate J^T W J and J^T W r over every line point's nearest partner within `trim`
/// (normals agreeing), for the free fragments (`slot[f]` = their block, usize::MAX if fixed).
fn normal_equations(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    slot: &[usize],
    dim: usize,
    c: &Vector3<f64>,
    trim: f64,
) -> Normal {
    let mut h = DMatrix::<f64>::zeros(dim, dim);
    let mut g = DVector::<f64>::zeros(dim);
    let mut sq = 0.0;
    let mut used = 0usize;
    for f in members_of(members) {
        let others = members & !(1 << f);
        for (i, p) in frags[f].line_points.iter().enumerate() {
            let x = poses[f] * p;
            let Some((o, k, y, d)) = nearest_line_point_index(frags, poses, others, &x, trim)
            else {
                continue;
            };
            if d > trim || !normals_agree(frags, poses, f, i, o, k) {
                continue;
            }
            let w = huber(d, 0.5);
            sq += d * d;
            used += 1;
            let r = x - y;
            let (xt, yt) = (x.coords - c, y.coords - c);
            // r(δ) ≈ r + J_f δ_f + J_o δ_o; δ = (ω, t). Two blocks at most, on the stack.
            let mut blocks: [Option<(usize, nalgebra::SMatrix<f64, 3, 6>)>; 2] = [None, None];
            if slot[f] != usize::MAX {
                let mut j = nalgebra::SMatrix::<f64, 3, 6>::zeros();
                j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&xt)));
                j.fixed_view_mut::<3, 3>(0, 3)
                    .copy_from(&Matrix3::identity());
                blocks[0] = Some((slot[f], j));
            }
            if slot[o] != usize::MAX {
                let mut j = nalgebra::SMatrix::<f64, 3, 6>::zeros();
                j.fixed_view_mut::<3, 3>(0, 0).copy_from(&skew(&yt));
                j.fixed_view_mut::<3, 3>(0, 3)
                    .copy_from(&(-Matrix3::identity()));
                blocks[1] = Some((slot[o], j));
            }
            for (a, ja) in blocks.iter().flatten() {
                let ga = ja.transpose() * r * w;
                for k in 0..6 {
                    g[6 * a + k] += ga[k];
                }
                for (b, jb) in blocks.iter().flatten() {
                    let hab = ja.transpose() * jb * w;
                    for r_ in 0..6 {
                        for c_ in 0..6 {
                            h[(6 * a + r_, 6 * b + c_)] += hab[(r_, c_)];
                        }
                    }
                }
            }
        }
    }
    Normal { h, g, sq, used }
}

/// How well the contacts pin each fragment: per prepared fragment (None for the fixed one and
/// non-members), the 1-sigma (mean displacement of its line points in mm, rotation in degrees)
/// of its pose relative to `fixed`, from the Gauss-Newton covariance sigma² H⁻¹ at the given
/// poses with correspondences within `trim` mm.
pub fn pose_sigma(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    fixed: usize,
    trim: f64,
) -> Vec<Option<(f64, f64)>> {
    let free: Vec<usize> = members_of(members).filter(|&f| f != fixed).collect();
    let mut out = vec![None; frags.len()];
    let mut slot = vec![usize::MAX; frags.len()];
    for (k, &f) in free.iter().enumerate() {
        slot[f] = k;
    }
    let dim = 6 * free.len();
    if dim == 0 {
        return out;
    }
    let c = centroid(frags, poses, members);
    let Normal {
        mut h, sq, used, ..
    } = normal_equations(frags, poses, members, &slot, dim, &c, trim);
    // Per coordinate variance of a correspondence; neighbouring line points (1 mm apart) are
    // not independent, so the effective count is a fifth of the points.
    let sigma2 = sq / (3.0 * used.max(1) as f64) * CORRELATION;
    for k in 0..dim {
        h[(k, k)] += 1e-6;
    }
    let Some(inv) = h.try_inverse() else {
        // Singular: some fragment is not pinned at all.
        for &f in &free {
            out[f] = Some((f64::INFINITY, f64::INFINITY));
        }
        return out;
    };
    for (k, &f) in free.iter().enumerate() {
        let block = inv.fixed_view::<6, 6>(6 * k, 6 * k).into_owned() * sigma2;
        let rot = (block[(0, 0)] + block[(1, 1)] + block[(2, 2)])
            .max(0.0)
            .sqrt();
        let pts = &frags[f].line_points;
        let step = (pts.len() / 24).max(1);
        let mut var = 0.0;
        let mut n = 0usize;
        for p in pts.iter().step_by(step) {
            let q = (poses[f] * p).coords - c;
            let mut j = nalgebra::SMatrix::<f64, 3, 6>::zeros();
            j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&q)));
            j.fixed_view_mut::<3, 3>(0, 3)
                .copy_from(&Matrix3::identity());
            var += (j * block * j.transpose()).trace().max(0.0);
            n += 1;
        }
        out[f] = Some(((var / n.max(1) as f64).sqrt(), rot.to_degrees()));
    }
    out
}

/// Neighbouring correspondences share their noise: the variance of the mean is this many
/// times larger than for independent points.
const CORRELATION: f64 = 5.0;

/// Refine the poses of `members` (all but `fixed`) in place; returns the RMS contact
/// distance of the last iteration (mm) and the number of correspondences used.
pub fn refine(
    frags: &[PreparedFragment],
    poses: &mut [Rigid],
    members: Members,
    fixed: usize,
    iterations: usize,
    start_trim: f64,
) -> (f64, usize) {
    refine_locked(frags, poses, members, 1 << fixed, iterations, start_trim)
}

/// As [`refine`], with every fragment in `locked` held where it is (the interactive
/// adjustment locks the fragments the surgeon placed by hand).
pub fn refine_locked(
    frags: &[PreparedFragment],
    poses: &mut [Rigid],
    members: Members,
    locked: Members,
    iterations: usize,
    start_trim: f64,
) -> (f64, usize) {
    let free: Vec<usize> = members_of(members & !locked).collect();
    if free.is_empty() {
        return (0.0, 0);
    }
    let mut slot = vec![usize::MAX; frags.len()];
    for (k, &f) in free.iter().enumerate() {
        slot[f] = k;
    }
    let dim = 6 * free.len();
    let mut last = (0.0, 0);
    for it in 0..iterations {
        let c = centroid(frags, poses, members);
        let trim = trim_distance(it, start_trim);
        let Normal { mut h, g, sq, used } =
            normal_equations(frags, poses, members, &slot, dim, &c, trim);
        last = ((sq / used.max(1) as f64).sqrt(), used);
        if used < 6 {
            break;
        }
        // Light damping keeps directions the contacts do not constrain where they are.
        for k in 0..dim {
            h[(k, k)] += 1e-3 * (1.0 + h[(k, k)] * 1e-3);
        }
        let Some(chol) = h.cholesky() else {
            break;
        };
        let delta = chol.solve(&(-g));
        let mut biggest: f64 = 0.0;
        for (k, &f) in free.iter().enumerate() {
            let w = Vector3::new(delta[6 * k], delta[6 * k + 1], delta[6 * k + 2]);
            let t = Vector3::new(delta[6 * k + 3], delta[6 * k + 4], delta[6 * k + 5]);
            biggest = biggest.max(w.norm() * 50.0).max(t.norm());
            let rot = UnitQuaternion::from_scaled_axis(w);
            // x' = c + R (x - c) + t
            let step = Rigid::from_parts(Translation3::from(c + t - rot * c), rot);
            poses[f] = step * poses[f];
        }
        if biggest < 1e-4 {
            break;
        }
    }
    last
}
