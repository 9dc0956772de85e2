//! The reconstruction search (section 2.7): every merge order, pairwise reductions of merged
//! fragments, and the ranking of complete assemblies.
//!
//! Two modes (docs/method.md):
//! - `subsets` (default): dynamic programming over fragment subsets. A partial assembly depends
//!   only on which fragments it holds and their poses, so each subset keeps its best
//!   `subset_beam` assemblies, built from every split into two smaller subsets; every merge
//!   tree is covered and shared work is done once. Candidates are ranked by contact (mm of
//!   fracture line with a partner within 2 mm), deduplicated by pose, refined over their
//!   contacts and pruned when fragments interpenetrate.
//! - `exhaustive`: the paper's enumeration of every binary merge tree with `b_max` candidates
//!   per reduction, complete assemblies ranked by frem (Eq. 6).

use crate::assembly::{
    contact_score, frem, frem_estimate, interpenetration, members_of, pose_difference,
    total_contact, Assembly, Members,
};
use crate::fragments::PreparedFragment;
use crate::geometry::Rigid;
use crate::matching::{pairwise_reduction, MatchingInterval};
use crate::merge::merge_lines;
use crate::params::{Params, SearchMode};
use crate::progress::{CancelToken, ProgressSink, Stage};
use crate::refine::refine;
use crate::scale_space::ScaleSpace;
use crate::EngineError;
use rayon::prelude::*;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};

/// The frem estimate that ranks the leaves first reads every this many line point...
const ESTIMATE_STRIDE: usize = 4;
/// ...and caps each distance at this many mm (a far point says only "not in contact").
const ESTIMATE_CAP_MM: f64 = 10.0;

/// Contact tolerance of the assembly score, mm.
const CONTACT_TAU: f64 = 2.0;
/// In splits where both sides hold several fragments, only this many of each side's best
/// assemblies are combined (the product grows quadratically).
const PRODUCT_BEAM: usize = 4;
/// Candidates are first ranked on every PRESCORE_STEP-th line point (most are far off).
const PRESCORE_STEP: usize = 3;
/// Refinement iterations for partial assemblies.
const PARTIAL_REFINE_ITERATIONS: usize = 6;
/// Trimming distance the partial refinement starts from, mm: contacts farther apart than
/// this are left out of its first iteration.
const PARTIAL_REFINE_START_TRIM_MM: f64 = 4.0;
/// Leaves of the exhaustive search whose exact frem is computed after the estimate.
const EXACT_FREM_LEAVES: usize = 200;
/// Two partial assemblies are duplicates when every fragment agrees within these.
const DEDUP_MM: f64 = 1.5;
const DEDUP_DEG: f64 = 3.0;

/// Counts work units and forwards them to the caller's sink.
pub struct Tracker<'a> {
    sink: &'a dyn ProgressSink,
    done: AtomicU64,
    total: u64,
}

impl<'a> Tracker<'a> {
    /// Start tracking `total` units.
    pub fn new(sink: &'a dyn ProgressSink, total: u64) -> Self {
        sink.start(total);
        Tracker {
            sink,
            done: AtomicU64::new(0),
            total,
        }
    }
    /// One unit of `stage` done.
    pub fn step(&self, stage: Stage) {
        let d = self.done.fetch_add(1, Ordering::SeqCst) + 1;
        self.sink.advance(d.min(self.total), self.total, stage);
    }
    /// Report the remaining units of a stage as done (work that turned out unnecessary).
    pub fn finish_to(&self, target: u64, stage: Stage) {
        while self.done.load(Ordering::SeqCst) < target.min(self.total) {
            self.step(stage);
        }
    }
    /// Units done so far.
    pub fn done(&self) -> u64 {
        self.done.load(Ordering::SeqCst)
    }
}

/// Number of search work units for `n` fragments in `mode`, known before the search starts.
pub fn search_units(n: usize, mode: SearchMode) -> u64 {
    match mode {
        // One unit per (subset, split).
        SearchMode::Subsets => {
            let mut u = 0u64;
            for s in 1u32..(1 << n) {
                let k = s.count_ones();
                if k >= 2 {
                    u += (1u64 << (k - 1)) - 1;
                }
            }
            u
        }
        // One unit per merge tree.
        SearchMode::Exhaustive => (1..n).map(|k| 2 * k as u64 - 1).product::<u64>().max(1),
    }
}

/// How many subsets of each size the subset search keeps: all up to 5 fragments (the search
/// is exact over merge orders there), `subsets_per_size` (or 4n when 0) beyond.
fn subsets_kept(n: usize, params: &Params) -> usize {
    if n <= 5 {
        usize::MAX
    } else if params.subsets_per_size > 0 {
        params.subsets_per_size
    } else {
        4 * n
    }
}

/// What the search found.
pub struct SearchOutput {
    /// Complete assemblies, best first by the mode's ranking (not yet refined).
    pub complete: Vec<Assembly>,
    /// Pairwise reductions evaluated.
    pub reductions: u64,
    /// Merged lines computed.
    pub merges: u64,
    /// The subset search's best partial assemblies by subset (empty for `exhaustive`), for
    /// [`complete_with`]. Looked up by subset, never iterated (a hash map's order differs per
    /// process).
    pub partial: HashMap<Members, Vec<Assembly>>,
}

fn singleton(frags: &[PreparedFragment], i: usize) -> Assembly {
    Assembly {
        members: 1 << i,
        poses: vec![Rigid::identity(); frags.len()],
        lines: frags[i].lines.clone(),
        spaces: frags[i].spaces.clone(),
        tree: frags[i].id.clone(),
        score: 0.0,
    }
}

fn lines_of(a: &Assembly) -> Vec<(&crate::fracture_line::FractureLine, &ScaleSpace)> {
    a.lines.iter().zip(a.spaces.iter()).collect()
}

/// Poses after reducing b onto a with transform `t` (b's frame to a's).
fn combined_poses(a: &Assembly, b: &Assembly, t: &Rigid) -> Vec<Rigid> {
    let mut poses = a.poses.clone();
    for f in members_of(b.members) {
        poses[f] = t * b.poses[f];
    }
    poses
}

/// Whether two assemblies of the same members agree on every pose.
fn same_poses(
    frags: &[PreparedFragment],
    members: Members,
    p: &[Rigid],
    q: &[Rigid],
    mm: f64,
    deg: f64,
) -> bool {
    members_of(members).all(|f| {
        // The rotation first: it is one quaternion product, the displacement a pass over the
        // line points, and most pairs already differ in rotation.
        if (p[f].rotation.inverse() * q[f].rotation)
            .angle()
            .to_degrees()
            > deg
        {
            return false;
        }
        let (d, r) = pose_difference(&frags[f], &p[f], &q[f]);
        d <= mm && r <= deg
    })
}

/// A candidate assembly before its merged lines are computed.
struct Candidate {
    poses: Vec<Rigid>,
    score: f64,
    tree: String,
    /// The assemblies and the interval it came from, for the merged line.
    a: usize,
    b: usize,
    split: (Members, Members),
    interval: MatchingInterval,
}

/// Run the search.
pub fn search(
    frags: &[PreparedFragment],
    params: &Params,
    tracker: &Tracker,
    cancel: &CancelToken,
) -> Result<SearchOutput, EngineError> {
    match params.search {
        SearchMode::Subsets => search_subsets(frags, params, tracker, cancel),
        SearchMode::Exhaustive => search_exhaustive(frags, params, tracker, cancel),
    }
}

fn search_subsets(
    frags: &[PreparedFragment],
    params: &Params,
    tracker: &Tracker,
    cancel: &CancelToken,
) -> Result<SearchOutput, EngineError> {
    let n = frags.len();
    let full: Members = (1 << n) - 1;
    let mut best: HashMap<Members, Vec<Assembly>> = HashMap::new();
    for i in 0..n {
        best.insert(1 << i, vec![singleton(frags, i)]);
    }
    let reductions = AtomicU64::new(0);
    let merges = AtomicU64::new(0);
    for size in 2..=n as u32 {
        let subsets: Vec<Members> = (1..=full).filter(|s| s.count_ones() == size).collect();
        let built: Vec<Result<(Members, Vec<Assembly>), EngineError>> = subsets
            .par_iter()
            .map(|&s| {
                let out = build_subset(
                    frags,
                    params,
                    &best,
                    s,
                    s == full,
                    tracker,
                    cancel,
                    &reductions,
                    &merges,
                    None,
                )?;
                Ok((s, out))
            })
            .collect();
        let mut level: Vec<(Members, Vec<Assembly>)> = Vec::with_capacity(built.len());
        for r in built {
            let (s, v) = r?;
            if !v.is_empty() {
                level.push((s, v));
            }
        }
        // Comminuted cases: keep only the best-connected subsets of each size (beyond the
        // paper). A subset of fragments that really touch has far more contact than one whose
        // members were forced together, so the correct partial assemblies survive, and the
        // number of subsets (2^n) stops driving the time.
        let keep = subsets_kept(n, params);
        if (size as usize) < n && level.len() > keep {
            level.sort_by(|x, y| {
                let (sx, sy) = (x.1[0].score, y.1[0].score);
                sy.total_cmp(&sx).then(x.0.cmp(&y.0))
            });
            level.truncate(keep);
        }
        best.extend(level);
    }
    Ok(SearchOutput {
        complete: best.remove(&full).unwrap_or_default(),
        reductions: reductions.into_inner(),
        merges: merges.into_inner(),
        partial: best,
    })
}

/// Complete assemblies that add fragment `f`, as prepared in `frags` (its other side), to the
/// best assemblies of all the others that the subset search kept in `partial`: the last level
/// of the search again, for that one split (no partial assemblies). Nothing complete when
/// `partial` lacks them.
pub fn complete_with(
    frags: &[PreparedFragment],
    params: &Params,
    partial: &HashMap<Members, Vec<Assembly>>,
    f: usize,
    cancel: &CancelToken,
) -> Result<SearchOutput, EngineError> {
    let full: Members = (1 << frags.len()) - 1;
    let rest = full & !(1 << f);
    let Some(others) = partial.get(&rest) else {
        return Ok(SearchOutput {
            complete: Vec::new(),
            reductions: 0,
            merges: 0,
            partial: HashMap::new(),
        });
    };
    let mut best: HashMap<Members, Vec<Assembly>> = HashMap::new();
    best.insert(rest, others.clone());
    best.insert(1 << f, vec![singleton(frags, f)]);
    let split = if rest & 1 != 0 {
        (rest, 1 << f)
    } else {
        (1 << f, rest)
    };
    let quiet = Tracker::new(&crate::progress::NoProgress, 0);
    let (reductions, merges) = (AtomicU64::new(0), AtomicU64::new(0));
    let complete = build_subset(
        frags,
        params,
        &best,
        full,
        true,
        &quiet,
        cancel,
        &reductions,
        &merges,
        Some(split),
    )?;
    Ok(SearchOutput {
        complete,
        reductions: reductions.into_inner(),
        merges: merges.into_inner(),
        partial: HashMap::new(),
    })
}

#[allow(clippy::too_many_arguments)]
fn build_subset(
    frags: &[PreparedFragment],
    params: &Params,
    best: &HashMap<Members, Vec<Assembly>>,
    s: Members,
    complete: bool,
    tracker: &Tracker,
    cancel: &CancelToken,
    reductions: &AtomicU64,
    merges: &AtomicU64,
    only: Option<(Members, Members)>,
) -> Result<Vec<Assembly>, EngineError> {
    let splits = match only {
        Some(split) => vec![split],
        None => splits_of(s),
    };
    // Splits, and below the refinement of the shortlist, run in parallel: the complete set
    // is one subset of its level, and it would otherwise hold one core while the other
    // idles. Results are collected in split order, so the candidates are the same.
    let per_split: Vec<Vec<Candidate>> = splits
        .par_iter()
        .map(|&(am, bm)| {
            if cancel.is_cancelled() {
                return Err(EngineError::Cancelled);
            }
            let candidates = split_candidates(frags, params, best, (am, bm), reductions);
            tracker.step(Stage::Search);
            Ok(candidates)
        })
        .collect::<Result<_, EngineError>>()?;
    let mut candidates: Vec<Candidate> = per_split.into_iter().flatten().collect();
    sort_candidates(&mut candidates);
    // Deduplicate, then refine and prune the most promising ones.
    let keep = params.subset_beam * if complete { 3 } else { 2 };
    let shortlisted = distinct(frags, s, candidates, keep);
    let mut refined = refine_shortlist(frags, params, s, shortlisted, cancel)?;
    sort_candidates(&mut refined);
    let limit = if complete {
        params.subset_beam * 2
    } else {
        params.subset_beam
    };
    let kept = distinct(frags, s, refined, limit);
    Ok(kept
        .into_par_iter()
        .map(|c| assembled(params, best, s, complete, c, merges))
        .collect())
}

/// Every split of `s` into A ∪ B with A holding the lowest member, each unordered split once,
/// in order.
fn splits_of(s: Members) -> Vec<(Members, Members)> {
    let low = s & s.wrapping_neg();
    let mut splits = Vec::new();
    let mut a_set = (s - 1) & s;
    while a_set > 0 {
        if a_set & low != 0 {
            splits.push((a_set, s & !a_set));
        }
        a_set = (a_set - 1) & s;
    }
    splits.sort_unstable();
    splits
}

/// The candidate merges of the best assemblies of A and of B (section 3.4's pairwise
/// reduction of their lines), each prescored by its contact; the reductions made are added
/// to `reductions`.
fn split_candidates(
    frags: &[PreparedFragment],
    params: &Params,
    best: &HashMap<Members, Vec<Assembly>>,
    (am, bm): (Members, Members),
    reductions: &AtomicU64,
) -> Vec<Candidate> {
    let mut candidates: Vec<Candidate> = Vec::new();
    let (Some(av), Some(bv)) = (best.get(&am), best.get(&bm)) else {
        return candidates;
    };
    let product = am.count_ones() > 1 && bm.count_ones() > 1;
    let (ka, kb) = if product {
        (av.len().min(PRODUCT_BEAM), bv.len().min(PRODUCT_BEAM))
    } else {
        (av.len(), bv.len())
    };
    for (ia, a) in av.iter().enumerate().take(ka) {
        for (ib, b) in bv.iter().enumerate().take(kb) {
            let mut count = 0u64;
            let cands = pairwise_reduction(&lines_of(a), &lines_of(b), params, &mut count);
            reductions.fetch_add(count, Ordering::Relaxed);
            for c in cands {
                let poses = combined_poses(a, b, &c.transform);
                let score = a.score
                    + b.score
                    + contact_score(
                        frags,
                        &poses,
                        am,
                        bm,
                        CONTACT_TAU,
                        params.r_fl,
                        PRESCORE_STEP,
                    );
                candidates.push(Candidate {
                    poses,
                    score,
                    tree: format!("({},{})", a.tree, b.tree),
                    a: ia,
                    b: ib,
                    split: (am, bm),
                    interval: c,
                });
            }
        }
    }
    candidates
}

/// The shortlisted candidates of subset `s` refined (with the lowest member fixed), those
/// that interpenetrate beyond the tolerance dropped, and each rescored by its total contact.
fn refine_shortlist(
    frags: &[PreparedFragment],
    params: &Params,
    s: Members,
    shortlisted: Vec<Candidate>,
    cancel: &CancelToken,
) -> Result<Vec<Candidate>, EngineError> {
    let anchor = (s & s.wrapping_neg()).trailing_zeros() as usize;
    let refined: Vec<Option<Candidate>> = shortlisted
        .into_par_iter()
        .map(|mut c| {
            if cancel.is_cancelled() {
                return Err(EngineError::Cancelled);
            }
            if params.refine {
                refine(
                    frags,
                    &mut c.poses,
                    s,
                    anchor,
                    PARTIAL_REFINE_ITERATIONS,
                    PARTIAL_REFINE_START_TRIM_MM,
                );
            }
            if params.interpenetration_pruning
                && interpenetration(frags, &c.poses, c.split.0, c.split.1)
                    > params.interpenetration_tolerance
            {
                return Ok(None);
            }
            c.score = total_contact(frags, &c.poses, s, CONTACT_TAU, params.r_fl);
            Ok(Some(c))
        })
        .collect::<Result<_, EngineError>>()?;
    Ok(refined.into_iter().flatten().collect())
}

/// A kept candidate as an assembly of `s`: a partial one carries the merged lines of its two
/// halves (section 3.5) and their scale spaces for the next level; a complete one needs none.
fn assembled(
    params: &Params,
    best: &HashMap<Members, Vec<Assembly>>,
    s: Members,
    complete: bool,
    c: Candidate,
    merges: &AtomicU64,
) -> Assembly {
    let (am, bm) = c.split;
    let (lines, spaces) = if complete {
        (Vec::new(), Vec::new())
    } else {
        let a = &best[&am][c.a];
        let b = &best[&bm][c.b];
        // b's frame to the assembly frame, after refinement.
        let b_low = (bm & bm.wrapping_neg()).trailing_zeros() as usize;
        let t = c.poses[b_low] * b.poses[b_low].inverse();
        let mut interval = c.interval.clone();
        interval.transform = t;
        let lines = merge_lines(&a.lines, &b.lines, &interval, params);
        merges.fetch_add(1, Ordering::Relaxed);
        let spaces = lines.iter().map(|l| ScaleSpace::new(l, params)).collect();
        (lines, spaces)
    };
    Assembly {
        members: s,
        poses: c.poses,
        lines,
        spaces,
        tree: c.tree,
        score: c.score,
    }
}

/// The first `limit` candidates (in their order) whose poses differ from every one kept.
fn distinct(
    frags: &[PreparedFragment],
    s: Members,
    sorted: Vec<Candidate>,
    limit: usize,
) -> Vec<Candidate> {
    let mut kept: Vec<Candidate> = Vec::new();
    for c in sorted {
        if kept.len() >= limit {
            break;
        }
        if !kept
            .iter()
            .any(|k| same_poses(frags, s, &k.poses, &c.poses, DEDUP_MM, DEDUP_DEG))
        {
            kept.push(c);
        }
    }
    kept
}

fn sort_candidates(c: &mut [Candidate]) {
    c.sort_by(|x, y| {
        y.score
            .total_cmp(&x.score)
            .then_with(|| x.tree.cmp(&y.tree))
            .then(x.interval.prem.total_cmp(&y.interval.prem))
            .then(x.interval.a_start.cmp(&y.interval.a_start))
            .then(x.interval.b_start.cmp(&y.interval.b_start))
    });
}

/// A binary merge tree over fragment indices.
#[derive(Clone, Debug)]
enum Tree {
    Leaf(usize),
    Node(Box<Tree>, Box<Tree>),
}

impl Tree {
    fn key(&self) -> String {
        match self {
            Tree::Leaf(i) => i.to_string(),
            Tree::Node(a, b) => format!("({},{})", a.key(), b.key()),
        }
    }
}

/// Every binary merge tree (unordered children) over the members of `s`: (2k-3)!! of them.
fn trees(s: Members) -> Vec<Tree> {
    if s.count_ones() == 1 {
        return vec![Tree::Leaf(s.trailing_zeros() as usize)];
    }
    let low = s & s.wrapping_neg();
    let mut out = Vec::new();
    let mut a = (s - 1) & s;
    let mut splits = Vec::new();
    while a > 0 {
        if a & low != 0 {
            splits.push(a);
        }
        a = (a - 1) & s;
    }
    splits.sort_unstable();
    for a in splits {
        for l in trees(a) {
            for r in trees(s & !a) {
                out.push(Tree::Node(Box::new(l.clone()), Box::new(r)));
            }
        }
    }
    out
}

fn search_exhaustive(
    frags: &[PreparedFragment],
    params: &Params,
    tracker: &Tracker,
    cancel: &CancelToken,
) -> Result<SearchOutput, EngineError> {
    let n = frags.len();
    let full: Members = (1 << n) - 1;
    let reductions = AtomicU64::new(0);
    let merges = AtomicU64::new(0);
    // Subtrees shared between merge orders give identical assemblies: computed once.
    let mut memo: HashMap<String, std::sync::Arc<Vec<Assembly>>> = HashMap::new();
    let mut complete: Vec<Assembly> = Vec::new();
    for tree in trees(full) {
        if cancel.is_cancelled() {
            return Err(EngineError::Cancelled);
        }
        let mut out = build_tree(
            frags,
            params,
            &tree,
            true,
            &mut memo,
            &reductions,
            &merges,
            cancel,
        )?;
        complete.append(&mut out);
        tracker.step(Stage::Search);
    }
    // The paper ranks complete assemblies by frem (Eq. 6), smallest first. There are
    // b_max^(n-1) leaves per merge order: rank them by an estimate first (every 4th point,
    // distances capped at 10 mm), then by the exact frem for the best of them.
    let estimates: Vec<(f64, usize)> = complete
        .par_iter()
        .enumerate()
        .map(|(i, a)| {
            let estimate =
                frem_estimate(frags, &a.poses, a.members, ESTIMATE_STRIDE, ESTIMATE_CAP_MM);
            (estimate, i)
        })
        .collect();
    let mut order = estimates;
    order.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    order.truncate(EXACT_FREM_LEAVES.max(params.max_solutions * 4));
    let mut exact: Vec<(f64, usize)> = order
        .par_iter()
        .map(|&(_, i)| (frem(frags, &complete[i].poses, complete[i].members), i))
        .collect();
    exact.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    let mut slots: Vec<Option<Assembly>> = complete.into_iter().map(Some).collect();
    let mut ranked: Vec<Assembly> = Vec::with_capacity(exact.len());
    for (f, i) in exact {
        let mut a = slots[i].take().expect("each index once");
        a.score = -f;
        ranked.push(a);
    }
    Ok(SearchOutput {
        complete: ranked,
        reductions: reductions.into_inner(),
        merges: merges.into_inner(),
        partial: HashMap::new(),
    })
}

#[allow(clippy::too_many_arguments)]
fn build_tree(
    frags: &[PreparedFragment],
    params: &Params,
    tree: &Tree,
    root: bool,
    memo: &mut HashMap<String, std::sync::Arc<Vec<Assembly>>>,
    reductions: &AtomicU64,
    merges: &AtomicU64,
    cancel: &CancelToken,
) -> Result<Vec<Assembly>, EngineError> {
    let (l, r) = match tree {
        Tree::Leaf(i) => return Ok(vec![singleton(frags, *i)]),
        Tree::Node(l, r) => (l, r),
    };
    let key = tree.key();
    if !root {
        if let Some(v) = memo.get(&key) {
            return Ok(v.as_ref().clone());
        }
    }
    let left = build_tree(frags, params, l, false, memo, reductions, merges, cancel)?;
    let right = build_tree(frags, params, r, false, memo, reductions, merges, cancel)?;
    if cancel.is_cancelled() {
        return Err(EngineError::Cancelled);
    }
    let pairs: Vec<(usize, usize)> = (0..left.len())
        .flat_map(|i| (0..right.len()).map(move |j| (i, j)))
        .collect();
    let out: Vec<Vec<Assembly>> = pairs
        .par_iter()
        .map(|&(i, j)| {
            let (a, b) = (&left[i], &right[j]);
            let mut count = 0u64;
            let cands = pairwise_reduction(&lines_of(a), &lines_of(b), params, &mut count);
            reductions.fetch_add(count, Ordering::Relaxed);
            cands
                .into_iter()
                .map(|c| {
                    let poses = combined_poses(a, b, &c.transform);
                    let (lines, spaces) = if root {
                        (Vec::new(), Vec::new())
                    } else {
                        merges.fetch_add(1, Ordering::Relaxed);
                        let lines = merge_lines(&a.lines, &b.lines, &c, params);
                        let spaces = lines.iter().map(|l| ScaleSpace::new(l, params)).collect();
                        (lines, spaces)
                    };
                    Assembly {
                        members: a.members | b.members,
                        poses,
                        lines,
                        spaces,
                        tree: format!("({},{})", a.tree, b.tree),
                        score: -c.prem,
                    }
                })
                .collect()
        })
        .collect();
    let out: Vec<Assembly> = out.into_iter().flatten().collect();
    if !root {
        memo.insert(key, std::sync::Arc::new(out.clone()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merge_tree_counts() {
        // (2k-3)!!: 1, 3, 15, 105 trees for 2..5 fragments.
        assert_eq!(trees(0b11).len(), 1);
        assert_eq!(trees(0b111).len(), 3);
        assert_eq!(trees(0b1111).len(), 15);
        assert_eq!(trees(0b11111).len(), 105);
        assert_eq!(search_units(4, SearchMode::Exhaustive), 15);
        // Subsets: 6 pairs x1 + 4 triples x3 + 1 quadruple x7.
        assert_eq!(search_units(4, SearchMode::Subsets), 6 + 12 + 7);
    }
}
