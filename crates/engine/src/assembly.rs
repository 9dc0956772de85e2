//! Assemblies (partial or complete reconstructions) and the measures that judge them: contact
//! along the fracture lines, frem (Eq. 6), unmatched line length and interpenetration.

use crate::fracture_line::FractureLine;
use crate::fragments::PreparedFragment;
use crate::geometry::Rigid;
use crate::scale_space::ScaleSpace;
use nalgebra::Point3;

/// Bit set of prepared-fragment indices.
pub type Members = u32;

/// Iterate the indices in a member set.
pub fn members_of(m: Members) -> impl Iterator<Item = usize> {
    (0..32).filter(move |i| m & (1 << i) != 0)
}

/// A set of fragments with poses in a common frame (the frame of the set's lowest-index
/// fragment, whose pose is the identity), and the set's merged fracture lines.
#[derive(Clone)]
pub struct Assembly {
    /// Which fragments.
    pub members: Members,
    /// Pose of every prepared fragment (identity for non-members).
    pub poses: Vec<Rigid>,
    /// Merged fracture lines in the assembly frame.
    pub lines: Vec<FractureLine>,
    /// Scale spaces of `lines`.
    pub spaces: Vec<ScaleSpace>,
    /// The merge order, e.g. `((shaft,gt),head)`.
    pub tree: String,
    /// Contact score (higher is better): mm of fracture line with a partner.
    pub score: f64,
}

/// Soft inlier weight of a line-to-line distance: 1 at 0, 0 beyond `tau`.
#[inline]
fn soft(d: f64, tau: f64) -> f64 {
    let x = d / tau;
    if x >= 1.0 {
        0.0
    } else {
        1.0 - x * x
    }
}

/// Nearest line point of any fragment in `others` to the world point `x`: (fragment, world
/// point, distance). Fragments whose lines are all farther than `bound` are skipped, so the
/// answer is only guaranteed when the nearest point is within `bound`.
pub fn nearest_line_point(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    others: Members,
    x: &Point3<f64>,
    bound: f64,
) -> Option<(usize, Point3<f64>, f64)> {
    nearest_line_point_index(frags, poses, others, x, bound).map(|(g, _, y, d)| (g, y, d))
}

/// As [`nearest_line_point`], also giving the point's index in the fragment's line points:
/// (fragment, index, world point, distance).
pub fn nearest_line_point_index(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    others: Members,
    x: &Point3<f64>,
    bound: f64,
) -> Option<(usize, usize, Point3<f64>, f64)> {
    let mut best: Option<(usize, usize, Point3<f64>, f64)> = None;
    for g in members_of(others) {
        let local = poses[g].inverse_transform_point(x);
        let (lo, hi) = &frags[g].line_bounds;
        let limit = best.map_or(bound, |b| b.3.min(bound));
        let outside = (0..3).any(|k| local[k] < lo[k] - limit || local[k] > hi[k] + limit);
        if outside {
            continue;
        }
        // Only a point within `limit` can be the answer: a bounded query (most find nothing
        // and cost a few grid cells).
        if let Some((k, d)) = frags[g].line_index.nearest_within(&local, limit) {
            if best.is_none_or(|b| d < b.3) {
                best = Some((g, k, poses[g] * frags[g].line_points[k], d));
            }
        }
    }
    best
}

/// Whether the outer cortex continues across a contact: the outward normals of the two
/// fragments at the touching line points point the same way. A fragment turned inside out
/// (its cortex facing into the bone) can match a line but not this.
#[inline]
pub fn normals_agree(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    f: usize,
    i: usize,
    g: usize,
    k: usize,
) -> bool {
    let a = poses[f] * frags[f].line_normals[i];
    let b = poses[g] * frags[g].line_normals[k];
    a.dot(&b) > NORMAL_AGREEMENT
}

/// Minimum cosine between the outer normals of two touching line points.
pub const NORMAL_AGREEMENT: f64 = 0.3;

/// Contact between the fragments of `a` and those of `b`: line points (every `step`-th, of
/// the side with fewer) weighted by how close their nearest partner on the other side is
/// (within `tau` mm), times r_fl, counted for both sides.
pub fn contact_score(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    a: Members,
    b: Members,
    tau: f64,
    r_fl: f64,
    step: usize,
) -> f64 {
    // A contact is (nearly) symmetric: count it from the side with fewer line points, twice.
    let points = |m: Members| {
        members_of(m)
            .map(|f| frags[f].line_points.len())
            .sum::<usize>()
    };
    let (from, to) = if points(a) <= points(b) {
        (a, b)
    } else {
        (b, a)
    };
    let mut s = 0.0;
    for f in members_of(from) {
        for (i, p) in frags[f].line_points.iter().enumerate().step_by(step) {
            let x = poses[f] * p;
            if let Some((g, k, _, d)) = nearest_line_point_index(frags, poses, to, &x, tau) {
                if normals_agree(frags, poses, f, i, g, k) {
                    s += soft(d, tau);
                }
            }
        }
    }
    2.0 * s * r_fl * step as f64
}

/// Contact of every member's line points with the nearest line of any other member (soft
/// count within `tau`, times r_fl): mm of fracture line that has a partner, counted from
/// both sides.
pub fn total_contact(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    tau: f64,
    r_fl: f64,
) -> f64 {
    contact_sum(frags, poses, members, tau, r_fl, |_, _, _, _| 1.0)
}

/// As [`total_contact`], each point also weighted by how well the contact is oriented: the
/// outer normals of the two sides agree (the cortex continues across the break) and their
/// conormals oppose (each side points away from its own fragment, across the break). A
/// fragment turned about its line or folded onto its neighbour can keep the line contact
/// but not both of these, so the final ranking uses this score.
pub fn oriented_contact(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    tau: f64,
    r_fl: f64,
) -> f64 {
    contact_sum(frags, poses, members, tau, r_fl, |f, i, g, k| {
        let n = (poses[f] * frags[f].line_normals[i]).dot(&(poses[g] * frags[g].line_normals[k]));
        let v =
            (poses[f] * frags[f].line_conormals[i]).dot(&(poses[g] * frags[g].line_conormals[k]));
        n.max(0.0) * (-v).max(0.0)
    })
}

/// Soft contact of every member's line points with their nearest partner (normals agreeing),
/// each times `weight(f, i, g, k)` for point i of f and its partner k of g, times r_fl.
fn contact_sum(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    tau: f64,
    r_fl: f64,
    weight: impl Fn(usize, usize, usize, usize) -> f64,
) -> f64 {
    let mut s = 0.0;
    for f in members_of(members) {
        let others = members & !(1 << f);
        for (i, p) in frags[f].line_points.iter().enumerate() {
            if let Some((g, k, _, d)) =
                nearest_line_point_index(frags, poses, others, &(poses[f] * p), tau)
            {
                if normals_agree(frags, poses, f, i, g, k) {
                    s += soft(d, tau) * weight(f, i, g, k);
                }
            }
        }
    }
    s * r_fl
}

/// frem (Eq. 6): mean distance from every line point of every member to the nearest line point
/// of any other member, mm.
pub fn frem(frags: &[PreparedFragment], poses: &[Rigid], members: Members) -> f64 {
    frem_estimate(frags, poses, members, 1, f64::INFINITY)
}

/// frem estimated on every `step`-th line point with distances capped at `cap` mm: the
/// exhaustive search ranks its many leaves with it, then computes [`frem`] exactly for the
/// best of them.
pub fn frem_estimate(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    step: usize,
    cap: f64,
) -> f64 {
    let mut sum = 0.0;
    let mut count = 0usize;
    for f in members_of(members) {
        let others = members & !(1 << f);
        for p in frags[f].line_points.iter().step_by(step) {
            let d = nearest_line_point(frags, poses, others, &(poses[f] * p), cap)
                .map_or(cap, |(_, _, d)| d.min(cap));
            sum += d;
            count += 1;
        }
    }
    if count == 0 {
        f64::INFINITY
    } else {
        sum / count as f64
    }
}

/// Per member, the length of its fracture line (mm) farther than `dist` from every other
/// member's line.
pub fn unmatched_length(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    dist: f64,
    r_fl: f64,
) -> Vec<(usize, f64)> {
    members_of(members)
        .map(|f| {
            let others = members & !(1 << f);
            let n = frags[f]
                .line_points
                .iter()
                .filter(|p| {
                    nearest_line_point(frags, poses, others, &(poses[f] * *p), dist)
                        .is_none_or(|(_, _, d)| d > dist)
                })
                .count();
            (f, n as f64 * r_fl)
        })
        .collect()
}

/// How far from f's nearest interior sample one of g's may lie to count as beneath f's
/// cortex, mm: deeper than a fragment's wall is thick is another part of the bone.
const PENETRATION_SEARCH_MM: f64 = 15.0;
/// How deep below f's interior surface g's sample must lie, mm: less is the contact's own
/// noise (two fracture faces that touch interleave by a fraction of a millimetre).
const PENETRATION_MIN_DEPTH_MM: f64 = 1.0;
/// How far sideways of f's sample's normal it may lie, mm ("nearly straight below"): wider
/// would count a sample beside f's edge as beneath it.
const PENETRATION_MAX_LATERAL_MM: f64 = 2.5;

/// The largest fraction, over ordered fragment pairs (g in one set, f in the other), of g's
/// interior surface samples that lie beneath f's outer cortex: 1-15 mm deep, nearly straight
/// below one of f's interior samples. A correct reduction leaves fragments side by side.
pub fn interpenetration(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    a: Members,
    b: Members,
) -> f64 {
    let mut worst: f64 = 0.0;
    for (from, to) in [(a, b), (b, a)] {
        for g in members_of(from) {
            for f in members_of(to) {
                let rel = poses[f].inverse() * poses[g];
                let samples = &frags[g].surface.samples;
                let mut total = 0usize;
                let mut inside = 0usize;
                for s in samples.iter().filter(|s| s.interior) {
                    total += 1;
                    let x = rel * s.point;
                    let Some((k, _)) = frags[f]
                        .sample_index
                        .nearest_within(&x, PENETRATION_SEARCH_MM)
                    else {
                        continue;
                    };
                    let t = &frags[f].surface.samples[k];
                    if !t.interior {
                        continue;
                    }
                    let off = x - t.point;
                    let depth = -off.dot(&t.normal);
                    let lateral = (off + t.normal * depth).norm();
                    if depth > PENETRATION_MIN_DEPTH_MM && lateral < PENETRATION_MAX_LATERAL_MM {
                        inside += 1;
                    }
                }
                if total > 0 {
                    worst = worst.max(inside as f64 / total as f64);
                }
            }
        }
    }
    worst
}

/// Pose difference of one fragment between two solutions: (mean displacement of its line
/// points in mm, rotation in degrees).
pub fn pose_difference(frag: &PreparedFragment, p: &Rigid, q: &Rigid) -> (f64, f64) {
    let n = frag.line_points.len().max(1) as f64;
    let disp = frag
        .line_points
        .iter()
        .map(|x| (p * x - q * x).norm())
        .sum::<f64>()
        / n;
    let rot = (p.rotation.inverse() * q.rotation).angle().to_degrees();
    (disp, rot)
}
