//! The merged fracture line (section 2.6, steps 1-7): after a pairwise reduction, the matched
//! intervals are removed, the residual pieces joined by cubic bridges sampled at r_fl, and the
//! shortest path (Dijkstra) through the directed graph of each point to every following point
//! within r_graph = 1.5 r_fl gives one loop along the outer boundary of the union.

use crate::fracture_line::FractureLine;
use crate::geometry::PointIndex;
use crate::matching::MatchingInterval;
use crate::params::{Params, SignVector};
use nalgebra::{Point3, Vector3};
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// The merge graph (steps 6-7) links each point to every following point within this many
/// r_fl: the next point of either line (about r_fl away) with room to spare, where the two
/// lines' points interleave unevenly.
const GRAPH_RADIUS_FACTOR: f64 = 1.5;

/// A merged line of fewer resampled points carries no curvature worth matching.
const MIN_MERGED_POINTS: usize = 10;

/// A point of the sequence to be merged, with the attributes it carries.
#[derive(Clone, Copy)]
struct Node {
    p: Point3<f64>,
    n: Vector3<f64>,
    v: Vector3<f64>,
}

/// The lines of side A and side B (B already in its own frame) after the reduction `c`,
/// all expressed in A's frame: every line not involved, plus the merge of the two matched
/// lines (one loop when both are loops, the residual pieces otherwise).
pub fn merge_lines(
    lines_a: &[FractureLine],
    lines_b: &[FractureLine],
    c: &MatchingInterval,
    params: &Params,
) -> Vec<FractureLine> {
    let mut out: Vec<FractureLine> = Vec::new();
    for (i, l) in lines_a.iter().enumerate() {
        if i != c.line_a {
            out.push(l.clone());
        }
    }
    for (i, l) in lines_b.iter().enumerate() {
        if i != c.line_b {
            out.push(l.transformed(&c.transform));
        }
    }
    let la = &lines_a[c.line_a];
    let lb = lines_b[c.line_b].transformed(&c.transform);
    out.extend(merge_pair(la, &lb, c, params));
    out
}

/// Nodes of `line` at the given indices.
fn nodes(line: &FractureLine, idx: impl Iterator<Item = usize>) -> Vec<Node> {
    idx.map(|i| Node {
        p: line.points[i],
        n: line.outer_normal[i],
        v: line.sign_vector[i],
    })
    .collect()
}

/// Steps 2-7 for one pair of matched lines (b already transformed into a's frame).
fn merge_pair(
    a: &FractureLine,
    b: &FractureLine,
    c: &MatchingInterval,
    params: &Params,
) -> Vec<FractureLine> {
    let (na, nb, lam) = (a.len() as isize, b.len() as isize, c.len as isize);
    let dir: isize = if c.reversed { -1 } else { 1 };
    if !(a.closed && b.closed) {
        // Open lines leave open residual pieces; no loop can be closed.
        let mut pieces = residual_pieces(a, (0..=lam).map(|t| a.wrap(c.a_start + t)).collect());
        pieces.extend(residual_pieces(
            b,
            (0..=lam).map(|t| b.wrap(c.b_start + dir * t)).collect(),
        ));
        return pieces;
    }
    // Step 2-3: residual arcs, in merged order.
    let a_res = nodes(a, (1..na - lam).map(|k| a.wrap(c.a_start + lam + k)));
    let b_res = nodes(b, (1..nb - lam).map(|k| b.wrap(c.b_start - dir * k)));
    if a_res.len() + b_res.len() < 10 {
        return Vec::new();
    }
    // Step 4: cubic bridges between the ends.
    let bridge1 = bridge(&a_res, &b_res, params.r_fl);
    let bridge2 = bridge(&b_res, &a_res, params.r_fl);
    // Step 5: p_merge, the residual point of a farthest from b's residual.
    let b_index = PointIndex::new(&b_res.iter().map(|x| x.p).collect::<Vec<_>>());
    let start = if a_res.is_empty() {
        0
    } else {
        let mut best = (0usize, f64::NEG_INFINITY);
        for (k, x) in a_res.iter().enumerate() {
            let d = b_index.nearest(&x.p).map_or(f64::INFINITY, |(_, d)| d);
            if d > best.1 {
                best = (k, d);
            }
        }
        best.0
    };
    let mut seq: Vec<Node> =
        Vec::with_capacity(a_res.len() + b_res.len() + bridge1.len() + bridge2.len());
    seq.extend_from_slice(&a_res[start..]);
    seq.extend_from_slice(&bridge1);
    seq.extend_from_slice(&b_res);
    seq.extend_from_slice(&bridge2);
    seq.extend_from_slice(&a_res[..start]);
    // Steps 6-7: directed graph to every following point within r_graph, shortest path.
    let r_graph = GRAPH_RADIUS_FACTOR * params.r_fl;
    let path = shortest_path(&seq, r_graph);
    let merged: Vec<Node> = path.into_iter().map(|i| seq[i]).collect();
    let line = resample_nodes(&merged, params);
    if line.len() < MIN_MERGED_POINTS {
        return Vec::new();
    }
    vec![line]
}

/// Open residual pieces of `line` once the interval indices are removed.
fn residual_pieces(line: &FractureLine, removed: Vec<usize>) -> Vec<FractureLine> {
    let n = line.len();
    let mut gone = vec![false; n];
    for i in removed {
        gone[i] = true;
    }
    let mut pieces = Vec::new();
    // Start right after a removed point so a loop's residual comes out as one piece.
    let first = if line.closed {
        (0..n).find(|&i| gone[i]).map_or(0, |i| (i + 1) % n)
    } else {
        0
    };
    let mut cur: Vec<usize> = Vec::new();
    for k in 0..n {
        let i = (first + k) % n;
        if gone[i] {
            if cur.len() >= 5 {
                pieces.push(std::mem::take(&mut cur));
            }
            cur.clear();
        } else {
            cur.push(i);
        }
    }
    if cur.len() >= 5 {
        pieces.push(cur);
    }
    pieces
        .into_iter()
        .map(|idx| FractureLine {
            points: idx.iter().map(|&i| line.points[i]).collect(),
            closed: false,
            outer_normal: idx.iter().map(|&i| line.outer_normal[i]).collect(),
            sign_vector: idx.iter().map(|&i| line.sign_vector[i]).collect(),
        })
        .collect()
}

/// Cubic Hermite bridge from the end of `from` to the start of `to`, sampled at about
/// `spacing` (end points excluded).
fn bridge(from: &[Node], to: &[Node], spacing: f64) -> Vec<Node> {
    let (Some(p0), Some(p1)) = (from.last(), to.first()) else {
        return Vec::new();
    };
    let dist = (p1.p - p0.p).norm();
    let count = (dist / spacing).ceil() as usize;
    if count <= 1 {
        return Vec::new();
    }
    let t0 = if from.len() >= 2 {
        (p0.p - from[from.len() - 2].p)
            .try_normalize(1e-12)
            .unwrap_or_else(Vector3::zeros)
    } else {
        Vector3::zeros()
    } * dist;
    let t1 = if to.len() >= 2 {
        (to[1].p - p1.p)
            .try_normalize(1e-12)
            .unwrap_or_else(Vector3::zeros)
    } else {
        Vector3::zeros()
    } * dist;
    (1..count)
        .map(|k| {
            let s = k as f64 / count as f64;
            let (s2, s3) = (s * s, s * s * s);
            let h00 = 2.0 * s3 - 3.0 * s2 + 1.0;
            let h10 = s3 - 2.0 * s2 + s;
            let h01 = -2.0 * s3 + 3.0 * s2;
            let h11 = s3 - s2;
            let p = p0.p.coords * h00 + t0 * h10 + p1.p.coords * h01 + t1 * h11;
            let lerp = |a: Vector3<f64>, b: Vector3<f64>| {
                (a * (1.0 - s) + b * s).try_normalize(1e-12).unwrap_or(a)
            };
            Node {
                p: Point3::from(p),
                n: lerp(p0.n, p1.n),
                v: lerp(p0.v, p1.v),
            }
        })
        .collect()
}

/// Dijkstra from the first to the last node over edges i -> j (i < j <= i + n/2) with
/// |p_j - p_i| <= r_graph; consecutive nodes are always joined so a path exists. Returns
/// node indices.
fn shortest_path(seq: &[Node], r_graph: f64) -> Vec<usize> {
    let n = seq.len();
    if n == 0 {
        return Vec::new();
    }
    let index = PointIndex::new(&seq.iter().map(|x| x.p).collect::<Vec<_>>());
    let mut adj: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
    for (i, edges) in adj.iter_mut().enumerate() {
        // A jump over more than half the loop would close it early (the last node is next to
        // p_merge); the dead ends that jumps are for are far shorter.
        let mut near: Vec<usize> = index
            .within(&seq[i].p, r_graph)
            .into_iter()
            .filter(|&j| j > i && j - i <= n / 2)
            .collect();
        if i + 1 < n && !near.contains(&(i + 1)) {
            near.push(i + 1);
        }
        near.sort_unstable();
        edges.extend(near.into_iter().map(|j| (j, (seq[j].p - seq[i].p).norm())));
    }
    let mut dist = vec![f64::INFINITY; n];
    let mut prev = vec![usize::MAX; n];
    dist[0] = 0.0;
    // Distances as ordered bits: non-negative f64 order equals their bit pattern order.
    let mut heap = BinaryHeap::new();
    heap.push(Reverse((0u64, 0usize)));
    while let Some(Reverse((dbits, i))) = heap.pop() {
        let d = f64::from_bits(dbits);
        if d > dist[i] {
            continue;
        }
        if i == n - 1 {
            break;
        }
        for &(j, w) in &adj[i] {
            let nd = d + w;
            if nd < dist[j] {
                dist[j] = nd;
                prev[j] = i;
                heap.push(Reverse((nd.to_bits(), j)));
            }
        }
    }
    let mut path = vec![n - 1];
    let mut cur = n - 1;
    while cur != 0 && prev[cur] != usize::MAX {
        cur = prev[cur];
        path.push(cur);
    }
    path.reverse();
    path
}

/// Resample a closed node sequence at r_fl along its length (the scale space assumes equal
/// spacing), carrying normals from the nearer node.
fn resample_nodes(nodes: &[Node], params: &Params) -> FractureLine {
    let n = nodes.len();
    let mut s = vec![0.0; n + 1];
    for i in 0..n {
        s[i + 1] = s[i] + (nodes[(i + 1) % n].p - nodes[i].p).norm();
    }
    let total = s[n];
    let count = ((total / params.r_fl).round() as usize).max(3);
    let step = total / count as f64;
    let mut line = FractureLine {
        points: Vec::with_capacity(count),
        closed: true,
        outer_normal: Vec::with_capacity(count),
        sign_vector: Vec::with_capacity(count),
    };
    let mut j = 0;
    for k in 0..count {
        let target = k as f64 * step;
        while j + 1 < n && s[j + 1] < target {
            j += 1;
        }
        let (a, b) = (&nodes[j], &nodes[(j + 1) % n]);
        let seg = s[j + 1] - s[j];
        let f = if seg > 0.0 {
            ((target - s[j]) / seg).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let near = if f < 0.5 { a } else { b };
        line.points.push(a.p + (b.p - a.p) * f);
        line.outer_normal.push(near.n);
        line.sign_vector.push(near.v);
    }
    if params.sign_vector == SignVector::Conormal {
        line.recompute_conormal();
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::horn;

    /// Two half-discs sharing a wavy diameter: lines of the upper and lower halves, each
    /// counter-clockwise (fragment on the left) seen from +z.
    fn half_disc_lines() -> (FractureLine, FractureLine) {
        let r = 20.0;
        let wave = |x: f64| 2.0 * (x / 4.0).sin();
        let mut up = Vec::new();
        // Upper: along the wavy diameter from left to right... fragment above is on the left
        // when walking from +x to -x; so: arc from +x over the top to -x, then the diameter back.
        let arc = |from: f64, to: f64, out: &mut Vec<Point3<f64>>| {
            let steps = ((to - from).abs() * r).round() as usize;
            for k in 0..steps {
                let t = from + (to - from) * k as f64 / steps as f64;
                out.push(Point3::new(r * t.cos(), r * t.sin(), 0.0));
            }
        };
        arc(0.0, std::f64::consts::PI, &mut up);
        for k in 0..40 {
            let x = -r + k as f64;
            up.push(Point3::new(x, wave(x), 0.0));
        }
        let mut down = Vec::new();
        arc(std::f64::consts::PI, std::f64::consts::TAU, &mut down);
        for k in 0..40 {
            let x = r - k as f64;
            down.push(Point3::new(x, wave(x), 0.0));
        }
        let mk = |points: Vec<Point3<f64>>| {
            let n = points.len();
            let mut l = FractureLine {
                points,
                closed: true,
                outer_normal: vec![Vector3::z(); n],
                sign_vector: vec![Vector3::zeros(); n],
            };
            l.recompute_conormal();
            l
        };
        (mk(up), mk(down))
    }

    #[test]
    fn merged_line_is_one_loop_with_about_r_fl_spacing() {
        let (a, b) = half_disc_lines();
        let params = Params::default();
        // The shared diameter: a's indices [na-40, na) run -x..+x; b's [nb-40, nb) run +x..-x.
        let (na, nb) = (a.len() as isize, b.len() as isize);
        let lam = 30usize;
        let a_start = na - 35;
        // a(a_start + t) has x = -15 + t; b index with the same x: nb - 40 + (20 - x).
        let b_start = nb - 40 + 35;
        let src: Vec<_> = (0..=lam as isize)
            .map(|t| b.points[b.wrap(b_start - t)])
            .collect();
        let dst: Vec<_> = (0..=lam as isize)
            .map(|t| a.points[a.wrap(a_start + t)])
            .collect();
        let tr = horn(&src, &dst, None);
        assert!(tr.translation.vector.norm() < 1e-9, "identity expected");
        let c = MatchingInterval {
            line_a: 0,
            line_b: 0,
            scale: 0,
            a_start,
            b_start,
            len: lam,
            reversed: true,
            transform: tr,
            prem: 0.0,
            rmse: 0.0,
        };
        let merged = merge_lines(
            std::slice::from_ref(&a),
            std::slice::from_ref(&b),
            &c,
            &params,
        );
        assert_eq!(merged.len(), 1, "one merged loop");
        let m = &merged[0];
        assert!(m.closed);
        let circumference = std::f64::consts::TAU * 20.0;
        let len: f64 = (0..m.len())
            .map(|i| (m.points[(i + 1) % m.len()] - m.points[i]).norm())
            .sum();
        // The union is the disc: its boundary is the circle; the shared diameter is gone.
        assert!(
            (len - circumference).abs() < 4.0,
            "merged length {len} vs {circumference}"
        );
        for i in 0..m.len() {
            let d = (m.points[(i + 1) % m.len()] - m.points[i]).norm();
            assert!((d - 1.0).abs() < 0.05, "spacing {d}");
            assert!(
                (m.points[i].coords.norm() - 20.0).abs() < 1.0,
                "point off the circle: {}",
                m.points[i]
            );
        }
    }
}
