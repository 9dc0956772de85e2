//! What a complete assembly explains and what it leaves open (beyond the paper): for every
//! fracture line point its partner on another fragment, and from that the matched frem, the
//! contact length, the gap across each contact and the stretches of line that nothing
//! explains.
//!
//! A point without a partner is not necessarily a bad fit: beside an annotation gap or across
//! crushed cortex the partner fragment's *surface* is still there, and beside a lost piece
//! there is nothing at all. Only the last kind is "unexplained" and means a missing piece.

use crate::assembly::{members_of, nearest_line_point_index, normals_agree, Members};
use crate::fragments::PreparedFragment;
use crate::geometry::Rigid;
use crate::result::{Contact, Stretch};
use nalgebra::Point3;

/// A line point without a partner is explained when another fragment's outer surface lies
/// within this distance (an annotation gap or bone loss beside it), mm.
pub const EXPLAINED_MM: f64 = 4.0;
/// Unexplained runs shorter than this are noise, mm.
pub const MIN_STRETCH_MM: f64 = 8.0;
/// Unexplained runs separated by at most this many explained points are one stretch.
const STRETCH_CLOSING: usize = 2;

/// Partner of one line point: the other fragment, the index of its line point, the distance.
#[derive(Debug, Clone, Copy)]
pub struct Partner {
    /// The other fragment (prepared index).
    pub fragment: usize,
    /// Index of its line point.
    pub index: usize,
    /// Distance, mm.
    pub distance: f64,
}

/// Per fragment and line point, the partner within `bound` mm whose outer normal agrees
/// (None: no partner). Non-members get empty vectors.
pub fn partners(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    bound: f64,
) -> Vec<Vec<Option<Partner>>> {
    let mut out = vec![Vec::new(); frags.len()];
    for f in members_of(members) {
        let others = members & !(1 << f);
        out[f] = frags[f]
            .line_points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let x = poses[f] * p;
                let (g, k, _, d) = nearest_line_point_index(frags, poses, others, &x, bound)?;
                (d <= bound && normals_agree(frags, poses, f, i, g, k)).then_some(Partner {
                    fragment: g,
                    index: k,
                    distance: d,
                })
            })
            .collect();
    }
    out
}

/// The summary of a complete assembly's contacts.
#[derive(Debug, Clone)]
pub struct ContactSummary {
    /// Mean partner distance over the partnered points (frem over the matched part), mm.
    pub frem_matched: f64,
    /// Partnered line, mm, counted on both sides and halved.
    pub contact_mm: f64,
    /// Per member (prepared index), line without a partner, mm.
    pub unmatched_mm: Vec<(usize, f64)>,
    /// Unexplained stretches: (fragment, line, first point index, last point index, length).
    pub stretches: Vec<(usize, usize, usize, usize, f64)>,
    /// Contacts between fragment pairs: (f, g, length mm, rms mm, gap mm).
    pub contacts: Vec<(usize, usize, f64, f64, f64)>,
}

impl ContactSummary {
    /// Total unexplained length, mm.
    pub fn unexplained_mm(&self) -> f64 {
        self.stretches.iter().map(|s| s.4).sum()
    }

    /// RMS partner distance over all contacts, weighted by their lengths, mm.
    pub fn rms(&self) -> f64 {
        let (mut sq, mut w) = (0.0, 0.0);
        for x in &self.contacts {
            sq += x.3 * x.3 * x.2;
            w += x.2;
        }
        if w > 0.0 {
            (sq / w).sqrt()
        } else {
            0.0
        }
    }
}

/// Analyse a complete assembly: partners within `dist` mm count as matched.
pub fn summarise(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    dist: f64,
    r_fl: f64,
) -> ContactSummary {
    let part = partners(frags, poses, members, dist);
    let mut sum = 0.0;
    let mut count = 0usize;
    let mut unmatched_mm = Vec::new();
    let mut stretches = Vec::new();
    // Per ordered pair: squared distances and signed offsets across the break.
    let n = frags.len();
    let mut pair: Vec<Vec<(f64, f64)>> = vec![Vec::new(); n * n];
    for f in members_of(members) {
        let others = members & !(1 << f);
        let mut unmatched = 0usize;
        let mut explained = vec![true; part[f].len()];
        for (i, p) in part[f].iter().enumerate() {
            match p {
                Some(p) => {
                    sum += p.distance;
                    count += 1;
                    let g = p.fragment;
                    let x = poses[f] * frags[f].line_points[i];
                    let y = poses[g] * frags[g].line_points[p.index];
                    // Across the break: g's conormal points away from g, towards f.
                    let v = poses[g] * frags[g].line_conormals[p.index];
                    pair[f * n + g].push((p.distance * p.distance, (x - y).dot(&v)));
                }
                None => {
                    unmatched += 1;
                    explained[i] =
                        near_surface(frags, poses, others, &(poses[f] * frags[f].line_points[i]));
                }
            }
        }
        unmatched_mm.push((f, unmatched as f64 * r_fl));
        for (line, (range, closed)) in frags[f].line_ranges.iter().enumerate() {
            for (a, b) in runs(&explained[range.clone()], *closed) {
                let len = (b + range.len() - a) % range.len().max(1) + 1;
                let mm = len as f64 * r_fl;
                if mm >= MIN_STRETCH_MM {
                    stretches.push((f, line, range.start + a, range.start + b, mm));
                }
            }
        }
    }
    let mut contacts = Vec::new();
    for f in members_of(members) {
        for g in members_of(members).filter(|&g| g > f) {
            let mut both: Vec<(f64, f64)> = pair[f * n + g].clone();
            both.extend_from_slice(&pair[g * n + f]);
            if both.len() < 5 {
                continue;
            }
            let rms = (both.iter().map(|x| x.0).sum::<f64>() / both.len() as f64).sqrt();
            let mut across: Vec<f64> = both.iter().map(|x| x.1).collect();
            across.sort_by(f64::total_cmp);
            let gap = across[across.len() / 2].max(0.0);
            contacts.push((f, g, both.len() as f64 * r_fl / 2.0, rms, gap));
        }
    }
    ContactSummary {
        frem_matched: if count == 0 {
            f64::INFINITY
        } else {
            sum / count as f64
        },
        contact_mm: count as f64 * r_fl / 2.0,
        unmatched_mm,
        stretches,
        contacts,
    }
}

/// Whether another member's outer surface lies within [`EXPLAINED_MM`] of the world point.
fn near_surface(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    others: Members,
    x: &Point3<f64>,
) -> bool {
    members_of(others).any(|g| {
        let local = poses[g].inverse_transform_point(x);
        frags[g]
            .sample_index
            .nearest(&local)
            .is_some_and(|(_, d)| d <= EXPLAINED_MM)
            || frags[g]
                .line_index
                .nearest(&local)
                .is_some_and(|(_, d)| d <= EXPLAINED_MM)
    })
}

/// Maximal runs of `false` in `explained` (indices, inclusive), runs separated by at most
/// [`STRETCH_CLOSING`] `true`s joined; on a loop a run may wrap (then end < start).
fn runs(explained: &[bool], closed: bool) -> Vec<(usize, usize)> {
    let n = explained.len();
    if n == 0 || explained.iter().all(|&e| e) {
        return Vec::new();
    }
    if explained.iter().all(|&e| !e) {
        return vec![(0, n - 1)];
    }
    // Close short explained gaps.
    let mut bad: Vec<bool> = explained.iter().map(|&e| !e).collect();
    let start = if closed {
        // Start scanning at an explained point so no run is cut by the seam.
        (0..n).find(|&i| explained[i]).unwrap_or(0)
    } else {
        0
    };
    let idx = |k: usize| (start + k) % n;
    let mut k = 0;
    let mut last_bad: Option<usize> = None;
    while k < n {
        if bad[idx(k)] {
            if let Some(l) = last_bad {
                if k - l - 1 <= STRETCH_CLOSING {
                    for j in l + 1..k {
                        bad[idx(j)] = true;
                    }
                }
            }
            last_bad = Some(k);
        }
        k += 1;
    }
    let mut out = Vec::new();
    let mut k = 0;
    while k < n {
        if bad[idx(k)] {
            let a = k;
            while k + 1 < n && bad[idx(k + 1)] {
                k += 1;
            }
            out.push((idx(a), idx(k)));
        }
        k += 1;
    }
    out
}

/// The stretches of a summary in the result's terms (input coordinates, fragment ids).
pub fn stretches_out(frags: &[PreparedFragment], summary: &ContactSummary) -> Vec<Stretch> {
    summary
        .stretches
        .iter()
        .map(|&(f, line, a, b, mm)| {
            let range = &frags[f].line_ranges[line].0;
            let len = if b >= a { b - a } else { b + range.len() - a };
            let mid = range.start + (a - range.start + len / 2) % range.len();
            let p = |i: usize| {
                let q = frags[f].line_points[i];
                [round2(q.x), round2(q.y), round2(q.z)]
            };
            Stretch {
                fragment: frags[f].id.clone(),
                line,
                length_mm: (mm * 10.0).round() / 10.0,
                start: p(a),
                middle: p(mid),
                end: p(b),
            }
        })
        .collect()
}

/// The contacts of a summary in the result's terms.
pub fn contacts_out(frags: &[PreparedFragment], summary: &ContactSummary) -> Vec<Contact> {
    summary
        .contacts
        .iter()
        .map(|&(f, g, len, rms, gap)| Contact {
            fragments: [frags[f].id.clone(), frags[g].id.clone()],
            length_mm: (len * 10.0).round() / 10.0,
            rms_mm: round2(rms),
            // What the refinement left open, on top of the band taken as lost on each side.
            gap_mm: round2(gap + frags[f].bone_loss_mm + frags[g].bone_loss_mm),
        })
        .collect()
}

fn round2(x: f64) -> f64 {
    (x * 100.0).round() / 100.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_join_short_gaps_and_wrap_on_loops() {
        let t = true;
        let f = false;
        // Open line: two bad runs separated by 2 good points join; a lone bad point stays.
        let e = [t, f, f, t, t, f, f, t, t, t, f, t];
        assert_eq!(runs(&e, false), vec![(1, 6), (10, 10)]);
        // Loop: a run across the seam is one run.
        let e = [f, f, t, t, t, t, f];
        assert_eq!(runs(&e, true), vec![(6, 1)]);
        assert!(runs(&[t, t, t], true).is_empty());
        assert_eq!(runs(&[f, f, f], false), vec![(0, 2)]);
    }
}
