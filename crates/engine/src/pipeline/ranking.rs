//! The ranking: the refined assemblies scored by their oriented contacts, the plausible
//! reductions first where the fragments lie in place, the start poses turned about the
//! reference, and the distinct solutions kept.

use super::*;

/// What every ranking of one run shares: the complete assembly's members, the reference
/// fragment and the cancel token.
pub(super) struct RankContext<'a> {
    pub(super) full: Members,
    pub(super) reference: usize,
    pub(super) cancel: &'a CancelToken,
    /// The fragments lie in place and plausible reductions rank first (see
    /// [`prefer_plausible`]).
    pub(super) in_place: bool,
}

/// Whether the best of `alt` ranks above the best of `best`.
pub(super) fn beats(alt: &[Ranked], best: &[Ranked]) -> bool {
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
    pub(super) fn search_and_rank(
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
    pub(super) fn prefer_plausible(&self, ranked: &mut [Ranked]) {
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
    pub(super) fn solutions(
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
pub(super) struct Ranked {
    /// Pose of every prepared fragment in the reference's frame... of the assembly.
    pub(super) poses: Vec<Rigid>,
    /// The merge order that produced it.
    pub(super) tree: String,
    /// Ranking score: soft contact length (mm of line with a partner, weighted by closeness);
    /// higher is better. With `ranking: frem` it is minus the paper's frem.
    pub(super) score: f64,
    /// The paper's frem over every point.
    pub(super) frem_all: f64,
    /// Partners, matched frem, gaps and unexplained stretches.
    pub(super) contacts: ContactSummary,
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
pub(super) fn turn_centre(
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
pub(super) fn distinct_solutions(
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
