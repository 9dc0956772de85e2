//! The solutions of the result document: each with its bounds, contacts and bone loss, and
//! the warnings a surgeon needs (incomplete, ambiguous, uncertain, implausible, no sphere).

use super::*;

/// Fragments of a fracture in place (a segmentation's) are displaced by tens of degrees, the
/// head of a valgus-impacted or varus fracture by up to about 60-90: a best solution that
/// turns a fragment further than this from where it lies has most likely matched its lines
/// the wrong way round (a small fragment set upside down on its contact), degrees.
pub(super) const IMPLAUSIBLE_REDUCTION_DEG: f64 = 90.0;

/// The warning for a best solution of a case in place that turns some fragment by more than
/// [`IMPLAUSIBLE_REDUCTION_DEG`].
pub(super) fn implausible_reduction(best: &Reconstruction) -> Option<Warning> {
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

/// The incomplete-reconstruction warning: stretches of line in the best solution that no
/// other fragment explains (no partner line, no surface near), where a missing piece belongs.
pub(super) fn incomplete_warning(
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
pub(super) fn uncertainty(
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
pub(super) fn ambiguity_warning(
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
pub(super) fn uncertain_pose_warning(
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
pub(super) fn solution(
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
pub(super) fn apart(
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
pub(super) fn reduction_deg(poses: &[Rigid], reference: usize, f: usize) -> f64 {
    rel(poses, reference, f).rotation.angle().to_degrees()
}

/// The largest [`reduction_deg`] of any fragment, degrees.
pub(super) fn max_reduction_deg(poses: &[Rigid], reference: usize) -> f64 {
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
pub(super) fn sphere_warning(frags: &[PreparedFragment]) -> Option<Warning> {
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
