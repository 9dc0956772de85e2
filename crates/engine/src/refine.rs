//! Refinement over all contacts (beyond the paper): every fragment's fracture line points
//! against its neighbours' nearest line points, all poses solved together (linearised
//! Gauss-Newton, Huber-weighted, trimmed), one fragment held fixed. The matched intervals alone
//! leave errors several times what the data allow (docs/method.md).

use crate::assembly::{members_of, nearest_line_point_index, normals_agree, Members};
use crate::fragments::PreparedFragment;
use crate::geometry::Rigid;
use nalgebra::{DMatrix, DVector, Matrix3, Translation3, UnitQuaternion, Vector3};

/// The trim distance's factor per iteration.
const TRIM_SHRINK: f64 = 0.8;
/// The tightest trim distance, mm: about the line points' spacing and the annotation's noise,
/// below which true contact would be dropped.
const MIN_TRIM_MM: f64 = 1.5;
/// Where the Huber weight turns from quadratic to linear, mm: a correspondence closer than
/// the annotation's noise counts fully, a farther one less and less.
const HUBER_MM: f64 = 0.5;
/// Fewer correspondences than this leave the six degrees of freedom of a pose unconstrained:
/// the refinement stops.
const MIN_CORRESPONDENCES: usize = 6;
/// Damping of the normal equations, added to each diagonal entry (and this fraction of it):
/// directions the contacts do not constrain stay where they are.
const DAMPING: f64 = 1e-3;
/// Lever arm that turns a rotation step (radians) into a displacement, mm: about a
/// fragment's radius, so that rotation and translation steps are compared alike.
const ROTATION_LEVER_MM: f64 = 50.0;
/// A step smaller than this (mm, rotations by the lever arm) for every fragment: converged.
const CONVERGED_MM: f64 = 1e-4;

/// About this many of a fragment's line points measure how far its sigma moves them.
const SIGMA_LINE_SAMPLES: usize = 24;

/// Correspondences farther apart than this (mm) are ignored, by iteration: wide at first to
/// pull in the whole contact, tight at the end to drop the neighbours that do not touch.
fn trim_distance(iteration: usize, start: f64) -> f64 {
    (start * TRIM_SHRINK.powi(iteration as i32)).max(MIN_TRIM_MM)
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

/// -[v]ₓ as rows: the rotation block of a moving point's Jacobian (what `-skew(v)` holds,
/// negative zeros on the diagonal included).
#[inline]
fn neg_skew(v: &Vector3<f64>) -> [[f64; 3]; 3] {
    [[-0.0, v.z, -v.y], [-v.z, -0.0, v.x], [v.y, -v.x, -0.0]]
}

/// [v]ₓ as rows (what `skew(v)` holds).
#[inline]
fn skew_rows(v: &Vector3<f64>) -> [[f64; 3]; 3] {
    [[0.0, -v.z, v.y], [v.z, 0.0, -v.x], [-v.y, v.x, 0.0]]
}

/// Add one correspondence's J^T w J and J^T w r to the normal equations, for the blocks
/// J = [A | s I] of its (one or two) free fragments (slot, A by rows, s).
///
/// The same sums, in the same order, as the dense 3x6 products `(Jaᵀ Jb) w` and
/// `(Jaᵀ r) w` that were accumulated before (nalgebra sums a small product over k = 0, 1, 2
/// in turn), so the equations are bit for bit the same: the identity and zero entries of J
/// only contribute exact products (±v, ±0), and adding a zero leaves a sum as it is. Only
/// those multiplications are left out, and the entries of H they would add zeros to
/// (`h` starts at +0 and never turns -0).
#[inline]
fn accumulate(
    h: &mut DMatrix<f64>,
    g: &mut DVector<f64>,
    dim: usize,
    blocks: &[(usize, [[f64; 3]; 3], f64)],
    r: &Vector3<f64>,
    w: f64,
) {
    let hs = h.as_mut_slice();
    let gs = g.as_mut_slice();
    // Column-major: entry (row, col) at col * dim + row.
    let at = |row: usize, col: usize| col * dim + row;
    for &(a, ref aa, sa) in blocks {
        let (ra, ta) = (6 * a, 6 * a + 3);
        for k in 0..3 {
            gs[ra + k] += (aa[0][k] * r[0] + aa[1][k] * r[1] + aa[2][k] * r[2]) * w;
            gs[ta + k] += (sa * r[k]) * w;
        }
        for &(b, ref ab, sb) in blocks {
            let (rb, tb) = (6 * b, 6 * b + 3);
            for i in 0..3 {
                for j in 0..3 {
                    // Rotation of a against rotation of b: Σ_k A_a[k][i] A_b[k][j].
                    hs[at(ra + i, rb + j)] +=
                        (aa[0][i] * ab[0][j] + aa[1][i] * ab[1][j] + aa[2][i] * ab[2][j]) * w;
                    // Rotation of a against translation of b: A_a[j][i] s_b.
                    hs[at(ra + i, tb + j)] += (aa[j][i] * sb) * w;
                    // Translation of a against rotation of b: s_a A_b[i][j].
                    hs[at(ta + i, rb + j)] += (sa * ab[i][j]) * w;
                }
                // Translation against translation: s_a s_b on the diagonal.
                hs[at(ta + i, tb + i)] += (sa * sb) * w;
            }
        }
    }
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
            let w = huber(d, HUBER_MM);
            sq += d * d;
            used += 1;
            let r = x - y;
            let (xt, yt) = (x.coords - c, y.coords - c);
            // r(δ) ≈ r + J_f δ_f + J_o δ_o; δ = (ω, t), J = [A | s I]: A = -[x]ₓ, s = 1 for
            // f and A = [y]ₓ, s = -1 for its partner. Two blocks at most.
            let mut blocks = [(0usize, [[0.0; 3]; 3], 0.0); 2];
            let mut nb = 0;
            if slot[f] != usize::MAX {
                blocks[nb] = (slot[f], neg_skew(&xt), 1.0);
                nb += 1;
            }
            if slot[o] != usize::MAX {
                blocks[nb] = (slot[o], skew_rows(&yt), -1.0);
                nb += 1;
            }
            accumulate(&mut h, &mut g, dim, &blocks[..nb], &r, w);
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
        let step = (pts.len() / SIGMA_LINE_SAMPLES).max(1);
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
        if used < MIN_CORRESPONDENCES {
            break;
        }
        for k in 0..dim {
            h[(k, k)] += DAMPING * (1.0 + h[(k, k)] * DAMPING);
        }
        let Some(chol) = h.cholesky() else {
            break;
        };
        let delta = chol.solve(&(-g));
        let mut biggest: f64 = 0.0;
        for (k, &f) in free.iter().enumerate() {
            let w = Vector3::new(delta[6 * k], delta[6 * k + 1], delta[6 * k + 2]);
            let t = Vector3::new(delta[6 * k + 3], delta[6 * k + 4], delta[6 * k + 5]);
            biggest = biggest.max(w.norm() * ROTATION_LEVER_MM).max(t.norm());
            let rot = UnitQuaternion::from_scaled_axis(w);
            // x' = c + R (x - c) + t
            let step = Rigid::from_parts(Translation3::from(c + t - rot * c), rot);
            poses[f] = step * poses[f];
        }
        if biggest < CONVERGED_MM {
            break;
        }
    }
    last
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::SMatrix;

    /// The normal equations as they were accumulated before [`accumulate`]: dense 3x6
    /// Jacobian blocks, `(Jaᵀ Jb) w` and `(Jaᵀ r) w` by nalgebra, added entry by entry.
    fn dense_reference(
        h: &mut DMatrix<f64>,
        g: &mut DVector<f64>,
        blocks: &[(usize, Vector3<f64>, bool)],
        r: &Vector3<f64>,
        w: f64,
    ) {
        let js: Vec<(usize, SMatrix<f64, 3, 6>)> = blocks
            .iter()
            .map(|&(slot, v, moving)| {
                let mut j = SMatrix::<f64, 3, 6>::zeros();
                if moving {
                    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&v)));
                    j.fixed_view_mut::<3, 3>(0, 3)
                        .copy_from(&Matrix3::identity());
                } else {
                    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&skew(&v));
                    j.fixed_view_mut::<3, 3>(0, 3)
                        .copy_from(&(-Matrix3::identity()));
                }
                (slot, j)
            })
            .collect();
        for (a, ja) in &js {
            let ga = ja.transpose() * r * w;
            for k in 0..6 {
                g[6 * a + k] += ga[k];
            }
            for (b, jb) in &js {
                let hab = ja.transpose() * jb * w;
                for r_ in 0..6 {
                    for c_ in 0..6 {
                        h[(6 * a + r_, 6 * b + c_)] += hab[(r_, c_)];
                    }
                }
            }
        }
    }

    #[test]
    fn structured_accumulation_is_bit_for_bit_the_dense_one() {
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut rnd = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64 * 80.0 - 40.0
        };
        let dim = 18;
        let (mut h1, mut g1) = (DMatrix::zeros(dim, dim), DVector::zeros(dim));
        let (mut h2, mut g2) = (DMatrix::zeros(dim, dim), DVector::zeros(dim));
        for case in 0..5000 {
            let v = |rnd: &mut dyn FnMut() -> f64| Vector3::new(rnd(), rnd(), rnd());
            let (xt, yt, r) = (v(&mut rnd), v(&mut rnd), v(&mut rnd) * 0.01);
            // Exact zeros and negative values too, as real coordinates give them.
            let xt = if case % 7 == 0 {
                Vector3::new(0.0, xt.y, -0.0)
            } else {
                xt
            };
            let w = huber(rnd().abs() * 0.05, 0.5);
            let (sf, so) = (case % 3, (case % 3 + 1 + case % 2) % 3);
            let both = [(sf, xt, true), (so, yt, false)];
            let blocks: &[(usize, Vector3<f64>, bool)] = match case % 4 {
                0 => &both[..1],
                1 => &both[1..],
                _ => &both,
            };
            dense_reference(&mut h1, &mut g1, blocks, &r, w);
            let structured: Vec<(usize, [[f64; 3]; 3], f64)> = blocks
                .iter()
                .map(|&(slot, v, moving)| {
                    if moving {
                        (slot, neg_skew(&v), 1.0)
                    } else {
                        (slot, skew_rows(&v), -1.0)
                    }
                })
                .collect();
            accumulate(&mut h2, &mut g2, dim, &structured, &r, w);
        }
        for (a, b) in h1.iter().zip(h2.iter()).chain(g1.iter().zip(g2.iter())) {
            assert_eq!(a.to_bits(), b.to_bits(), "{a} vs {b}");
        }
    }
}
