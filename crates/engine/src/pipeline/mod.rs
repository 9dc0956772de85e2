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

mod ranking;
mod solutions;

use ranking::*;
use solutions::*;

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
