//! Pairwise reduction (section 2.5): corresponding peaks of the scale spaces, matching
//! intervals grown from them (Eq. 4), Horn's absolute orientation of the interval points and
//! the pairwise reduction error prem = RMSE / λ (Eq. 5); the `b_max` best per scale, then the
//! `b_max` best overall.

use crate::fracture_line::FractureLine;
use crate::geometry::{aligned_rmse, horn, rmse, Rigid};
use crate::params::{Orientation, Params, SignVector};
use crate::scale_space::ScaleSpace;
use foldhash::{HashSet, HashSetExt};
use nalgebra::Point3;

/// A matching interval between line `a` (of one side) and line `b` (of the other), and the
/// rigid transform that carries b's points onto a's.
#[derive(Debug, Clone)]
pub struct MatchingInterval {
    /// Index of the line on side A.
    pub line_a: usize,
    /// Index of the line on side B.
    pub line_b: usize,
    /// Scale index the interval was found at.
    pub scale: usize,
    /// First index on line a (may exceed the length on loops; wrap it).
    pub a_start: isize,
    /// Index on line b paired with `a_start`.
    pub b_start: isize,
    /// λ: the interval has λ + 1 points.
    pub len: usize,
    /// Whether b runs backwards while a runs forwards (the consistent-orientation pairing).
    pub reversed: bool,
    /// Transform mapping line b's frame onto line a's.
    pub transform: Rigid,
    /// RMSE / λ (Eq. 5).
    pub prem: f64,
    /// RMSE of the aligned interval points, mm.
    pub rmse: f64,
}

/// Grow a matching interval around the peak pair (u on a, v on b); returns (λ1, λ2).
/// `dir` is -1 when b is traversed backwards; `sb` multiplies b's curvature.
#[allow(clippy::too_many_arguments)]
fn grow(
    ka: &[f64],
    kb: &[f64],
    a: &FractureLine,
    b: &FractureLine,
    u: usize,
    v: usize,
    dir: isize,
    sb: f64,
) -> (usize, usize) {
    let thr = (ka[u].abs() + kb[v].abs()) / 2.0;
    let (na, nb) = (a.len(), b.len());
    let cap = (na.min(nb) as isize - 1).max(0);
    // Position t of the interval pairs a's u + t with b's v + dir t; both walk one point per
    // step (round a loop, to the end of an open line), never a whole lap (t < cap).
    let ok = |ia: usize, ib: usize| (ka[ia] + sb * kb[ib]).abs() < thr;
    // Backward and forward separately, each to its first failure; λ < min(|a|, |b|).
    let mut l1 = 0isize;
    let (mut ia, mut ib) = (u, v);
    while l1 < cap {
        let (Some(pa), Some(pb)) = (
            step(ia, false, na, a.closed),
            step(ib, dir == -1, nb, b.closed),
        ) else {
            break;
        };
        if !ok(pa, pb) {
            break;
        }
        (ia, ib) = (pa, pb);
        l1 += 1;
    }
    let mut l2 = 0isize;
    let (mut ia, mut ib) = (u, v);
    while l1 + l2 < cap {
        let (Some(pa), Some(pb)) = (
            step(ia, true, na, a.closed),
            step(ib, dir == 1, nb, b.closed),
        ) else {
            break;
        };
        if !ok(pa, pb) {
            break;
        }
        (ia, ib) = (pa, pb);
        l2 += 1;
    }
    (l1 as usize, l2 as usize)
}

/// The index one point on from `i` along a line of `n` points, forwards or backwards: round a
/// loop, `None` past the end of an open line.
#[inline]
fn step(i: usize, forward: bool, n: usize, closed: bool) -> Option<usize> {
    if forward {
        if i + 1 < n {
            Some(i + 1)
        } else if closed {
            Some(0)
        } else {
            None
        }
    } else if i > 0 {
        Some(i - 1)
    } else if closed {
        Some(n - 1)
    } else {
        None
    }
}

/// `points` followed by themselves (reversed first when `backwards`).
fn twice(points: &[Point3<f64>], backwards: bool) -> Vec<Point3<f64>> {
    let mut out: Vec<Point3<f64>> = Vec::with_capacity(2 * points.len());
    if backwards {
        out.extend(points.iter().rev());
    } else {
        out.extend_from_slice(points);
    }
    out.extend_from_within(..);
    out
}

/// All pairwise reductions between the lines of side A and side B: the `b_max` best matching
/// intervals (smallest prem) per scale, then the `b_max` best overall, best first.
pub fn pairwise_reduction(
    lines_a: &[(&FractureLine, &ScaleSpace)],
    lines_b: &[(&FractureLine, &ScaleSpace)],
    params: &Params,
    counter: &mut u64,
) -> Vec<MatchingInterval> {
    let mut per_scale: Vec<Vec<MatchingInterval>> = vec![Vec::new(); params.scales.len()];
    let pairing = Pairing::new(lines_a, lines_b, params);
    for (ia, (la, sa)) in lines_a.iter().enumerate() {
        for (ib, (lb, sb)) in lines_b.iter().enumerate() {
            for (s, bucket) in per_scale.iter_mut().enumerate() {
                pairing.intervals_at_scale((ia, la, sa), (ib, lb, sb), s, counter, bucket);
            }
        }
    }
    let mut all = Vec::new();
    for mut bucket in per_scale {
        bucket.sort_by(by_prem);
        bucket.truncate(params.b_max);
        all.extend(bucket);
    }
    all.sort_by(by_prem);
    // The same interval found at several scales counts once.
    let mut seen = HashSet::new();
    all.retain(|c| {
        let la = lines_a[c.line_a].0;
        let lb = lines_b[c.line_b].0;
        seen.insert((
            c.line_a,
            c.line_b,
            la.wrap(c.a_start),
            lb.wrap(c.b_start),
            c.len,
            c.reversed,
        ))
    });
    all.truncate(params.b_max);
    with_transforms(&mut all, lines_a, lines_b);
    all.sort_by(by_prem);
    all
}

/// The ranking of matching intervals: smallest prem first, ties in a fixed order.
fn by_prem(x: &MatchingInterval, y: &MatchingInterval) -> std::cmp::Ordering {
    x.prem
        .total_cmp(&y.prem)
        .then(x.line_a.cmp(&y.line_a))
        .then(x.line_b.cmp(&y.line_b))
        .then(x.a_start.cmp(&y.a_start))
        .then(x.b_start.cmp(&y.b_start))
        .then(x.len.cmp(&y.len))
        .then(x.reversed.cmp(&y.reversed))
        .then(x.scale.cmp(&y.scale))
}

/// The kept intervals get their transform, and their error exactly as Horn's transform
/// gives it (the ranking agrees to ~1e-12 mm).
fn with_transforms(
    all: &mut [MatchingInterval],
    lines_a: &[(&FractureLine, &ScaleSpace)],
    lines_b: &[(&FractureLine, &ScaleSpace)],
) {
    let mut src: Vec<Point3<f64>> = Vec::new();
    let mut dst: Vec<Point3<f64>> = Vec::new();
    for c in all {
        let (la, lb) = (lines_a[c.line_a].0, lines_b[c.line_b].0);
        let dir: isize = if c.reversed { -1 } else { 1 };
        src.clear();
        dst.clear();
        for t in 0..=c.len as isize {
            dst.push(la.points[la.wrap(c.a_start + t)]);
            src.push(lb.points[lb.wrap(c.b_start + dir * t)]);
        }
        c.transform = horn(&src, &dst, None);
        c.rmse = rmse(&c.transform, &src, &dst);
        c.prem = c.rmse / c.len as f64;
    }
}

/// What the intervals of every pair of lines are gathered from: the directions b is
/// traversed in, and every line twice over (b's also backwards), so that an interval, at most
/// one lap, is a contiguous slice of them in the order it pairs its points (gathering its
/// points point by point was two fifths of the reduction's own time).
struct Pairing<'a> {
    params: &'a Params,
    dirs: &'static [isize],
    a_twice: Vec<Vec<Point3<f64>>>,
    b_twice_back: Vec<Vec<Point3<f64>>>,
    b_twice: Vec<Vec<Point3<f64>>>,
}

/// A line of one side with its index on that side and its scale space.
type IndexedLine<'l> = (usize, &'l FractureLine, &'l ScaleSpace);

impl<'a> Pairing<'a> {
    fn new(
        lines_a: &[(&FractureLine, &ScaleSpace)],
        lines_b: &[(&FractureLine, &ScaleSpace)],
        params: &'a Params,
    ) -> Pairing<'a> {
        let dirs: &'static [isize] = match params.orientation {
            Orientation::Consistent => &[-1],
            Orientation::BothDirections => &[-1, 1],
        };
        let twice_all = |lines: &[(&FractureLine, &ScaleSpace)], backwards: bool| {
            lines
                .iter()
                .map(|(l, _)| twice(&l.points, backwards))
                .collect::<Vec<_>>()
        };
        Pairing {
            params,
            dirs,
            a_twice: twice_all(lines_a, false),
            b_twice_back: twice_all(lines_b, true),
            b_twice: if dirs.contains(&1) {
                twice_all(lines_b, false)
            } else {
                Vec::new()
            },
        }
    }

    /// Every matching interval of lines `a` and `b` at scale `s` grown from a pair of
    /// curvature peaks of opposite sign, each once, into `bucket` with its alignment error
    /// (the transform follows for the kept ones only); `counter` counts them.
    fn intervals_at_scale(
        &self,
        (ia, la, sa): IndexedLine,
        (ib, lb, sb): IndexedLine,
        s: usize,
        counter: &mut u64,
        bucket: &mut Vec<MatchingInterval>,
    ) {
        let params = self.params;
        let (ka, kb) = (&sa.k[s], &sb.k[s]);
        // Membership only, never iterated: its per-process seed cannot reach a result.
        let mut seen: HashSet<(usize, usize, usize, bool)> = HashSet::new();
        for &dir in self.dirs {
            // Traversing b in the same direction as a flips the conormal sign vector.
            let sign_b = if dir == 1 && params.sign_vector == SignVector::Conormal {
                -1.0
            } else {
                1.0
            };
            for &u in &sa.peaks[s] {
                for &v in &sb.peaks[s] {
                    if ka[u] * sign_b * kb[v] >= 0.0 {
                        continue;
                    }
                    let (l1, l2) = grow(ka, kb, la, lb, u, v, dir, sign_b);
                    let len = l1 + l2;
                    if len < params.min_interval {
                        continue;
                    }
                    let a_start = u as isize - l1 as isize;
                    let b_start = v as isize - dir * l1 as isize;
                    let key = (la.wrap(a_start), lb.wrap(b_start), len, dir == -1);
                    if !seen.insert(key) {
                        continue;
                    }
                    // Position t pairs a's point a_start + t (wrapped) with b's
                    // b_start + dir t: from key.0 on in a twice over, from key.1 on in b
                    // twice over, or from (|b| - 1 - key.1) on backwards.
                    let dst_pts = &self.a_twice[ia][key.0..=key.0 + len];
                    let src_pts = if dir == -1 {
                        let k0 = lb.len() - 1 - key.1;
                        &self.b_twice_back[ib][k0..=k0 + len]
                    } else {
                        &self.b_twice[ib][key.1..=key.1 + len]
                    };
                    let e = aligned_rmse(src_pts, dst_pts);
                    *counter += 1;
                    bucket.push(MatchingInterval {
                        line_a: ia,
                        line_b: ib,
                        scale: s,
                        a_start,
                        b_start,
                        len,
                        reversed: dir == -1,
                        transform: Rigid::identity(),
                        prem: e / len as f64,
                        rmse: e,
                    });
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn open_line(n: usize) -> FractureLine {
        FractureLine {
            points: (0..n).map(|i| Point3::new(i as f64, 0.0, 0.0)).collect(),
            closed: false,
            outer_normal: vec![Vector3::z(); n],
            sign_vector: vec![Vector3::y(); n],
        }
    }

    #[test]
    fn interval_grows_to_the_first_failure_on_each_side() {
        let a = open_line(40);
        let b = open_line(40);
        // a: a bump of +1 around 20; b (read backwards from 25) the mirror image with -1.
        let mut ka = vec![0.0; 40];
        let mut kb = vec![0.0; 40];
        for t in -8isize..=8 {
            ka[(20 + t) as usize] = 1.0 - (t as f64).abs() * 0.05;
            kb[(25 - t) as usize] = -(1.0 - (t as f64).abs() * 0.05);
        }
        // Break the match at a offset -6 (backward) and +5 (forward).
        ka[14] = 5.0;
        ka[25] = -5.0;
        let (l1, l2) = grow(&ka, &kb, &a, &b, 20, 25, -1, 1.0);
        assert_eq!((l1, l2), (5, 4));
        // Open lines stop at their ends.
        let (l1, _) = grow(&vec![0.0; 40], &vec![0.0; 40], &a, &b, 2, 30, -1, 1.0);
        assert_eq!(l1, 0, "zero threshold never grows");
    }

    #[test]
    fn intervals_are_the_slices_of_the_lines_twice_over() {
        // What pairwise_reduction reads from `twice` is what indexing the line gives.
        for (n, closed) in [(7, true), (12, true), (9, false)] {
            let mut l = open_line(n);
            l.closed = closed;
            for (i, p) in l.points.iter_mut().enumerate() {
                p.y = (i * i) as f64;
            }
            let (fwd, back) = (twice(&l.points, false), twice(&l.points, true));
            for start in -(n as isize)..2 * n as isize {
                for len in 0..n - 1 {
                    for dir in [-1isize, 1] {
                        let inside = |t: isize| (0..n as isize).contains(&(start + dir * t));
                        if !closed && (!inside(0) || !inside(len as isize)) {
                            continue;
                        }
                        let w = l.wrap(start);
                        let got = if dir == -1 {
                            &back[n - 1 - w..=n - 1 - w + len]
                        } else {
                            &fwd[w..=w + len]
                        };
                        let want: Vec<_> = (0..=len as isize)
                            .map(|t| l.points[l.wrap(start + dir * t)])
                            .collect();
                        assert_eq!(got, &want[..], "n {n} start {start} len {len} dir {dir}");
                    }
                }
            }
        }
    }

    #[test]
    fn interval_on_loops_wraps_and_stays_below_the_shorter_loop() {
        let mut a = open_line(30);
        a.closed = true;
        let mut b = open_line(50);
        b.closed = true;
        let ka = vec![1.0; 30];
        let kb = vec![-1.0; 50];
        let (l1, l2) = grow(&ka, &kb, &a, &b, 3, 10, -1, 1.0);
        assert_eq!(l1 + l2, 29, "λ < min(|a|, |b|)");
    }
}
