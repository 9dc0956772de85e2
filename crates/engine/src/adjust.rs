//! Interactive adjustment (the paper's "user interaction in the optimisation", its answer to
//! comminuted cases): the surgeon moves some fragments of a solution by hand and locks some,
//! and the contact refinement (`refine::refine_locked`) snaps the free ones back onto
//! their contacts with the locked ones held where they are. The answer says how well it fits:
//! the refined transforms, each contact's residual and length, frem, and a per-fragment
//! uncertainty from the contacts' geometry.

use crate::assembly::{
    frem, members_of, nearest_line_point_index, normals_agree, pose_difference, unmatched_length,
    Members,
};
use crate::fragments::{prepare_sides, select, PreparedFragment};
use crate::geometry::{from_rows, to_rows, Rigid};
use crate::refine::refine_locked;
use crate::result::{Matrix4Rows, Origin, Reconstruction, Solution, Warning};
use crate::{Case, EngineError, Params};
use nalgebra::{DMatrix, Matrix3, SMatrix, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// Refinement iterations, as in the pipeline's final refinement.
pub const ITERATIONS: usize = 30;
/// First correspondence trim (mm). Wider than the pipeline's 4 mm: a hand-placed fragment can
/// be several millimetres off its contact; the trim tightens to 1.5 mm within a few iterations.
pub const START_TRIM_MM: f64 = 6.0;
/// A rotation part farther than this from orthonormal (max entry of RᵀR − I) is not rigid.
const RIGID_TOLERANCE: f64 = 1e-4;
/// Translations beyond 10 m are no nudge (and would overflow squared distances).
const MAX_TRANSLATION_MM: f64 = 1e4;

/// The most fragments an adjustment takes (their set is a bit mask).
const MAX_MEMBERS: usize = 31;
/// Below this confidence an existing solution that places a fragment elsewhere is as good:
/// the adjustment warns `low_margin`.
const LOW_MARGIN_CONFIDENCE: f64 = 0.05;

/// One contact between two fragments after the adjustment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Contact {
    /// The two fragment ids, in case order.
    pub fragments: [String; 2],
    /// Length of fracture line in contact, mm: line points of either fragment with a partner
    /// on the other within `unmatched_distance`, times r_fl, averaged over the two sides.
    pub length_mm: f64,
    /// RMS distance of those line points to their partners, mm.
    pub rms_mm: f64,
    /// Largest such distance, mm.
    pub max_mm: f64,
}

/// How firmly the contacts hold one fragment: the formal (linearised) one-sigma of its pose.
/// Residuals along a line are correlated, so it is optimistic in absolute terms (in the
/// adjustment test a nudged fragment came back within about 4 sigma of the solution): read it
/// to compare fragments and adjustments, not as a calibrated error bar.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Uncertainty {
    /// The fragment was held fixed (locked, or the reference fragment): it did not move.
    pub locked: bool,
    /// One-sigma translation of the fragment's line centroid along its least constrained
    /// direction, mm; `None` when the contacts do not constrain the fragment.
    pub translation_mm: Option<f64>,
    /// One-sigma rotation about its least constrained axis, degrees; `None` as above.
    pub rotation_deg: Option<f64>,
}

/// The outcome of an adjustment: a solution that can be saved, and how well it fits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Adjustment {
    /// The adjusted solution, ranked after the last existing one, with its [`Origin`].
    pub solution: Solution,
    /// Every pair of fragments in contact.
    pub contacts: Vec<Contact>,
    /// Per fragment id.
    pub uncertainty: BTreeMap<String, Uncertainty>,
}

fn bad(fragment: &str, message: String) -> EngineError {
    EngineError::BadFragment {
        fragment: fragment.to_string(),
        message,
    }
}

/// Why `rows` is not a rigid transform, if it is not.
fn check_rigid(rows: &Matrix4Rows) -> Result<(), String> {
    if rows.iter().flatten().any(|v| !v.is_finite()) {
        return Err("the transform has a non-finite entry".into());
    }
    if rows.iter().take(3).any(|r| r[3].abs() > MAX_TRANSLATION_MM) {
        return Err(format!(
            "the translation is beyond {MAX_TRANSLATION_MM} mm; send millimetres in the \
             reconstructed frame"
        ));
    }
    if rows[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err("the last row of the transform must be [0, 0, 0, 1]".into());
    }
    let r = Matrix3::from_fn(|i, j| rows[i][j]);
    let off = (r.transpose() * r - Matrix3::identity()).amax();
    if off > RIGID_TOLERANCE || r.determinant() <= 0.0 {
        return Err(format!(
            "the rotation part is not a proper rotation (|RᵀR − I| = {off:.2e}, det = {:.3}); \
             send a rigid transform (rotation and translation only, no scaling or mirroring)",
            r.determinant()
        ));
    }
    Ok(())
}

/// The fragments of a reconstruction analysed once for a session of adjustments: the
/// per-fragment surface analysis (outer cortex, normals, line geometry) is most of the cost
/// of an adjustment (about 95 % on the 5-fragment benchmark: 272 ms cold, 12.8 ms prepared),
/// and it depends only on the case and the parameters, not on the poses a surgeon tries.
/// Build it with [`PreparedCase::new`] and pass it to [`adjust_prepared`] for every nudge.
pub struct PreparedCase {
    /// The parameters it was prepared with.
    params: Params,
    /// Fragments in case order: every fragment that some solution of the result places.
    frags: Vec<PreparedFragment>,
}

impl PreparedCase {
    /// Prepare the fragments of `case` that the solutions of `result` (a reconstruction of it
    /// with `params`) place.
    pub fn new(
        case: &Case,
        params: &Params,
        result: &Reconstruction,
    ) -> Result<PreparedCase, EngineError> {
        params.validate().map_err(EngineError::BadParameters)?;
        let params = &as_reconstructed(params, result);
        let placed: BTreeSet<&str> = result
            .solutions
            .iter()
            .flat_map(|s| s.transforms.keys().map(String::as_str))
            .collect();
        let members: Vec<usize> = (0..case.fragments.len())
            .filter(|&i| placed.contains(case.fragments[i].id.as_str()))
            .collect();
        Ok(PreparedCase {
            params: params.clone(),
            frags: prepare_members(case, params, &members)?,
        })
    }
}

/// `params` with the bone loss the reconstruction assumed (stated or estimated), so the
/// contacts hold open as they did there.
fn as_reconstructed(params: &Params, result: &Reconstruction) -> Params {
    Params {
        bone_loss_mm: Some(result.bone_loss.mm_per_side),
        ..params.clone()
    }
}

fn prepare_members(
    case: &Case,
    params: &Params,
    members: &[usize],
) -> Result<Vec<PreparedFragment>, EngineError> {
    // Fragments uploaded without lines get the ones the reconstruction found.
    let (case, findings) = crate::fracture_surface::with_found_lines(case, params)?;
    let case: &Case = &case;
    let selection = select(case, params)?;
    members
        .par_iter()
        .map(|&ci| {
            let f = &case.fragments[ci];
            // As the reconstruction prepared it: a found solid's cortex is its lines' side.
            prepare_sides(
                ci,
                f,
                selection.roles[ci],
                selection.areas[ci],
                params,
                f64::INFINITY,
                findings.get(&f.id).and_then(|l| l.cortex.as_deref()),
            )
            .map(|(p, _)| p)
        })
        .collect()
}

/// Adjust solution `rank` of `result` (a reconstruction of `case` with `params`): fragments in
/// `edits` start from the given transforms instead of the solution's, fragments in `locked`
/// (and the reference fragment) stay where they are, the others are refined over all contacts.
///
/// Errors name the fragment and what to send instead: an unknown fragment, a transform that is
/// not rigid, an edit of the reference fragment (it defines the frame).
///
/// It prepares the case's fragments each time; a session of adjustments of one job prepares
/// them once ([`PreparedCase`]) and calls [`adjust_prepared`].
pub fn adjust(
    case: &Case,
    params: &Params,
    result: &Reconstruction,
    rank: usize,
    edits: &BTreeMap<String, Matrix4Rows>,
    locked: &BTreeSet<String>,
) -> Result<Adjustment, EngineError> {
    adjust_with(None, case, params, result, rank, edits, locked)
}

/// [`adjust`] with the fragments prepared beforehand by [`PreparedCase::new`] for the same
/// case, parameters and result; the same answer, without the per-fragment analysis. A
/// `prepared` made with other parameters, or not holding exactly the solution's fragments
/// (a case changed since), is not used: the fragments are then prepared here.
pub fn adjust_prepared(
    prepared: &PreparedCase,
    case: &Case,
    params: &Params,
    result: &Reconstruction,
    rank: usize,
    edits: &BTreeMap<String, Matrix4Rows>,
    locked: &BTreeSet<String>,
) -> Result<Adjustment, EngineError> {
    adjust_with(Some(prepared), case, params, result, rank, edits, locked)
}

fn adjust_with(
    prepared: Option<&PreparedCase>,
    case: &Case,
    params: &Params,
    result: &Reconstruction,
    rank: usize,
    edits: &BTreeMap<String, Matrix4Rows>,
    locked: &BTreeSet<String>,
) -> Result<Adjustment, EngineError> {
    params.validate().map_err(EngineError::BadParameters)?;
    let params = &as_reconstructed(params, result);
    let (base, members, reference) = checked_request(case, result, rank, edits, locked)?;
    let reusable = prepared.filter(|p| {
        p.params == *params
            && p.frags.len() == members.len()
            && p.frags
                .iter()
                .zip(&members)
                .all(|(f, &ci)| f.case_index == ci && f.id == case.fragments[ci].id)
    });
    let fresh;
    let frags: &[PreparedFragment] = match reusable {
        Some(p) => &p.frags,
        None => {
            fresh = prepare_members(case, params, &members)?;
            &fresh
        }
    };
    let mut poses: Vec<Rigid> = frags
        .iter()
        .map(|f| from_rows(edits.get(&f.id).unwrap_or(&base.transforms[&f.id])))
        .collect();
    let n = frags.len();
    let full: Members = (1 << n) - 1;
    let mut locked_mask: Members = 1 << reference;
    for (k, f) in frags.iter().enumerate() {
        if locked.contains(&f.id) {
            locked_mask |= 1 << k;
        }
    }
    refine_locked(
        frags,
        &mut poses,
        full,
        locked_mask,
        ITERATIONS,
        START_TRIM_MM,
    );
    // The reference was locked, so its pose is still the solution's identity; relative
    // transforms are the poses themselves (kept relative for safety against rounding).
    let to_ref = poses[reference].inverse();
    let rel: Vec<Rigid> = poses.iter().map(|p| to_ref * p).collect();

    let frem_mm = frem(frags, &rel, full);
    if !frem_mm.is_finite() {
        return Err(EngineError::BadParameters(
            "the adjusted fragments are too far apart to measure; move them near their contacts"
                .into(),
        ));
    }
    let contacts = contacts(frags, &rel, full, params.unmatched_distance, params.r_fl);
    let uncertainty = uncertainty(frags, &rel, full, locked_mask, params.unmatched_distance);
    let origin = Origin {
        kind: "adjustment".into(),
        from_rank: rank,
        edited: edits.keys().cloned().collect(),
        locked: members_of(locked_mask)
            .map(|k| frags[k].id.clone())
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect(),
    };
    Ok(Adjustment {
        solution: adjusted_solution(frags, &rel, frem_mm, result, base, params, origin),
        contacts,
        uncertainty,
    })
}

/// The solution of rank `rank`, the case indices of its fragments and the reference's
/// position among them, once the request is checked: every edit a rigid transform of a
/// non-reference fragment of that solution, every locked fragment one of it.
fn checked_request<'r>(
    case: &Case,
    result: &'r Reconstruction,
    rank: usize,
    edits: &BTreeMap<String, Matrix4Rows>,
    locked: &BTreeSet<String>,
) -> Result<(&'r Solution, Vec<usize>, usize), EngineError> {
    let base = result
        .solutions
        .iter()
        .find(|s| s.rank == rank)
        .ok_or_else(|| {
            EngineError::BadParameters(format!(
                "there is no solution of rank {rank}; ranks are 1..={}",
                result.solutions.len()
            ))
        })?;
    let members: Vec<usize> = (0..case.fragments.len())
        .filter(|&i| base.transforms.contains_key(&case.fragments[i].id))
        .collect();
    if members.len() != base.transforms.len() || members.len() > MAX_MEMBERS {
        return Err(EngineError::BadParameters(
            format!(
                "the case does not hold every fragment of the solution (or holds more than {MAX_MEMBERS})"
            ),
        ));
    }
    let names = || {
        members
            .iter()
            .map(|&i| format!("`{}`", case.fragments[i].id))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let reference = members
        .iter()
        .position(|&i| case.fragments[i].id == result.reference_fragment)
        .ok_or_else(|| {
            EngineError::BadParameters("the reference fragment is not in the solution".into())
        })?;
    for (id, rows) in edits {
        if !base.transforms.contains_key(id) {
            return Err(bad(
                id,
                format!(
                    "is not part of solution {rank}; its fragments are {}",
                    names()
                ),
            ));
        }
        if *id == result.reference_fragment {
            return Err(bad(
                id,
                "is the reference fragment: it defines the frame (its transform is the identity); \
                 move the other fragments instead"
                    .into(),
            ));
        }
        check_rigid(rows).map_err(|m| bad(id, m))?;
    }
    for id in locked {
        if !base.transforms.contains_key(id) {
            return Err(bad(
                id,
                format!(
                    "cannot be locked: it is not part of solution {rank}; its fragments are {}",
                    names()
                ),
            ));
        }
    }
    Ok((base, members, reference))
}

/// The adjusted poses `rel` as a solution ranked after the existing ones, with a confidence
/// as for the engine's solutions: the margin of its frem to the best existing solution that
/// puts some fragment elsewhere.
fn adjusted_solution(
    frags: &[PreparedFragment],
    rel: &[Rigid],
    frem_mm: f64,
    result: &Reconstruction,
    base: &Solution,
    params: &Params,
    origin: Origin,
) -> Solution {
    let full: Members = (1 << frags.len()) - 1;
    let different = result
        .solutions
        .iter()
        .filter(|s| {
            frags.iter().enumerate().any(|(k, f)| {
                s.transforms.get(&f.id).is_some_and(|m| {
                    let (d, r) = pose_difference(f, &rel[k], &from_rows(m));
                    d > params.same_pose_mm || r > params.same_pose_deg
                })
            })
        })
        .min_by(|a, b| a.frem.total_cmp(&b.frem));
    let confidence = match different {
        Some(d) if d.frem > 0.0 => ((d.frem - frem_mm) / d.frem).clamp(0.0, 1.0),
        Some(_) => 0.0,
        None => 1.0,
    };
    let mut warnings = Vec::new();
    if confidence < LOW_MARGIN_CONFIDENCE && different.is_some() {
        warnings.push(Warning::new(
            crate::result::WarningCode::LowMargin,
            "an existing solution that places some fragment elsewhere has almost the same frem \
             or a smaller one; compare them",
        ));
    }
    let unmatched_line_mm =
        unmatched_length(frags, rel, full, params.unmatched_distance, params.r_fl)
            .into_iter()
            .map(|(g, len)| (frags[g].id.clone(), (len * 10.0).round() / 10.0))
            .collect();
    let transforms = frags
        .iter()
        .zip(rel)
        .map(|(f, p)| (f.id.clone(), to_rows(p)))
        .collect();
    let next_rank = result.solutions.iter().map(|s| s.rank).max().unwrap_or(0) + 1;
    let summary =
        crate::contacts::summarise(frags, rel, full, params.unmatched_distance, params.r_fl);
    Solution {
        rank: next_rank,
        frem: frem_mm,
        transforms,
        merge_tree: base.merge_tree.clone(),
        warnings,
        confidence,
        unmatched_line_mm,
        origin: Some(origin),
        frem_all: crate::assembly::frem(frags, rel, full),
        contact_mm: (summary.contact_mm * 10.0).round() / 10.0,
        // The adjustment's own per-fragment uncertainty is in `Adjustment::uncertainty`.
        uncertainty: Default::default(),
        contacts: crate::contacts::contacts_out(frags, &summary),
        unexplained_line: crate::contacts::stretches_out(frags, &summary),
    }
}

/// One line point of `f` and its partner on another member within `dist` whose outer cortex
/// continues across: (partner fragment, partner index, residual vector x − y).
fn partners<'a>(
    frags: &'a [PreparedFragment],
    poses: &'a [Rigid],
    members: Members,
    dist: f64,
) -> impl Iterator<Item = (usize, usize, usize, usize, Vector3<f64>)> + 'a {
    members_of(members).flat_map(move |f| {
        let others = members & !(1 << f);
        frags[f]
            .line_points
            .iter()
            .enumerate()
            .filter_map(move |(i, p)| {
                let x = poses[f] * p;
                let (g, k, y, d) = nearest_line_point_index(frags, poses, others, &x, dist)?;
                (d <= dist && normals_agree(frags, poses, f, i, g, k)).then_some((
                    f,
                    i,
                    g,
                    k,
                    x - y,
                ))
            })
    })
}

/// Every pair of members in contact, with its length and residuals.
pub fn contacts(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    dist: f64,
    r_fl: f64,
) -> Vec<Contact> {
    let mut pairs: BTreeMap<(usize, usize), (usize, f64, f64)> = BTreeMap::new();
    for (f, _, g, _, r) in partners(frags, poses, members, dist) {
        let d = r.norm();
        let e = pairs.entry((f.min(g), f.max(g))).or_insert((0, 0.0, 0.0));
        e.0 += 1;
        e.1 += d * d;
        e.2 = e.2.max(d);
    }
    let mut out: Vec<Contact> = pairs
        .into_iter()
        .map(|((a, b), (count, sq, max))| Contact {
            fragments: [frags[a].id.clone(), frags[b].id.clone()],
            length_mm: count as f64 * r_fl / 2.0,
            rms_mm: (sq / count as f64).sqrt(),
            max_mm: max,
        })
        .collect();
    out.sort_by(|x, y| {
        let key = |c: &Contact| {
            frags
                .iter()
                .position(|f| f.id == c.fragments[0])
                .zip(frags.iter().position(|f| f.id == c.fragments[1]))
                .map(|(a, b)| (frags[a].case_index, frags[b].case_index))
        };
        key(x).cmp(&key(y))
    });
    out
}

/// Unit tangent of fragment `g`'s line at point `k`, in the world frame.
fn tangent(frag: &PreparedFragment, pose: &Rigid, k: usize) -> Vector3<f64> {
    let p = &frag.line_points;
    // Neighbours farther apart than a few r_fl belong to another line (lines are concatenated).
    let near = |a: usize, b: usize| (p[a] - p[b]).norm() < 3.0;
    let prev = if k > 0 && near(k - 1, k) { k - 1 } else { k };
    let next = if k + 1 < p.len() && near(k + 1, k) {
        k + 1
    } else {
        k
    };
    let t = pose.rotation * (p[next] - p[prev]);
    t.try_normalize(1e-12).unwrap_or_else(Vector3::zeros)
}

#[inline]
fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Per-fragment uncertainty: the covariance σ² H⁻¹ of the free poses from the contacts'
/// point-to-line residuals (the component along the partner line is dropped, so a fragment
/// that can slide along a straight contact is reported as loosely held), each pose linearised
/// about its own line centroid; σ² is the residual variance per degree of freedom.
fn uncertainty(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    locked: Members,
    dist: f64,
) -> BTreeMap<String, Uncertainty> {
    let free: Vec<usize> = members_of(members & !locked).collect();
    let mut slot = vec![usize::MAX; frags.len()];
    for (s, &f) in free.iter().enumerate() {
        slot[f] = s;
    }
    let dim = 6 * free.len();
    let normal = normal_equations(frags, poses, members, dist, &slot, dim);
    let dof = normal.rows.saturating_sub(dim).max(1) as f64;
    let sigma2 = normal.sq / dof;
    let cov = if dim > 0 {
        normal.h.cholesky().map(|c| c.inverse() * sigma2)
    } else {
        None
    };
    members_of(members)
        .map(|f| {
            let u = if slot[f] == usize::MAX {
                Uncertainty {
                    locked: true,
                    translation_mm: Some(0.0),
                    rotation_deg: Some(0.0),
                }
            } else {
                // Fewer than 3 partner points cannot hold 6 degrees of freedom.
                let (t, r) = match &cov {
                    Some(c) if normal.per_fragment[f] >= 3 => bounds(c, slot[f]),
                    _ => (None, None),
                };
                Uncertainty {
                    locked: false,
                    translation_mm: t,
                    rotation_deg: r,
                }
            };
            (frags[f].id.clone(), u)
        })
        .collect()
}

/// The Gauss-Newton normal equations of the free poses over every contact pair.
struct NormalEquations {
    /// JᵀJ, 6 rows and columns per free fragment (rotation, then translation).
    h: DMatrix<f64>,
    /// Sum of the squared projected residuals.
    sq: f64,
    /// Residual rows (two per contact pair: the component along the partner line dropped).
    rows: usize,
    /// Contact pairs per fragment.
    per_fragment: Vec<usize>,
}

/// [`NormalEquations`] of the contacts of `members` within `dist`, each free fragment's pose
/// (in `slot`, `usize::MAX` when locked) linearised about its own line centroid.
fn normal_equations(
    frags: &[PreparedFragment],
    poses: &[Rigid],
    members: Members,
    dist: f64,
    slot: &[usize],
    dim: usize,
) -> NormalEquations {
    let centre: Vec<Vector3<f64>> = frags
        .iter()
        .zip(poses)
        .map(|(f, p)| {
            let n = f.line_points.len().max(1) as f64;
            f.line_points
                .iter()
                .fold(Vector3::zeros(), |a, x| a + (p * x).coords)
                / n
        })
        .collect();
    let mut out = NormalEquations {
        h: DMatrix::<f64>::zeros(dim, dim),
        sq: 0.0,
        rows: 0,
        per_fragment: vec![0usize; frags.len()],
    };
    for (f, i, g, k, r) in partners(frags, poses, members, dist) {
        let t = tangent(&frags[g], &poses[g], k);
        let proj = Matrix3::identity() - t * t.transpose();
        let x = poses[f] * frags[f].line_points[i];
        let y = poses[g] * frags[g].line_points[k];
        let mut blocks: Vec<(usize, SMatrix<f64, 3, 6>)> = Vec::with_capacity(2);
        for (m, p, sign) in [(f, x, 1.0), (g, y, -1.0)] {
            if slot[m] == usize::MAX {
                continue;
            }
            let mut j = SMatrix::<f64, 3, 6>::zeros();
            j.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&(-skew(&(p.coords - centre[m])) * sign));
            j.fixed_view_mut::<3, 3>(0, 3)
                .copy_from(&(Matrix3::identity() * sign));
            blocks.push((slot[m], proj * j));
            out.per_fragment[m] += 1;
        }
        out.sq += (proj * r).norm_squared();
        out.rows += 2;
        for (a, ja) in &blocks {
            for (b, jb) in &blocks {
                let hab = ja.transpose() * jb;
                for u in 0..6 {
                    for v in 0..6 {
                        out.h[(6 * a + u, 6 * b + v)] += hab[(u, v)];
                    }
                }
            }
        }
    }
    out
}

/// A free fragment's bounds from the covariance `c` (its block at `6 s`): the largest
/// standard deviation of its translation (mm) and of its rotation (degrees), none where the
/// contacts do not hold it at all.
fn bounds(c: &DMatrix<f64>, s: usize) -> (Option<f64>, Option<f64>) {
    let largest = |m: Matrix3<f64>| -> Option<f64> {
        let e = m.symmetric_eigen().eigenvalues.max();
        (e.is_finite() && e >= 0.0).then(|| e.sqrt())
    };
    let rot = c.fixed_view::<3, 3>(6 * s, 6 * s).into_owned();
    let tr = c.fixed_view::<3, 3>(6 * s + 3, 6 * s + 3).into_owned();
    (
        largest(tr).filter(|v| *v < UNHELD_MM),
        largest(rot)
            .map(f64::to_degrees)
            .filter(|v| *v < UNHELD_DEG),
    )
}

/// A bound at or beyond this (mm, degrees) means the contacts do not hold the fragment.
const UNHELD_MM: f64 = 1000.0;
const UNHELD_DEG: f64 = 180.0;
