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
/// point, distance).
pub fn nearest_line_point(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    others: Members,
    x: &Point3<f64>,
) -> Option<(usize, Point3<f64>, f64)> {
    let mut best: Option<(usize, Point3<f64>, f64)> = None;
    for g in members_of(others) {
        let local = poses[g].inverse_transform_point(x);
        if let Some((k, d)) = frags[g].line_index.nearest(&local) {
            if best.is_none_or(|b| d < b.2) {
                best = Some((g, poses[g] * frags[g].line_points[k], d));
            }
        }
    }
    best
}

/// Contact between the fragments of `a` and those of `b`: line points (both ways) weighted by
/// how close their nearest partner on the other side is (within `tau` mm), times r_fl.
pub fn contact_score(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    a: Members,
    b: Members,
    tau: f64,
    r_fl: f64,
) -> f64 {
    let mut s = 0.0;
    for (from, to) in [(a, b), (b, a)] {
        for f in members_of(from) {
            for p in &frags[f].line_points {
                let x = poses[f] * p;
                if let Some((_, _, d)) = nearest_line_point(frags, poses, to, &x) {
                    s += soft(d, tau);
                }
            }
        }
    }
    s * r_fl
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
    let mut s = 0.0;
    for f in members_of(members) {
        let others = members & !(1 << f);
        for p in &frags[f].line_points {
            if let Some((_, _, d)) = nearest_line_point(frags, poses, others, &(poses[f] * p)) {
                s += soft(d, tau);
            }
        }
    }
    s * r_fl
}

/// frem (Eq. 6): mean distance from every line point of every member to the nearest line point
/// of any other member, mm.
pub fn frem(frags: &[PreparedFragment], poses: &[Rigid], members: Members) -> f64 {
    let mut sum = 0.0;
    let mut count = 0usize;
    for f in members_of(members) {
        let others = members & !(1 << f);
        for p in &frags[f].line_points {
            if let Some((_, _, d)) = nearest_line_point(frags, poses, others, &(poses[f] * p)) {
                sum += d;
                count += 1;
            }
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
                    nearest_line_point(frags, poses, others, &(poses[f] * *p))
                        .is_none_or(|(_, _, d)| d > dist)
                })
                .count();
            (f, n as f64 * r_fl)
        })
        .collect()
}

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
                    let Some((k, d)) = frags[f].sample_index.nearest(&x) else {
                        continue;
                    };
                    if d > 15.0 {
                        continue;
                    }
                    let t = &frags[f].surface.samples[k];
                    if !t.interior {
                        continue;
                    }
                    let off = x - t.point;
                    let depth = -off.dot(&t.normal);
                    let lateral = (off + t.normal * depth).norm();
                    if depth > 1.0 && lateral < 2.5 {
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
