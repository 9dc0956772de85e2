//! The whole reconstruction, stage by stage: select and prepare fragments, search, refine and
//! rank, then the warnings a surgeon needs.

use crate::assembly::{frem, members_of, oriented_contact, pose_difference, Assembly, Members};
use crate::bone_loss::{self, Estimate};
use crate::contacts::{contacts_out, stretches_out, summarise, ContactSummary};
use crate::fracture_surface::LineFinding;
use crate::fragments::{prepare_sides, select, PreparedFragment, Selection, MIN_OTHER_SIDE_MM2};
use crate::geometry::{fit_sphere, to_rows, Rigid};
use crate::params::Ranking;
use crate::refine::{pose_sigma, refine};
use crate::result::{
    BoneLossSource, Reconstruction, Solution, Stats, Uncertainty, Warning, WarningCode,
    RESULT_FORMAT,
};
use crate::search::{complete_with, search, search_units, Tracker};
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
/// Contact tolerance of the ranking score, mm (as in the search).
const CONTACT_TAU: f64 = 2.0;
/// Two solutions whose contact scores differ by less than this fraction of the better one
/// are within the noise of each other (ambiguity warning, uncertainty spread).
const NOISE_FRACTION: f64 = 0.03;
/// A solution whose margin over the next different one is below this fraction has a low
/// margin.
const LOW_MARGIN: f64 = 0.01;
/// The uncertainty bound's floor, mm of displacement at the contacts: what fracture lines at
/// CT resolution and 1 mm spacing cannot resolve. Turned into degrees over the fragment's own
/// lever arm, so a small fragment gets the wider angular bound it needs.
const UNCERTAINTY_FLOOR_MM: f64 = 2.0;
/// `uncertain_pose` fires when a bound exceeds the clinical cut-off by this factor: a correct
/// small fragment's honest bound can reach the cut-off itself.
const UNCERTAIN_POSE_FACTOR: f64 = 1.5;
/// Displacement bound reported for a fragment its contacts do not pin at all, mm.
const UNPINNED_MM: f64 = 1000.0;
/// RMS contact residual (mm) that annotation noise and 1 mm spacing alone produce; only the
/// excess widens the bound.
const UNCERTAINTY_RMS_NOISE: f64 = 1.0;
/// Correspondences within this distance (mm) enter the pose covariance behind a solution's
/// uncertainty bound; farther ones are not in contact.
const BOUND_TRIM_MM: f64 = 1.5;
/// The other side is screened with this beam (complete assemblies kept and refined); only
/// when the screen beats the best solution is the stage run with the full beam.
const OTHER_SIDE_SCREEN_BEAM: usize = 3;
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
    let (filled, findings) = crate::fracture_surface::with_found_lines(case, params)?;
    let case: &Case = &filled;
    let (mut best, score) = run_once(case, &findings, params, progress, cancel)?;
    // A best solution that leaves fracture line unexplained may come from a search that
    // missed a match on short annotated stretches (a line with a gap holds fewer long
    // intervals): the case runs again with shorter matching intervals, and the run whose best
    // solution has more oriented contact is kept. Its progress is not reported again.
    let unexplained = best
        .warnings
        .iter()
        .any(|w| w.code == WarningCode::IncompleteReconstruction);
    if unexplained && params.min_interval > RETRY_MIN_INTERVAL {
        let shorter = Params {
            min_interval: RETRY_MIN_INTERVAL,
            ..params.clone()
        };
        let quiet = crate::progress::NoProgress;
        let (again, again_score) = run_once(case, &findings, &shorter, &quiet, cancel)?;
        let (reductions, merges) = (
            best.stats.pairwise_reductions + again.stats.pairwise_reductions,
            best.stats.merges + again.stats.merges,
        );
        if again_score > score {
            best = again;
        }
        best.stats.pairwise_reductions = reductions;
        best.stats.merges = merges;
    }
    // In upload order, as the case lists them.
    best.found_lines = case
        .fragments
        .iter()
        .filter_map(|f| {
            findings
                .get(&f.id)
                .map(|x| crate::result::FragmentLines::found(&f.id, x))
        })
        .collect();
    let unsure: Vec<&str> = best
        .found_lines
        .iter()
        .filter(|f| f.unsure())
        .map(|f| f.id.as_str())
        .collect();
    if !unsure.is_empty() {
        best.warnings.push(Warning {
            code: WarningCode::FoundLinesUnsure,
            message: format!(
                "the fracture lines found on {} are unsure (the fracture surface was seen on one \
                 side only over most of them): check them in `found_lines`, or upload annotated \
                 lines for these fragments",
                unsure.join(", ")
            ),
            stretches: Vec::new(),
        });
    }
    if findings.values().any(|f| f.in_place) {
        best.warnings.extend(implausible_reduction(&best));
    }
    best.stats.elapsed_ms = started.elapsed().as_millis() as u64;
    Ok(best)
}

/// Fragments of a fracture in place (a segmentation's) are displaced by tens of degrees, the
/// head of a valgus-impacted or varus fracture by up to about 60-90: a best solution that
/// turns a fragment further than this from where it lies has most likely matched its lines
/// the wrong way round (a small fragment set upside down on its contact), degrees.
const IMPLAUSIBLE_REDUCTION_DEG: f64 = 90.0;

/// The warning for a best solution of a case in place that turns some fragment by more than
/// [`IMPLAUSIBLE_REDUCTION_DEG`].
fn implausible_reduction(best: &Reconstruction) -> Option<Warning> {
    let solution = best.solutions.first()?;
    let turned: Vec<String> = solution
        .transforms
        .iter()
        .filter_map(|(id, rows)| {
            let deg = crate::geometry::from_rows(rows)
                .rotation
                .angle()
                .to_degrees();
            (deg > IMPLAUSIBLE_REDUCTION_DEG).then(|| format!("`{id}` by {deg:.0} degrees"))
        })
        .collect();
    if turned.is_empty() {
        return None;
    }
    Some(Warning::new(
        WarningCode::ImplausibleReduction,
        format!(
            "the fragments lie in place, as a segmentation leaves them, and the best solution \
             turns {} from there: further than a fracture in place is displaced. The lines were \
             likely matched the wrong way round; check this fragment's pose and the other \
             solutions",
            turned.join(", ")
        ),
    ))
}

/// Matching intervals (points) of the second search after an unexplained stretch: three
/// quarters of the default.
const RETRY_MIN_INTERVAL: usize = 15;
/// The most fragments the merge-order search takes: the number of merge trees grows faster
/// than exponentially with it, and the phantom's and the real humeri's plans have at most 8.
const MAX_FRAGMENTS: usize = 12;

/// One reconstruction with `params`, and the ranking score of its best solution.
fn run_once(
    case: &Case,
    findings: &BTreeMap<String, LineFinding>,
    params: &Params,
    progress: &dyn ProgressSink,
    cancel: &CancelToken,
) -> Result<(Reconstruction, f64), EngineError> {
    let started = Instant::now();
    params.validate().map_err(EngineError::BadParameters)?;
    let selection = select(case, params)?;
    let n = selection.included.len();
    if n > MAX_FRAGMENTS {
        return Err(too_many(n));
    }
    let refine_units = final_candidates(params) as u64;
    let tracker = Tracker::new(
        progress,
        n as u64 + search_units(n, params.search) + refine_units,
    );

    // Stage 1: fracture lines, outer cortex, scale spaces (per fragment, in parallel).
    let (mut frags, mut other_sides) =
        prepare_all(case, findings, &selection, params, &tracker, cancel)?;
    let reference = frags
        .iter()
        .position(|f| f.case_index == selection.reference)
        .expect("reference is included");

    let ctx = RankContext {
        full: (1 << n) - 1,
        reference,
        cancel,
        in_place: params.prefer_plausible_reduction && findings.values().any(|f| f.in_place),
    };
    let (ranked, loss, work) =
        ctx.search_and_rank(&mut frags, &mut other_sides, params, &tracker, refine_units)?;
    let distinct = distinct_solutions(&frags, ranked, ctx.full, reference);
    if distinct.is_empty() {
        return Err(no_match());
    }

    // Stage 4: what the best solutions leave open, how firmly each fragment is pinned, and the
    // warnings that follow.
    let mut warnings = selection.warnings.clone();
    let solutions = ctx.solutions(&frags, &distinct, &loss, params, &mut warnings);
    let stats = Stats {
        elapsed_ms: started.elapsed().as_millis() as u64,
        pairwise_reductions: work.reductions,
        merges: work.merges,
        fragments: n,
        search: match params.search {
            crate::SearchMode::Subsets => "subsets".into(),
            crate::SearchMode::Exhaustive => "exhaustive".into(),
        },
    };
    let best_score = distinct[0].score;
    Ok((
        Reconstruction {
            format: RESULT_FORMAT.to_string(),
            case_id: case.id.clone(),
            reference_fragment: frags[reference].id.clone(),
            excluded_fragments: selection.excluded,
            warnings,
            solutions,
            stats,
            mesh_kinds: frags
                .iter()
                .map(|f| (f.id.clone(), f.surface.kind))
                .collect(),
            bone_loss: loss.reported,
            found_lines: Vec::new(),
            frame: None,
        },
        best_score,
    ))
}

/// The error of a case with more fragments taking part than the search handles.
fn too_many(n: usize) -> EngineError {
    EngineError::TooManyFragments(format!(
        "{n} fragments take part; the search handles at most {MAX_FRAGMENTS}. Raise min_fragment_area \
         or leave small fragments out"
    ))
}

/// The error of a case where no pairwise reduction matched.
fn no_match() -> EngineError {
    EngineError::NoMatch(
        "no pairwise reduction matched: the fracture lines share no matching interval. Check \
         that every fragment's line follows its fracture, in millimetres, and that each \
         fragment's mesh is the fragment the line was drawn on"
            .into(),
    )
}

/// Each included fragment prepared (stage 1, in parallel), with its other wall when it is a
/// closed fragment whose other wall could be its outer cortex (for stage 3b); the reference
/// never moves, so it has none.
fn prepare_all(
    case: &Case,
    findings: &BTreeMap<String, LineFinding>,
    selection: &Selection,
    params: &Params,
    tracker: &Tracker,
    cancel: &CancelToken,
) -> Result<(Vec<PreparedFragment>, Vec<Option<PreparedFragment>>), EngineError> {
    type Sides = (PreparedFragment, Option<PreparedFragment>);
    let prepared: Vec<Result<Sides, EngineError>> = selection
        .included
        .par_iter()
        .map(|&ci| {
            if cancel.is_cancelled() {
                return Err(EngineError::Cancelled);
            }
            let f = &case.fragments[ci];
            let min_other = if ci == selection.reference {
                f64::INFINITY
            } else {
                MIN_OTHER_SIDE_MM2
            };
            let p = prepare_sides(
                ci,
                f,
                selection.roles[ci],
                selection.areas[ci],
                params,
                min_other,
                findings.get(&f.id).and_then(|l| l.cortex.as_deref()),
            );
            tracker.step(Stage::ScaleSpace);
            p
        })
        .collect();
    Ok(prepared
        .into_iter()
        .collect::<Result<Vec<Sides>, _>>()?
        .into_iter()
        .unzip())
}

/// The search work of a run, summed over every search it made (the stats report it).
struct Work {
    reductions: u64,
    merges: u64,
}

impl Work {
    fn add(&mut self, out: &crate::search::SearchOutput) {
        self.reductions += out.reductions;
        self.merges += out.merges;
    }
}

/// What every ranking of one run shares: the complete assembly's members, the reference
/// fragment and the cancel token.
struct RankContext<'a> {
    full: Members,
    reference: usize,
    cancel: &'a CancelToken,
    /// The fragments lie in place and plausible reductions rank first (see
    /// [`prefer_plausible`]).
    in_place: bool,
}

/// Whether the best of `alt` ranks above the best of `best`.
fn beats(alt: &[Ranked], best: &[Ranked]) -> bool {
    match (alt.first(), best.first()) {
        (Some(a), Some(b)) => a.score > b.score,
        (Some(_), None) => true,
        _ => false,
    }
}

impl RankContext<'_> {
    /// Stages 2 and 3: the merge-order search, then the best complete assemblies refined over
    /// all contacts and ranked, other sides tried, turns about the reference tried, and the
    /// bone loss estimated; with the search work of them all.
    fn search_and_rank(
        &self,
        frags: &mut [PreparedFragment],
        other_sides: &mut [Option<PreparedFragment>],
        params: &Params,
        tracker: &Tracker,
        refine_units: u64,
    ) -> Result<(Vec<Ranked>, Estimate, Work), EngineError> {
        let mut found = search(frags, params, tracker, self.cancel)?;
        // Every search below (screens, full stages, re-searches) adds its work to the stats.
        let mut work = Work {
            reductions: found.reductions,
            merges: found.merges,
        };
        let after_search = tracker.done();
        let complete = std::mem::take(&mut found.complete);
        let ranked = self.rank(frags, complete, final_candidates(params), params, tracker)?;
        tracker.finish_to(after_search + refine_units, Stage::Refine);
        let ranked = self.swap_other_sides(
            frags,
            other_sides,
            &mut found.partial,
            ranked,
            params,
            &mut work,
        )?;
        let mut ranked = self.turn_about_reference(frags, ranked, params)?;
        self.prefer_plausible(&mut ranked);
        let (loss, mut ranked) = self.bone_loss(frags, ranked, params)?;
        self.prefer_plausible(&mut ranked);
        Ok((ranked, loss, work))
    }

    /// The first `k` of `complete` refined over all contacts and ranked.
    fn rank(
        &self,
        frags: &[PreparedFragment],
        complete: Vec<Assembly>,
        k: usize,
        params: &Params,
        tracker: &Tracker,
    ) -> Result<Vec<Ranked>, EngineError> {
        let finals = complete.into_iter().take(k).collect();
        rank_finals(
            frags,
            finals,
            self.full,
            self.reference,
            params,
            tracker,
            self.cancel,
        )
    }

    /// Stage 3b (beyond the paper): a closed fragment whose other wall could be its outer
    /// cortex (a piece from a concave stretch, where the inner cortex bulges) is placed again
    /// with that wall outside, onto the best assemblies of all the others; the side whose best
    /// solution has more oriented contact is kept (in `frags`; the other stays in
    /// `other_sides`).
    fn swap_other_sides(
        &self,
        frags: &mut [PreparedFragment],
        other_sides: &mut [Option<PreparedFragment>],
        partial: &mut std::collections::HashMap<Members, Vec<Assembly>>,
        mut ranked: Vec<Ranked>,
        params: &Params,
        work: &mut Work,
    ) -> Result<Vec<Ranked>, EngineError> {
        let quiet = Tracker::new(&crate::progress::NoProgress, 0);
        let best_k = final_candidates(params);
        // A narrow screen first (most fragments keep their side), then the full stage.
        let screen = Params {
            subset_beam: OTHER_SIDE_SCREEN_BEAM,
            ..params.clone()
        };
        // A swap found on assemblies built with another fragment's wrong side can fail to
        // beat (two fragments of a comminuted case turned over): after every accepted swap the
        // search runs again with the new side, and the fragments not swapped yet are screened
        // anew.
        let mut pending: Vec<usize> = (0..frags.len())
            .filter(|&f| other_sides[f].is_some())
            .collect();
        let mut next = 0;
        while next < pending.len() {
            let f = pending[next];
            let other = other_sides[f]
                .take()
                .expect("pending fragments have another side");
            let likely = std::mem::replace(&mut frags[f], other);
            let screen_out = complete_with(frags, &screen, partial, f, self.cancel)?;
            work.add(&screen_out);
            let screened = self.rank(
                frags,
                screen_out.complete,
                OTHER_SIDE_SCREEN_BEAM,
                &screen,
                &quiet,
            )?;
            let alt_ranked = if beats(&screened, &ranked) {
                let full_out = complete_with(frags, params, partial, f, self.cancel)?;
                work.add(&full_out);
                self.rank(frags, full_out.complete, best_k, params, &quiet)?
            } else {
                Vec::new()
            };
            if !beats(&alt_ranked, &ranked) {
                other_sides[f] = Some(std::mem::replace(&mut frags[f], likely));
                next += 1;
                continue;
            }
            ranked = alt_ranked;
            pending.remove(next);
            if pending.is_empty() {
                break;
            }
            let again = search(frags, params, &quiet, self.cancel)?;
            work.add(&again);
            let re_ranked = self.rank(frags, again.complete, best_k, params, &quiet)?;
            if beats(&re_ranked, &ranked) {
                ranked = re_ranked;
            }
            *partial = again.partial;
            next = 0;
        }
        Ok(ranked)
    }

    /// Stage 3b' (beyond the paper): the other fragments turned together about the
    /// reference's fracture line. A shaft's line is nearly round, and where the lines match on
    /// short stretches only (2-3 open lines per fragment) every solution the search returned
    /// had the proximal group turned 113-173 degrees about it, the right pose not among them,
    /// so no warning could compare the two. The turned poses are refined and ranked with the
    /// others: a better one wins, one within the noise of the best is the ambiguity the
    /// warnings report. In place, the poses where the fragments lie join them (see
    /// [`Self::implausible_as_they_lie`]).
    fn turn_about_reference(
        &self,
        frags: &[PreparedFragment],
        mut ranked: Vec<Ranked>,
        params: &Params,
    ) -> Result<Vec<Ranked>, EngineError> {
        if params.refine && !ranked.is_empty() {
            let quiet = Tracker::new(&crate::progress::NoProgress, 0);
            let mut turned = turned_about_reference(frags, &ranked[0], self.reference);
            if self.in_place {
                // Where the fragments lie is itself a start, a few tens of degrees from the
                // reduction: the contacts' refinement may settle it where the search's
                // pairings turned a loop half round.
                turned.push((vec![Rigid::identity(); frags.len()], AS_THEY_LIE.into()));
                turned.extend(self.implausible_as_they_lie(frags, &ranked));
            }
            ranked.extend(rank_poses(
                frags,
                turned,
                self.full,
                self.reference,
                params,
                &quiet,
                self.cancel,
            )?);
            ranked.sort_by(by_rank);
        }
        Ok(ranked)
    }

    /// Beyond the paper, for fragments in place: the solutions that turn no fragment further
    /// than [`IMPLAUSIBLE_REDUCTION_DEG`] from where it lies first, each part in its order.
    /// A proximal block's line loop on the shaft matches nearly as well turned half round
    /// (on CT solids displaced by 20 degrees, 3 of 43 best solutions were such turns, with
    /// the right pose among the turns tried); where the CT shows the fragments, their
    /// poses there tell the two apart. Where no solution is plausible the order stays, and
    /// `implausible_reduction` says so.
    fn prefer_plausible(&self, ranked: &mut [Ranked]) {
        if self.in_place {
            // A stable sort: plausible first, by rank within each part. A tie-breaker by the
            // least turn among solutions within the noise was tried: it drew good solutions
            // a few degrees towards where the fragments lie (median rotation error on CT
            // solids 1.5 -> 3.6 degrees) and tripled the false alarms.
            ranked.sort_by_cached_key(|r| {
                max_reduction_deg(&r.poses, self.reference) > IMPLAUSIBLE_REDUCTION_DEG
            });
        }
    }

    /// Start poses (in place): each of the first [`PLAUSIBLE_STARTS`] solutions with the
    /// fragments it turns implausibly far put back where they lie beside the others (a small
    /// fragment matched the wrong way round on a loop is set upside down by the search; where
    /// it lies it is a few tens of degrees from its contact).
    fn implausible_as_they_lie(
        &self,
        frags: &[PreparedFragment],
        ranked: &[Ranked],
    ) -> Vec<(Vec<Rigid>, String)> {
        let reference = self.reference;
        ranked
            .iter()
            .take(PLAUSIBLE_STARTS)
            .filter_map(|r| {
                let turned: Vec<usize> = (0..frags.len())
                    .filter(|&f| reduction_deg(&r.poses, reference, f) > IMPLAUSIBLE_REDUCTION_DEG)
                    .collect();
                // All of them turned is the start from where they all lie.
                if turned.is_empty() || turned.len() + 1 >= frags.len() {
                    return None;
                }
                let mut poses = r.poses.clone();
                for &f in &turned {
                    poses[f] = r.poses[reference];
                }
                let ids: Vec<&str> = turned.iter().map(|&f| frags[f].id.as_str()).collect();
                Some((
                    poses,
                    format!("{} with {} as they lie, refined", r.tree, ids.join(", ")),
                ))
            })
            .collect()
    }

    /// Stage 3c (beyond the paper): the bone lost along the lines, stated or estimated on the
    /// best solution; when some is, every solution is refined again with it.
    fn bone_loss(
        &self,
        frags: &mut [PreparedFragment],
        ranked: Vec<Ranked>,
        params: &Params,
    ) -> Result<(Estimate, Vec<Ranked>), EngineError> {
        Ok(match params.bone_loss_mm {
            Some(mm) => (Estimate::given(mm, BoneLossSource::Stated), ranked),
            None if params.refine && !ranked.is_empty() => {
                let e =
                    bone_loss::estimate(frags, &ranked[0].poses, self.full, self.reference, params);
                if e.reported.mm_per_side > 0.0 {
                    let quiet = Tracker::new(&crate::progress::NoProgress, 0);
                    let again = ranked.into_iter().map(|r| (r.poses, r.tree)).collect();
                    let ranked = rank_poses(
                        frags,
                        again,
                        self.full,
                        self.reference,
                        params,
                        &quiet,
                        self.cancel,
                    )?;
                    (e, ranked)
                } else {
                    (e, ranked)
                }
            }
            None => (Estimate::given(0.0, BoneLossSource::None), ranked),
        })
    }

    /// Stage 4: the solutions to report, each with its uncertainty bounds, and the warnings
    /// about the case and the best solution added to `warnings`.
    fn solutions(
        &self,
        frags: &[PreparedFragment],
        distinct: &[Ranked],
        loss: &Estimate,
        params: &Params,
        warnings: &mut Vec<Warning>,
    ) -> Vec<Solution> {
        let (full, reference) = (self.full, self.reference);
        if params.sphere_warning {
            if let Some(w) = sphere_warning(frags) {
                warnings.push(w);
            }
        }
        if let Some(w) = incomplete_warning(frags, &distinct[0], params) {
            warnings.push(w);
        }
        // Where the best solution could as well be at another width of bone loss, when it is
        // the solution the widths were tried on.
        let tried_on_best = !loss.chosen.is_empty()
            && members_of(full).all(|f| {
                !apart(
                    frags,
                    reference,
                    f,
                    &loss.chosen,
                    &distinct[0].poses,
                    DISTINCT_MM,
                    DISTINCT_DEG,
                )
            });
        let uncertainties: Vec<Vec<Option<(f64, f64)>>> =
            (0..distinct.len().min(params.max_solutions))
                .map(|k| {
                    let near: &[Vec<Rigid>] = if k == 0 && tried_on_best {
                        &loss.near
                    } else {
                        &[]
                    };
                    uncertainty(frags, distinct, k, near, reference, full)
                })
                .collect();
        warnings.extend(ambiguity_warning(frags, distinct, reference, full, params));
        if let Some(w) = uncertain_pose_warning(frags, &uncertainties[0], params) {
            warnings.push(w);
        }
        distinct
            .iter()
            .take(params.max_solutions)
            .enumerate()
            .map(|(k, _)| {
                solution(
                    frags,
                    distinct,
                    k,
                    &uncertainties[k],
                    reference,
                    full,
                    params,
                )
            })
            .collect()
    }
}

/// A complete assembly after the final refinement, with what ranks it.
struct Ranked {
    /// Pose of every prepared fragment in the reference's frame... of the assembly.
    poses: Vec<Rigid>,
    /// The merge order that produced it.
    tree: String,
    /// Ranking score: soft contact length (mm of line with a partner, weighted by closeness);
    /// higher is better. With `ranking: frem` it is minus the paper's frem.
    score: f64,
    /// The paper's frem over every point.
    frem_all: f64,
    /// Partners, matched frem, gaps and unexplained stretches.
    contacts: ContactSummary,
}

/// Refine every final candidate over all its contacts and rank them, best first.
fn rank_finals(
    frags: &[PreparedFragment],
    mut finals: Vec<Assembly>,
    full: Members,
    reference: usize,
    params: &Params,
    tracker: &Tracker,
    cancel: &CancelToken,
) -> Result<Vec<Ranked>, EngineError> {
    let finals = finals
        .iter_mut()
        .map(|a| (std::mem::take(&mut a.poses), std::mem::take(&mut a.tree)))
        .collect();
    rank_poses(frags, finals, full, reference, params, tracker, cancel)
}

/// [`rank_finals`] on poses and their merge trees.
fn rank_poses(
    frags: &[PreparedFragment],
    finals: Vec<(Vec<Rigid>, String)>,
    full: Members,
    reference: usize,
    params: &Params,
    tracker: &Tracker,
    cancel: &CancelToken,
) -> Result<Vec<Ranked>, EngineError> {
    let mut ranked: Vec<Ranked> = finals
        .into_par_iter()
        .filter_map(|(mut poses, tree)| {
            if cancel.is_cancelled() {
                return None;
            }
            if params.refine {
                refine(
                    frags,
                    &mut poses,
                    full,
                    reference,
                    FINAL_REFINE_ITERATIONS,
                    4.0,
                );
            }
            tracker.step(Stage::Refine);
            let frem_all = frem(frags, &poses, full);
            let contacts = summarise(frags, &poses, full, params.unmatched_distance, params.r_fl);
            let score = match params.ranking {
                Ranking::Contact => oriented_contact(frags, &poses, full, CONTACT_TAU, params.r_fl),
                Ranking::Frem => -frem_all,
            };
            Some(Ranked {
                poses,
                tree,
                score,
                frem_all,
                contacts,
            })
        })
        .collect();
    if cancel.is_cancelled() {
        return Err(EngineError::Cancelled);
    }
    ranked.retain(|r| r.score.is_finite() && r.frem_all.is_finite());
    ranked.sort_by(by_rank);
    Ok(ranked)
}

/// Best first: the higher score, then the merge tree (a total order, whatever the input order).
fn by_rank(x: &Ranked, y: &Ranked) -> std::cmp::Ordering {
    y.score
        .total_cmp(&x.score)
        .then_with(|| x.tree.cmp(&y.tree))
}

/// Solutions whose implausibly turned fragments are tried where they lie (in place).
const PLAUSIBLE_STARTS: usize = 3;
/// The merge tree of the solution refined from where the fragments lie (in place).
const AS_THEY_LIE: &str = "as the fragments lie, refined";

/// Steps of the turns of [`turned_about_reference`], degrees: a refinement from a start
/// within half a step (10 degrees, about 3 mm at a shaft's radius) settles on the contact.
const TURN_STEP_DEG: f64 = 20.0;

/// Start poses for stage 3b': every fragment but the reference, as one rigid group, turned about
/// the axis of the reference's fracture line (the normal of the plane its line points fit
/// best, through the centre of [`turn_centre`]) by every multiple of [`TURN_STEP_DEG`].
fn turned_about_reference(
    frags: &[PreparedFragment],
    best: &Ranked,
    reference: usize,
) -> Vec<(Vec<Rigid>, String)> {
    let at = best.poses[reference];
    let points: Vec<_> = frags[reference]
        .line_points
        .iter()
        .map(|p| at * p)
        .collect();
    if frags.len() < 2 || points.len() < 3 {
        return Vec::new();
    }
    let (centroid, axes) = crate::geometry::principal_axes(&points);
    let centre = turn_centre(&points, centroid, &axes);
    let axis = nalgebra::Unit::new_normalize(axes[2]);
    let steps = (360.0 / TURN_STEP_DEG).round() as usize;
    (1..steps)
        .map(|k| {
            let deg = k as f64 * TURN_STEP_DEG;
            let rot = nalgebra::UnitQuaternion::from_axis_angle(&axis, deg.to_radians());
            let turn = Rigid::from_parts(
                nalgebra::Translation3::from(centre.coords - rot * centre.coords),
                rot,
            );
            let poses = best
                .poses
                .iter()
                .enumerate()
                .map(|(f, p)| if f == reference { *p } else { turn * p })
                .collect();
            let tree = format!(
                "{} turned {deg:.0} degrees about `{}`",
                best.tree, frags[reference].id
            );
            (poses, tree)
        })
        .collect()
}

/// A circle fit whose RMS misfit exceeds this fraction of its radius fits no circle (a line
/// far from round): the turns then go about the centroid.
const CIRCLE_MISFIT_FRACTION: f64 = 0.25;

/// The point the turns of [`turned_about_reference`] go about: the centre of the circle that
/// fits the line points best in their plane (an algebraic least-squares fit), not their
/// centroid. A shaft's line is nearly round and the group turns about its middle; where a
/// stretch of the line is not clicked (a quarter of the loop, or an open line), the centroid
/// of the clicked part lies off that middle by up to a third of the radius, and a half turn
/// about it would start the group twice that far from its contact. The centroid is kept when
/// the points fit no circle (a straight or degenerate line, points a quarter of the radius
/// off it) or fit one much larger than they are: arcs shorter than about 70 degrees, where a
/// circle says little.
fn turn_centre(
    points: &[nalgebra::Point3<f64>],
    centroid: nalgebra::Point3<f64>,
    axes: &[nalgebra::Vector3<f64>; 3],
) -> nalgebra::Point3<f64> {
    // In-plane coordinates about the centroid: x^2 + y^2 + d x + e y + f = 0, least squares.
    let uv: Vec<(f64, f64)> = points
        .iter()
        .map(|p| {
            let d = p - centroid;
            (d.dot(&axes[0]), d.dot(&axes[1]))
        })
        .collect();
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    let mut b = nalgebra::Vector3::<f64>::zeros();
    for &(x, y) in &uv {
        let row = nalgebra::Vector3::new(x, y, 1.0);
        m += row * row.transpose();
        b -= row * (x * x + y * y);
    }
    let Some(sol) = m.lu().solve(&b) else {
        return centroid;
    };
    let (cx, cy) = (-0.5 * sol[0], -0.5 * sol[1]);
    let r2 = cx * cx + cy * cy - sol[2];
    let spread = (uv.iter().map(|(x, y)| x * x + y * y).sum::<f64>() / uv.len() as f64).sqrt();
    // The points of an arc of the circle, and so their centroid, lie within its radius of the
    // centre; an arc of 70 degrees spreads a third of the radius about its centroid (a quarter
    // turn 0.44, a whole loop all of it).
    let offset = (cx * cx + cy * cy).sqrt();
    if !(r2.is_finite() && r2 > 0.0) || offset > r2.sqrt() || r2.sqrt() > 3.0 * spread {
        return centroid;
    }
    // And they must lie near the circle: the algebraic fit also puts a "circle" about the
    // centroid of a straight line (radius its spread). An elliptic shaft section of axes 4:5
    // stays within a tenth of the radius of its circle.
    let r = r2.sqrt();
    let misfit = (uv
        .iter()
        // sqrt, not hypot: IEEE rounds it the same everywhere, the system's hypot need not.
        .map(|(x, y)| (((x - cx).powi(2) + (y - cy).powi(2)).sqrt() - r).powi(2))
        .sum::<f64>()
        / uv.len() as f64)
        .sqrt();
    if misfit > CIRCLE_MISFIT_FRACTION * r {
        return centroid;
    }
    centroid + axes[0] * cx + axes[1] * cy
}

/// Ranked solutions with the near-duplicates (every fragment within DISTINCT_MM and
/// DISTINCT_DEG of a better one) removed.
fn distinct_solutions(
    frags: &[PreparedFragment],
    ranked: Vec<Ranked>,
    full: Members,
    reference: usize,
) -> Vec<Ranked> {
    let mut distinct: Vec<Ranked> = Vec::new();
    for r in ranked {
        let dup = distinct.iter().any(|d| {
            members_of(full).all(|f| {
                !apart(
                    frags,
                    reference,
                    f,
                    &d.poses,
                    &r.poses,
                    DISTINCT_MM,
                    DISTINCT_DEG,
                )
            })
        });
        if !dup {
            distinct.push(r);
        }
    }
    distinct
}

/// The incomplete-reconstruction warning: stretches of line in the best solution that no
/// other fragment explains (no partner line, no surface near), where a missing piece belongs.
fn incomplete_warning(
    frags: &[PreparedFragment],
    best: &Ranked,
    params: &Params,
) -> Option<Warning> {
    let total = best.contacts.unexplained_mm();
    if total < params.incomplete_warning_mm {
        return None;
    }
    let stretches = stretches_out(frags, &best.contacts);
    let mut by_fragment: BTreeMap<&str, f64> = BTreeMap::new();
    for s in &stretches {
        *by_fragment.entry(s.fragment.as_str()).or_default() += s.length_mm;
    }
    let mut w = Warning::new(
        WarningCode::IncompleteReconstruction,
        format!(
            "{total:.0} mm of fracture line has neither a partner line nor another fragment's \
             surface near it in the best solution ({}): a piece seems to be missing from the \
             case (lost, not segmented, or excluded by area). The other fragments are placed by \
             their remaining contacts; check the stretches listed here",
            by_fragment
                .iter()
                .map(|(id, mm)| format!("`{id}` {mm:.0} mm"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    );
    w.stretches = stretches;
    Some(w)
}

/// Per fragment, the bound on how far its pose in solution `k` may be off (mm, degrees):
/// the spread among the solutions whose score lies within the noise of this one (for the
/// best, or above it: see [`rivals`]) and over
/// `near` (its poses at other widths of bone loss that fit as well), the covariance of its
/// contacts and the gaps across them, over a floor for what the data cannot resolve.
fn uncertainty(
    frags: &[PreparedFragment],
    distinct: &[Ranked],
    k: usize,
    near: &[Vec<Rigid>],
    reference: usize,
    full: Members,
) -> Vec<Option<(f64, f64)>> {
    let me = &distinct[k];
    let sigma = pose_sigma(frags, &me.poses, full, reference, BOUND_TRIM_MM);
    let rms = me.contacts.rms();
    let mut out = vec![None; frags.len()];
    for f in members_of(full).filter(|&f| f != reference) {
        let (s_mm, s_deg) = sigma[f].unwrap_or((0.0, 0.0));
        let gap = me
            .contacts
            .contacts
            .iter()
            .filter(|c| c.0 == f || c.1 == f)
            .map(|c| c.4)
            .fold(0.0, f64::max);
        let lever = fragment_radius(&frags[f]);
        // A contact residual above the annotation noise widens the bound like a gap does.
        let slack = gap + (rms - UNCERTAINTY_RMS_NOISE).max(0.0);
        let mut mm = UNCERTAINTY_FLOOR_MM + slack + 3.0 * s_mm;
        let mut deg = libm::atan((UNCERTAINTY_FLOOR_MM + slack) / lever).to_degrees() + 3.0 * s_deg;
        // The best also counts every solution that explains the lines better (ranked below
        // it as implausible, see `prefer_plausible`): their poses are as likely as its own.
        let others = distinct
            .iter()
            .filter(|d| {
                if k == 0 {
                    rivals(d, me)
                } else {
                    within_noise(d, me)
                }
            })
            .map(|d| &d.poses)
            .chain(near);
        for other in others {
            let (d, r) = pose_difference(
                &frags[f],
                &rel(&me.poses, reference, f),
                &rel(other, reference, f),
            );
            mm = mm.max(d);
            deg = deg.max(r);
        }
        // An unpinned fragment (singular contacts) gets the largest bound there is; JSON has
        // no infinity.
        out[f] = Some((mm.min(UNPINNED_MM), deg.min(180.0)));
    }
    out
}

/// Whether `other` scores within the noise of `me`: its score is at least
/// (1 - NOISE_FRACTION) of the better one's.
fn within_noise(other: &Ranked, me: &Ranked) -> bool {
    let hi = other.score.max(me.score);
    hi > 0.0 && (other.score - me.score).abs() <= NOISE_FRACTION * hi
}

/// Whether `other` explains the lines within the noise of `me`, or better: a solution the
/// ranking put below the best for turning a fragment implausibly far may still explain the
/// lines better, and then the best is no surer than the noise says.
fn rivals(other: &Ranked, me: &Ranked) -> bool {
    other.score >= me.score || within_noise(other, me)
}

/// The shortest lever arm a fragment's rotation bound assumes, mm: a few line points close
/// together would otherwise turn a small displacement into a large rotation.
const MIN_LEVER_ARM_MM: f64 = 5.0;

/// RMS distance of a fragment's line points from their centroid, mm (the lever arm that
/// turns a displacement at the contact into a rotation).
fn fragment_radius(f: &PreparedFragment) -> f64 {
    let n = f.line_points.len().max(1) as f64;
    let c = f
        .line_points
        .iter()
        .map(|p| p.coords)
        .sum::<nalgebra::Vector3<f64>>()
        / n;
    (f.line_points
        .iter()
        .map(|p| (p.coords - c).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt()
        .max(MIN_LEVER_ARM_MM)
}

/// Another solution that differs by more than the clinical cut-off on some fragment and
/// scores within the noise of the best, or above it ([`rivals`]).
fn ambiguity_warning(
    frags: &[PreparedFragment],
    distinct: &[Ranked],
    reference: usize,
    full: Members,
    params: &Params,
) -> Option<Warning> {
    let best = &distinct[0];
    let mut ids: Vec<String> = distinct
        .iter()
        .skip(1)
        .filter(|d| rivals(d, best))
        .flat_map(|d| {
            members_of(full)
                .filter(|&f| {
                    apart(
                        frags,
                        reference,
                        f,
                        &best.poses,
                        &d.poses,
                        params.same_pose_mm,
                        params.same_pose_deg,
                    )
                })
                .map(|f| frags[f].id.clone())
                .collect::<Vec<_>>()
        })
        .collect();
    if ids.is_empty() {
        return None;
    }
    ids.sort();
    ids.dedup();
    Some(Warning::new(
        WarningCode::AmbiguousSolution,
        format!(
            "another solution explains the fracture lines nearly as well (contact within {:.0} \
             %) or better and places {} more than {} mm or {} degrees elsewhere: compare the \
             ranked solutions before planning",
            NOISE_FRACTION * 100.0,
            ids.iter()
                .map(|i| format!("`{i}`"))
                .collect::<Vec<_>>()
                .join(", "),
            params.same_pose_mm,
            params.same_pose_deg,
        ),
    ))
}

/// Some fragment of the best solution is not pinned within the clinical cut-off.
fn uncertain_pose_warning(
    frags: &[PreparedFragment],
    bounds: &[Option<(f64, f64)>],
    params: &Params,
) -> Option<Warning> {
    let loose: Vec<String> = bounds
        .iter()
        .enumerate()
        .filter_map(|(f, b)| {
            let (mm, deg) = (*b)?;
            (mm > UNCERTAIN_POSE_FACTOR * params.same_pose_mm
                || deg > UNCERTAIN_POSE_FACTOR * params.same_pose_deg)
                .then(|| format!("`{}` ({mm:.1} mm, {deg:.1} degrees)", frags[f].id))
        })
        .collect();
    (!loose.is_empty()).then(|| {
        Warning::new(
            WarningCode::UncertainPose,
            format!(
                "the contacts do not pin {} within {} mm and {} degrees: check these fragments \
                 in the viewer",
                loose.join(", "),
                UNCERTAIN_POSE_FACTOR * params.same_pose_mm,
                UNCERTAIN_POSE_FACTOR * params.same_pose_deg
            ),
        )
    })
}

/// The bounds of the fragments that have one, by id, rounded to 0.1 mm and 0.1 degrees.
fn rounded_bounds(
    frags: &[PreparedFragment],
    bounds: &[Option<(f64, f64)>],
) -> BTreeMap<String, Uncertainty> {
    bounds
        .iter()
        .enumerate()
        .filter_map(|(f, b)| {
            let (mm, deg) = (*b)?;
            Some((
                frags[f].id.clone(),
                Uncertainty {
                    mm: (mm * 10.0).round() / 10.0,
                    deg: (deg * 10.0).round() / 10.0,
                },
            ))
        })
        .collect()
}

/// The result document's view of distinct solution `k`.
fn solution(
    frags: &[PreparedFragment],
    distinct: &[Ranked],
    k: usize,
    bounds: &[Option<(f64, f64)>],
    reference: usize,
    full: Members,
    params: &Params,
) -> Solution {
    let me = &distinct[k];
    let next_different = distinct.iter().skip(k + 1).find(|d| {
        members_of(full).any(|g| {
            apart(
                frags,
                reference,
                g,
                &me.poses,
                &d.poses,
                params.same_pose_mm,
                params.same_pose_deg,
            )
        })
    });
    let confidence = match next_different {
        Some(d) if me.score > 0.0 => ((me.score - d.score) / me.score).clamp(0.0, 1.0),
        Some(_) => 0.0,
        None => 1.0,
    };
    let mut transforms = BTreeMap::new();
    for g in members_of(full) {
        transforms.insert(frags[g].id.clone(), to_rows(&rel(&me.poses, reference, g)));
    }
    let unmatched = me
        .contacts
        .unmatched_mm
        .iter()
        .map(|&(g, len)| (frags[g].id.clone(), (len * 10.0).round() / 10.0))
        .collect();
    let mut sw = Vec::new();
    if next_different.is_some() && confidence < LOW_MARGIN {
        sw.push(Warning::new(
            WarningCode::LowMargin,
            format!(
                "the next different solution explains the fracture lines almost as well \
                 (contact within {:.1} %); compare them",
                confidence * 100.0
            ),
        ));
    }
    let uncertainty = rounded_bounds(frags, bounds);
    Solution {
        rank: k + 1,
        // No point with a partner at all: the paper's frem is all there is.
        frem: if me.contacts.frem_matched.is_finite() {
            me.contacts.frem_matched
        } else {
            me.frem_all
        },
        transforms,
        merge_tree: me.tree.clone(),
        warnings: sw,
        confidence,
        unmatched_line_mm: unmatched,
        frem_all: me.frem_all,
        contact_mm: (me.contacts.contact_mm * 10.0).round() / 10.0,
        uncertainty,
        contacts: contacts_out(frags, &me.contacts),
        unexplained_line: stretches_out(frags, &me.contacts),
        origin: None,
    }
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

/// The turn of fragment `f` from where it was uploaded to where `poses` put it relative to
/// the reference, degrees.
fn reduction_deg(poses: &[Rigid], reference: usize, f: usize) -> f64 {
    rel(poses, reference, f).rotation.angle().to_degrees()
}

/// The largest [`reduction_deg`] of any fragment, degrees.
fn max_reduction_deg(poses: &[Rigid], reference: usize) -> f64 {
    (0..poses.len())
        .map(|f| reduction_deg(poses, reference, f))
        .fold(0.0, f64::max)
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
            WarningCode::IncompleteReconstruction,
            format!(
                "the head's sphere (radius {:.1} mm) has an area of {:.0} mm2, at least twice the \
                 {:.0} mm2 of all fragments but the shaft: relevant fragments may be missing and \
                 the best solution may not be the one with the smallest frem; inspect the solutions",
                sphere.radius, expected, fragments
            ),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, UnitQuaternion, Vector3};

    /// Points every `step_deg` on an arc of `arc_deg` of a circle of radius `r` about `c`, in
    /// the plane `tilt` turns the xy plane to.
    fn arc(c: Point3<f64>, r: f64, arc_deg: f64, tilt: &UnitQuaternion<f64>) -> Vec<Point3<f64>> {
        let n = (arc_deg / 2.0).round() as usize;
        (0..=n)
            .map(|k| {
                let t = (k as f64 * 2.0).to_radians();
                c + tilt * Vector3::new(r * t.cos(), r * t.sin(), 0.0)
            })
            .collect()
    }

    /// A ranked solution with fragment 1 turned `deg` about z relative to fragment 0 (the
    /// reference, itself placed anywhere), scoring `score`.
    fn turned(deg: f64, score: f64) -> Ranked {
        let at = Rigid::from_parts(
            nalgebra::Translation3::new(5.0, -3.0, 2.0),
            UnitQuaternion::from_euler_angles(0.3, 0.1, -0.4),
        );
        let turn = Rigid::from_parts(
            nalgebra::Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), deg.to_radians()),
        );
        Ranked {
            poses: vec![at, at * turn],
            tree: format!("{deg}"),
            score,
            frem_all: 0.0,
            contacts: ContactSummary {
                frem_matched: 0.0,
                contact_mm: 0.0,
                unmatched_mm: Vec::new(),
                stretches: Vec::new(),
                contacts: Vec::new(),
            },
        }
    }

    #[test]
    fn in_place_the_plausible_reductions_rank_first_each_part_in_its_order() {
        let cancel = CancelToken::new();
        let ctx = |in_place| RankContext {
            full: 0b11,
            reference: 0,
            cancel: &cancel,
            in_place,
        };
        let order = |v: &[Ranked]| v.iter().map(|r| r.tree.clone()).collect::<Vec<_>>();
        let ranked = || {
            vec![
                turned(170.0, 9.0),
                turned(20.0, 8.0),
                turned(120.0, 7.0),
                turned(60.0, 6.0),
            ]
        };
        let mut r = ranked();
        assert!((max_reduction_deg(&r[0].poses, 0) - 170.0).abs() < 1e-9);
        ctx(true).prefer_plausible(&mut r);
        assert_eq!(order(&r), ["20", "60", "170", "120"]);
        // Within the noise of the first (3 %) the contact still ranks: no tie-break by turn.
        let mut r = vec![
            turned(170.0, 9.0),
            turned(60.0, 8.0),
            turned(40.0, 7.9),
            turned(20.0, 7.0),
        ];
        ctx(true).prefer_plausible(&mut r);
        assert_eq!(order(&r), ["60", "40", "20", "170"]);
        // Not in place (or switched off): the contact alone ranks.
        let mut r = ranked();
        ctx(false).prefer_plausible(&mut r);
        assert_eq!(order(&r), ["170", "20", "120", "60"]);
    }

    #[test]
    fn the_turns_go_about_the_middle_of_an_arc_not_about_its_centroid() {
        let tilt = UnitQuaternion::from_euler_angles(0.4, -0.3, 1.1);
        let c = Point3::new(3.0, -7.0, 40.0);
        // Three quarters of a shaft's loop, 12 mm radius: the centroid is 3.6 mm off.
        let pts = arc(c, 12.0, 270.0, &tilt);
        let (centroid, axes) = crate::geometry::principal_axes(&pts);
        assert!((centroid - c).norm() > 3.0, "{}", (centroid - c).norm());
        let got = turn_centre(&pts, centroid, &axes);
        assert!((got - c).norm() < 1e-6, "{}", (got - c).norm());
        // Three quarters of an elliptic section (axes 10 and 12.5 mm): near the middle, far
        // nearer than the centroid.
        let pts: Vec<Point3<f64>> = (0..=135)
            .map(|k| {
                let t = (k as f64 * 2.0).to_radians();
                c + tilt * Vector3::new(12.5 * t.cos(), 10.0 * t.sin(), 0.0)
            })
            .collect();
        let (centroid, axes) = crate::geometry::principal_axes(&pts);
        let got = turn_centre(&pts, centroid, &axes);
        assert!(
            (got - c).norm() < 0.5 * (centroid - c).norm(),
            "{} against {}",
            (got - c).norm(),
            (centroid - c).norm()
        );
        // A whole loop: the centre, where the centroid also is.
        let pts = arc(c, 12.0, 358.0, &tilt);
        let (centroid, axes) = crate::geometry::principal_axes(&pts);
        assert!((turn_centre(&pts, centroid, &axes) - c).norm() < 1e-6);
    }

    #[test]
    fn a_short_arc_or_a_straight_line_keeps_the_centroid() {
        let tilt = UnitQuaternion::from_euler_angles(0.2, 0.5, -0.7);
        let c = Point3::new(-4.0, 2.0, 10.0);
        for pts in [
            arc(c, 12.0, 40.0, &tilt),
            (0..30)
                .map(|k| c + tilt * Vector3::new(k as f64, 0.01 * (k % 2) as f64, 0.0))
                .collect(),
        ] {
            let (centroid, axes) = crate::geometry::principal_axes(&pts);
            assert_eq!(turn_centre(&pts, centroid, &axes), centroid);
        }
        // An arc of 120 degrees is long enough to say where its middle is.
        let pts = arc(c, 12.0, 120.0, &tilt);
        let (centroid, axes) = crate::geometry::principal_axes(&pts);
        assert!((turn_centre(&pts, centroid, &axes) - c).norm() < 1e-6);
    }
}
