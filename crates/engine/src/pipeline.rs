//! The whole reconstruction, stage by stage: select and prepare fragments, search, refine and
//! rank, then the warnings a surgeon needs.

use crate::assembly::{frem, members_of, pose_difference, unmatched_length, Assembly, Members};
use crate::fragments::{prepare, select, PreparedFragment};
use crate::geometry::{fit_sphere, to_rows, Rigid};
use crate::refine::refine;
use crate::result::{Reconstruction, Solution, Stats, Warning, RESULT_FORMAT};
use crate::search::{search, search_units, Tracker};
use crate::{CancelToken, Case, EngineError, Params, ProgressSink, Role, Stage};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::time::Instant;

/// Complete assemblies refined and ranked at the end (beyond those, the search ranking is
/// trusted).
fn final_candidates(params: &Params) -> usize {
    (params.max_solutions + 4).max(params.subset_beam + 4)
}

/// Iterations of the final refinement.
const FINAL_REFINE_ITERATIONS: usize = 30;
/// Solutions within this frem ratio of the best count as "the best solutions" for the
/// ambiguity warning.
const AMBIGUITY_FREM_RATIO: f64 = 1.25;
/// Ranked solutions closer than this (mm, degrees) on every fragment are one solution.
const DISTINCT_MM: f64 = 1.0;
const DISTINCT_DEG: f64 = 2.0;

pub(crate) fn run(
    case: &Case,
    params: &Params,
    progress: &dyn ProgressSink,
    cancel: &CancelToken,
) -> Result<Reconstruction, EngineError> {
    let started = Instant::now();
    params.validate().map_err(EngineError::BadParameters)?;
    let selection = select(case, params)?;
    let n = selection.included.len();
    if n > 12 {
        return Err(EngineError::TooFewFragments(format!(
            "{n} fragments take part; the search handles at most 12. Raise min_fragment_area \
             or leave small fragments out"
        )));
    }
    let refine_units = final_candidates(params) as u64;
    let tracker = Tracker::new(
        progress,
        n as u64 + search_units(n, params.search) + refine_units,
    );

    // Stage 1: fracture lines, outer cortex, scale spaces (per fragment, in parallel).
    let prepared: Vec<Result<PreparedFragment, EngineError>> = selection
        .included
        .par_iter()
        .map(|&ci| {
            if cancel.is_cancelled() {
                return Err(EngineError::Cancelled);
            }
            let f = &case.fragments[ci];
            let p = prepare(ci, f, selection.roles[ci], selection.areas[ci], params);
            tracker.step(Stage::ScaleSpace);
            p
        })
        .collect();
    let frags: Vec<PreparedFragment> = prepared.into_iter().collect::<Result<_, _>>()?;
    let reference = frags
        .iter()
        .position(|f| f.case_index == selection.reference)
        .expect("reference is included");

    // Stage 2: the merge-order search.
    let found = search(&frags, params, &tracker, cancel)?;
    let after_search = tracker.done();

    // Stage 3: refine the best complete assemblies over all contacts, rank by frem.
    let full: Members = (1 << n) - 1;
    let mut finals: Vec<Assembly> = found
        .complete
        .into_iter()
        .take(final_candidates(params))
        .collect();
    let scored: Vec<(f64, Vec<Rigid>)> = finals
        .par_iter_mut()
        .map(|a| {
            if cancel.is_cancelled() {
                return (f64::INFINITY, Vec::new());
            }
            let mut poses = std::mem::take(&mut a.poses);
            if params.refine {
                refine(
                    &frags,
                    &mut poses,
                    full,
                    reference,
                    FINAL_REFINE_ITERATIONS,
                    4.0,
                );
            }
            tracker.step(Stage::Refine);
            (frem(&frags, &poses, full), poses)
        })
        .collect();
    if cancel.is_cancelled() {
        return Err(EngineError::Cancelled);
    }
    tracker.finish_to(after_search + refine_units, Stage::Refine);
    let mut ranked: Vec<(f64, Vec<Rigid>, String)> = scored
        .into_iter()
        .zip(finals)
        .map(|((f, poses), a)| (f, poses, a.tree))
        .collect();
    ranked.sort_by(|x, y| x.0.total_cmp(&y.0).then_with(|| x.2.cmp(&y.2)));
    // Distinct solutions only.
    let mut distinct: Vec<(f64, Vec<Rigid>, String)> = Vec::new();
    for r in ranked {
        if !r.0.is_finite() {
            continue;
        }
        let dup = distinct.iter().any(|d| {
            members_of(full)
                .all(|f| !apart(&frags, reference, f, &d.1, &r.1, DISTINCT_MM, DISTINCT_DEG))
        });
        if !dup {
            distinct.push(r);
        }
    }
    if distinct.is_empty() {
        return Err(EngineError::TooFewFragments(
            "no pairwise reduction matched: the fracture lines share no matching interval. Check \
             that every fragment's line follows its whole fracture, in millimetres"
                .into(),
        ));
    }

    // Warnings.
    let mut warnings = selection.warnings.clone();
    if params.sphere_warning {
        if let Some(w) = sphere_warning(&frags) {
            warnings.push(w);
        }
    }
    let best = &distinct[0];
    let unmatched = unmatched_length(
        &frags,
        &best.1,
        full,
        params.unmatched_distance,
        params.r_fl,
    );
    let total_line: f64 = frags.iter().map(|f| f.line_length(params.r_fl)).sum();
    let unmatched_total: f64 = unmatched.iter().map(|u| u.1).sum();
    if total_line > 0.0 && unmatched_total / total_line > params.unmatched_warning_fraction {
        let (worst, len) = unmatched
            .iter()
            .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
            .copied()
            .unwrap_or((0, 0.0));
        warnings.push(Warning::new(
            "incomplete_reconstruction",
            format!(
                "{:.0} % of the fracture line ({unmatched_total:.0} of {total_line:.0} mm) has no \
                 partner on another fragment in the best solution; most of it on `{}` ({len:.0} \
                 mm). A fragment may be missing from the upload or excluded: inspect the solutions",
                100.0 * unmatched_total / total_line,
                frags[worst].id
            ),
        ));
    }
    let ambiguous: Vec<String> = distinct
        .iter()
        .skip(1)
        .filter(|d| d.0 <= best.0 * AMBIGUITY_FREM_RATIO)
        .flat_map(|d| {
            members_of(full)
                .filter(|&f| {
                    apart(
                        &frags,
                        reference,
                        f,
                        &best.1,
                        &d.1,
                        params.same_pose_mm,
                        params.same_pose_deg,
                    )
                })
                .map(|f| frags[f].id.clone())
                .collect::<Vec<_>>()
        })
        .collect();
    if !ambiguous.is_empty() {
        let mut ids = ambiguous.clone();
        ids.sort();
        ids.dedup();
        warnings.push(Warning::new(
            "ambiguous_solution",
            format!(
                "solutions with nearly the same frem (within {:.0} %) disagree by more than {} mm \
                 or {} degrees on {}: the user must look at the ranked solutions",
                (AMBIGUITY_FREM_RATIO - 1.0) * 100.0,
                params.same_pose_mm,
                params.same_pose_deg,
                ids.iter()
                    .map(|i| format!("`{i}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ));
    }

    let solutions: Vec<Solution> = distinct
        .iter()
        .take(params.max_solutions)
        .enumerate()
        .map(|(k, (f, poses, tree))| {
            let next_different = distinct.iter().skip(k + 1).find(|d| {
                members_of(full).any(|g| {
                    apart(
                        &frags,
                        reference,
                        g,
                        poses,
                        &d.1,
                        params.same_pose_mm,
                        params.same_pose_deg,
                    )
                })
            });
            let confidence = match next_different {
                Some(d) if d.0 > 0.0 => ((d.0 - f) / d.0).clamp(0.0, 1.0),
                Some(_) => 0.0,
                None => 1.0,
            };
            let mut transforms = BTreeMap::new();
            for g in members_of(full) {
                transforms.insert(frags[g].id.clone(), to_rows(&rel(poses, reference, g)));
            }
            let unmatched =
                unmatched_length(&frags, poses, full, params.unmatched_distance, params.r_fl)
                    .into_iter()
                    .map(|(g, len)| (frags[g].id.clone(), (len * 10.0).round() / 10.0))
                    .collect();
            let mut sw = Vec::new();
            if confidence < 0.05 && next_different.is_some() {
                sw.push(Warning::new(
                    "low_margin",
                    "the next different solution has almost the same frem; compare them",
                ));
            }
            Solution {
                rank: k + 1,
                frem: *f,
                transforms,
                merge_tree: tree.clone(),
                warnings: sw,
                confidence,
                unmatched_line_mm: unmatched,
                origin: None,
            }
        })
        .collect();

    Ok(Reconstruction {
        format: RESULT_FORMAT.to_string(),
        case_id: case.id.clone(),
        reference_fragment: frags[reference].id.clone(),
        excluded_fragments: selection.excluded,
        warnings,
        solutions,
        stats: Stats {
            elapsed_ms: started.elapsed().as_millis() as u64,
            pairwise_reductions: found.reductions,
            merges: found.merges,
            fragments: n,
            search: match params.search {
                crate::SearchMode::Subsets => "subsets".into(),
                crate::SearchMode::Exhaustive => "exhaustive".into(),
            },
        },
    })
}

/// Whether fragment `f` lies more than `mm` or `deg` apart in two solutions, relative to the
/// reference fragment.
fn apart(
    frags: &[PreparedFragment],
    reference: usize,
    f: usize,
    p: &[Rigid],
    q: &[Rigid],
    mm: f64,
    deg: f64,
) -> bool {
    let (d, r) = pose_difference(&frags[f], &rel(p, reference, f), &rel(q, reference, f));
    d > mm || r > deg
}

/// Pose of fragment `f` relative to the reference.
fn rel(poses: &[Rigid], reference: usize, f: usize) -> Rigid {
    poses[reference].inverse() * poses[f]
}

/// The paper's warning (2.7.1): the sphere fitted to the head's surface has an area of at
/// least twice that of all fragments but the shaft.
fn sphere_warning(frags: &[PreparedFragment]) -> Option<Warning> {
    let head = frags.iter().find(|f| f.role == Role::Head)?;
    let sphere = fit_sphere(&head.surface.outer_points)?;
    let expected = 4.0 * std::f64::consts::PI * sphere.radius * sphere.radius;
    let fragments: f64 = frags
        .iter()
        .filter(|f| f.role != Role::Shaft)
        .map(|f| f.obb_area)
        .sum();
    (expected >= 2.0 * fragments).then(|| {
        Warning::new(
            "incomplete_reconstruction",
            format!(
                "the head's sphere (radius {:.1} mm) has an area of {:.0} mm2, at least twice the \
                 {:.0} mm2 of all fragments but the shaft: relevant fragments may be missing and \
                 the best solution may not be the one with the smallest frem; inspect the solutions",
                sphere.radius, expected, fragments
            ),
        )
    })
}
