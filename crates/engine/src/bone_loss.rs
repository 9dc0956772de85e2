//! Bone lost along the fracture (crushed cortex, impaction; beyond the paper).
//!
//! When a band of bone is lost on both sides of a break, the lines a clinician clicks run
//! along the two edges of the band, a gap apart, and a fit of the lines closes the gap: the
//! fragments settle into it (2-4 mm with 1 mm lost per side). The lines' positions and the
//! outer cortex do not see it, since closing the gap slides a fragment along the surface.
//! The lines' shape does: the two edges of a jagged break interlock only when each is moved
//! back across the band by the width it lost, so the contacts fit best at the true width.
//! The estimate tries widths on the best solution and keeps the one whose contacts fit best;
//! a width the job states (`bone_loss_mm`, e.g. read off the CT) is used as given.

use crate::assembly::Members;
use crate::contacts::summarise;
use crate::fragments::PreparedFragment;
use crate::geometry::Rigid;
use crate::params::Params;
use crate::refine::refine;
use crate::result::{BoneLoss, BoneLossSource};

/// Widths tried, mm per side: up to 1 mm (crushed cortex) and half as much again.
const CANDIDATES_MM: [f64; 7] = [0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5];
/// Widths whose contact residual is within this of the best one's (mm) fit as well: the
/// residual's own scatter between neighbouring widths on cases without loss.
const RESIDUAL_NOISE_MM: f64 = 0.03;
/// A width is taken only when its contacts fit better than with none by more than this, mm:
/// on complete cases without loss the best width's gain was 0.001-0.017 mm (7 of 100 cases
/// above 0), with 0.25-1.5 mm lost 0.024-0.28 mm.
const MIN_GAIN_MM: f64 = 0.01;
/// Refinement iterations per width (as the final refinement).
const ITERATIONS: usize = 30;

/// What the bone-loss stage settled on.
pub(crate) struct Estimate {
    /// The result document's view.
    pub reported: BoneLoss,
    /// The poses of the solution the widths were tried on, at the chosen width.
    pub chosen: Vec<Rigid>,
    /// That solution's poses at the other widths that fit within the noise of the chosen
    /// one: where it could as well be (the uncertainty bound takes them in).
    pub near: Vec<Vec<Rigid>>,
}

impl Estimate {
    /// A width used as given (stated by the job, or none when nothing is estimated).
    pub fn given(mm: f64, source: BoneLossSource) -> Estimate {
        Estimate {
            reported: BoneLoss {
                mm_per_side: mm,
                source,
                residuals: Vec::new(),
            },
            chosen: Vec::new(),
            near: Vec::new(),
        }
    }
}

/// Try every candidate width on one solution (`poses`): the lines set
/// to it, the poses refined over all contacts, the contacts' RMS residual measured. Leaves
/// `frags` at the width that fits best (the smaller on a tie; none unless it beats none by
/// [`MIN_GAIN_MM`]).
pub(crate) fn estimate(
    frags: &mut [PreparedFragment],
    poses: &[Rigid],
    full: Members,
    reference: usize,
    params: &Params,
) -> Estimate {
    let mut tried: Vec<(f64, f64, Vec<Rigid>)> = Vec::with_capacity(CANDIDATES_MM.len());
    for &mm in &CANDIDATES_MM {
        for f in frags.iter_mut() {
            f.set_bone_loss(mm);
        }
        let mut p = poses.to_vec();
        refine(frags, &mut p, full, reference, ITERATIONS, 4.0);
        let rms = summarise(frags, &p, full, params.unmatched_distance, params.r_fl).rms();
        tried.push((mm, rms, p));
    }
    let least = tried
        .iter()
        .enumerate()
        .fold(0, |b, (k, t)| if t.1 < tried[b].1 { k } else { b });
    // The first candidate is no loss.
    let best = if tried[0].1 - tried[least].1 > MIN_GAIN_MM {
        least
    } else {
        0
    };
    let (mm, rms) = (tried[best].0, tried[best].1);
    for f in frags.iter_mut() {
        f.set_bone_loss(mm);
    }
    let near = tried
        .iter()
        .enumerate()
        .filter(|&(k, t)| k != best && t.1 <= rms + RESIDUAL_NOISE_MM)
        .map(|(_, t)| t.2.clone())
        .collect();
    Estimate {
        reported: BoneLoss {
            mm_per_side: mm,
            source: BoneLossSource::Estimated,
            residuals: tried
                .iter()
                .map(|t| [t.0, (t.1 * 1000.0).round() / 1000.0])
                .collect(),
        },
        chosen: tried[best].2.clone(),
        near,
    }
}
