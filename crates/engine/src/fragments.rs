//! Fragments (section 3.2): area filtering by OBB, roles and the reference fragment, and the
//! per-fragment preparation every later stage reads (resampled, oriented lines, their scale
//! spaces, the outer cortex).

use crate::fracture_line::{dedup, orient, resample, smooth, FractureLine};
use crate::geometry::{fit_sphere, Obb, PointIndex};
use crate::params::Params;
use crate::result::{Excluded, Warning};
use crate::scale_space::ScaleSpace;
use crate::surface::Surface;
use crate::{Case, EngineError, Fragment, Role};
use nalgebra::Point3;

/// A fragment ready for matching, in its own (uploaded) coordinates.
pub struct PreparedFragment {
    /// Index into the case's fragment list.
    pub case_index: usize,
    /// The fragment id.
    pub id: String,
    /// Given or inferred role.
    pub role: Role,
    /// The paper's area: product of the two longest OBB sides, mm².
    pub obb_area: f64,
    /// Resampled, oriented fracture lines.
    pub lines: Vec<FractureLine>,
    /// Scale space of each line.
    pub spaces: Vec<ScaleSpace>,
    /// The outer cortex.
    pub surface: Surface,
    /// All line points (of every line), for nearest-neighbour queries.
    pub line_points: Vec<Point3<f64>>,
    /// Outer-cortex normal at each of `line_points`.
    pub line_normals: Vec<nalgebra::Vector3<f64>>,
    /// Unit direction across the break, away from the fragment, at each of `line_points`
    /// (v = T x n_o on the oriented line).
    pub line_conormals: Vec<nalgebra::Vector3<f64>>,
    /// Per input fracture line, the range of its points in `line_points` and whether it is a
    /// loop.
    pub line_ranges: Vec<(std::ops::Range<usize>, bool)>,
    /// Index over `line_points`.
    pub line_index: PointIndex,
    /// Axis-aligned bounds of `line_points` (min, max), for cheap rejection of far queries.
    pub line_bounds: (Point3<f64>, Point3<f64>),
    /// Index over the surface samples.
    pub sample_index: PointIndex,
    /// Bone lost along the lines, mm per side: `line_points` lie this far across the break
    /// from the clicked lines, where the break ran ([`PreparedFragment::set_bone_loss`]).
    pub bone_loss_mm: f64,
}

/// Which fragments take part, and which is the reference.
pub struct Selection {
    /// Case indices of the fragments that take part, in case order.
    pub included: Vec<usize>,
    /// Roles of all case fragments (given or inferred).
    pub roles: Vec<Role>,
    /// OBB areas of all case fragments.
    pub areas: Vec<f64>,
    /// Case index of the reference fragment.
    pub reference: usize,
    /// Excluded fragments with reasons.
    pub excluded: Vec<Excluded>,
    /// Warnings (inferred roles).
    pub warnings: Vec<Warning>,
}

/// Filter by area (section 3.2), infer missing roles and choose the reference fragment.
pub fn select(case: &Case, params: &Params) -> Result<Selection, EngineError> {
    let obbs: Vec<Obb> = case
        .fragments
        .iter()
        .map(|f| Obb::of(&f.mesh.vertices))
        .collect();
    let areas: Vec<f64> = obbs.iter().map(Obb::area).collect();
    let mut excluded = Vec::new();
    let mut included = Vec::new();
    for (i, f) in case.fragments.iter().enumerate() {
        if areas[i] < params.min_fragment_area && f.role != Some(Role::Shaft) {
            excluded.push(Excluded {
                id: f.id.clone(),
                reason: format!(
                    "area {:.0} mm2 below min_fragment_area {:.0} mm2",
                    areas[i], params.min_fragment_area
                ),
            });
        } else {
            included.push(i);
        }
    }
    if included.len() < 2 {
        return Err(EngineError::TooFewFragments(format!(
            "{} of {} fragments remain after filtering by area (min_fragment_area {} mm2); \
             at least two are needed",
            included.len(),
            case.fragments.len(),
            params.min_fragment_area
        )));
    }
    let mut warnings = Vec::new();
    let mut roles: Vec<Role> = case
        .fragments
        .iter()
        .map(|f| f.role.unwrap_or(Role::Other))
        .collect();
    let given = |r: Role| case.fragments.iter().any(|f| f.role == Some(r));
    if !given(Role::Shaft) {
        warnings.extend(infer_shaft(case, &included, &obbs, &mut roles));
    }
    if !given(Role::Head) {
        warnings.extend(infer_head(case, &included, &mut roles));
    }
    let reference = included
        .iter()
        .copied()
        .find(|&i| roles[i] == Role::Shaft)
        .unwrap_or_else(|| {
            *included
                .iter()
                .max_by(|&&a, &&b| areas[a].total_cmp(&areas[b]).then(b.cmp(&a)))
                .expect("at least two included")
        });
    Ok(Selection {
        included,
        roles,
        areas,
        reference,
        excluded,
        warnings,
    })
}

/// The shaft, when no fragment has its role: the most elongated included one (its length
/// depends on the scan), unless that one has a role of its own.
fn infer_shaft(
    case: &Case,
    included: &[usize],
    obbs: &[Obb],
    roles: &mut [Role],
) -> Option<Warning> {
    let &s = included.iter().max_by(|&&a, &&b| {
        obbs[a]
            .elongation()
            .total_cmp(&obbs[b].elongation())
            .then(b.cmp(&a))
    })?;
    if case.fragments[s].role.is_some() {
        return None;
    }
    roles[s] = Role::Shaft;
    Some(Warning::new(
        crate::result::WarningCode::RoleInferred,
        format!(
            "no fragment has role `shaft`; `{}` was taken as the shaft (most elongated, \
             {:.1}:1). Set `role` in the manifest if this is wrong",
            case.fragments[s].id,
            obbs[s].elongation()
        ),
    ))
}

/// The head, when no fragment has its role: the fragment without a role whose surface is
/// best fitted by a sphere of humeral size, if the fit is close enough.
fn infer_head(case: &Case, included: &[usize], roles: &mut [Role]) -> Option<Warning> {
    let (h, rel) = included
        .iter()
        .filter(|&&i| roles[i] != Role::Shaft && case.fragments[i].role.is_none())
        .filter_map(|&i| {
            let s = fit_sphere(&case.fragments[i].mesh.vertices)?;
            HEAD_RADIUS_MM
                .contains(&s.radius)
                .then_some((i, s.rms / s.radius))
        })
        .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))?;
    if rel >= HEAD_MAX_RELATIVE_RMS {
        return None;
    }
    roles[h] = Role::Head;
    Some(Warning::new(
        crate::result::WarningCode::RoleInferred,
        format!(
            "no fragment has role `head`; `{}` was taken as the head (best sphere fit). \
             Set `role` in the manifest if this is wrong",
            case.fragments[h].id
        ),
    ))
}

/// A closed fragment's other wall is tried as its outer cortex (the pipeline's stage 3b) only
/// when at least this much of it lies away from the line, mm² (a sliver's side says nothing).
pub const MIN_OTHER_SIDE_MM2: f64 = 40.0;

/// Radii of the sphere fitted to a fragment that may be the humeral head, mm: generously
/// around an adult head's, so that a fragment of the shaft or a tuberosity (a flatter or a
/// tighter curve) is not taken for it.
const HEAD_RADIUS_MM: std::ops::RangeInclusive<f64> = 15.0..=40.0;
/// The largest RMS of that fit relative to its radius for the fragment to be the head: a
/// head is a sphere to within a few per cent, fragments of other parts are not.
const HEAD_MAX_RELATIVE_RMS: f64 = 0.08;

/// Resample and orient the fragment's lines, analyse its surface, build its scale spaces.
pub fn prepare(
    case_index: usize,
    fragment: &Fragment,
    role: Role,
    obb_area: f64,
    params: &Params,
) -> Result<PreparedFragment, EngineError> {
    prepare_sides(
        case_index,
        fragment,
        role,
        obb_area,
        params,
        f64::INFINITY,
        None,
    )
    .map(|(p, _)| p)
}

/// As [`prepare`], and also the fragment prepared with its outer cortex on the other wall of
/// a closed mesh when that wall has at least `min_other_mm2` of area; both from one analysis
/// of the mesh (`Surface::both_sides`). `cortex`: a solid's outer cortex as its lines were
/// found on it, per face (see `fracture_surface::LineFinding::cortex`).
pub fn prepare_sides(
    case_index: usize,
    fragment: &Fragment,
    role: Role,
    obb_area: f64,
    params: &Params,
    min_other_mm2: f64,
    cortex: Option<&[bool]>,
) -> Result<(PreparedFragment, Option<PreparedFragment>), EngineError> {
    // Lines too short to hold a matching interval (several short lines per fragment, open
    // pieces of an annotation with gaps) still count for contacts and refinement below; only
    // the matchable ones get a scale space. A fragment needs at least one.
    let min_len = params.min_interval + 1;
    let mut resampled = Vec::new();
    let mut barrier: Vec<Point3<f64>> = Vec::new();
    let mut longest = 0usize;
    for input in &fragment.fracture_lines {
        let raw = dedup(&input.points, input.closed);
        let pts = resample(
            &smooth(&raw, input.closed, params.line_smoothing),
            input.closed,
            params.r_fl,
        );
        longest = longest.max(pts.len());
        // The barrier that cuts the mesh into outer cortex and fracture face follows the line
        // as clicked: smoothing cuts the corners at triple junctions by up to a few mm, and a
        // solid fragment's outer cortex then leaks into its fracture face there.
        barrier.extend(resample(&raw, input.closed, params.r_fl));
        if pts.len() >= min_len {
            resampled.push((pts, input.closed));
        }
    }
    if fragment.fracture_lines.is_empty() {
        return Err(EngineError::BadFragment {
            fragment: fragment.id.clone(),
            message: "the fragment has no fracture line".into(),
        });
    }
    if resampled.is_empty() {
        return Err(EngineError::BadFragment {
            fragment: fragment.id.clone(),
            message: format!(
                "its longest fracture line is {:.1} mm long after resampling at r_fl = {} mm; \
                 at least {} mm are needed to match it. Check the lines' units and that they \
                 follow the fracture",
                longest as f64 * params.r_fl,
                params.r_fl,
                min_len as f64 * params.r_fl
            ),
        });
    }
    let (likely, other) =
        Surface::both_sides_given(&fragment.mesh, &barrier, min_other_mm2, cortex);
    let build = |surface| {
        with_surface(
            case_index, fragment, role, obb_area, params, &resampled, surface,
        )
    };
    let other = other.map(build);
    Ok((build(likely), other))
}

/// The line points moved `mm` across the break along their conormals (which point away from
/// the fragment): where the break ran when a band that wide was lost along the line.
fn restored(
    points: &[Point3<f64>],
    conormals: &[nalgebra::Vector3<f64>],
    mm: f64,
) -> Vec<Point3<f64>> {
    points
        .iter()
        .zip(conormals)
        .map(|(p, v)| p + v * mm)
        .collect()
}

fn bounds_of(points: &[Point3<f64>]) -> (Point3<f64>, Point3<f64>) {
    points.iter().fold(
        (
            Point3::from([f64::INFINITY; 3]),
            Point3::from([f64::NEG_INFINITY; 3]),
        ),
        |(lo, hi), p| (lo.inf(p), hi.sup(p)),
    )
}

impl PreparedFragment {
    /// Take `mm` of bone as lost along the lines instead of `self.bone_loss_mm`: the line
    /// points move across the break by the difference. Only the geometry of the contacts
    /// changes (refinement, contacts, frem); the scale spaces stay those of the clicked
    /// lines, as the search used them.
    pub fn set_bone_loss(&mut self, mm: f64) {
        if mm == self.bone_loss_mm {
            return;
        }
        self.line_points = restored(
            &self.line_points,
            &self.line_conormals,
            mm - self.bone_loss_mm,
        );
        self.line_index = PointIndex::new(&self.line_points);
        self.line_bounds = bounds_of(&self.line_points);
        self.bone_loss_mm = mm;
    }
}

/// The prepared fragment on one of its surfaces: the lines oriented by it, their scale
/// spaces and the indices the search queries.
fn with_surface(
    case_index: usize,
    fragment: &Fragment,
    role: Role,
    obb_area: f64,
    params: &Params,
    resampled: &[(Vec<Point3<f64>>, bool)],
    surface: Surface,
) -> PreparedFragment {
    let lines: Vec<FractureLine> = resampled
        .iter()
        .map(|(pts, closed)| orient(pts.clone(), *closed, &surface, params))
        .collect();
    let spaces = lines.iter().map(|l| ScaleSpace::new(l, params)).collect();
    // Contacts, refinement and frem use the lines resampled WITHOUT smoothing: smoothing
    // helps the curvature but rounds the corners at triple junctions, a bias that does not
    // average out (measured with `boneset eval --ablation`), while point noise does.
    let geometry_lines: Vec<crate::fracture_line::FractureLine> = fragment
        .fracture_lines
        .iter()
        .map(|input| {
            let raw = dedup(&input.points, input.closed);
            orient(
                resample(&raw, input.closed, params.r_fl),
                input.closed,
                &surface,
                params,
            )
        })
        .collect();
    let clicked: Vec<Point3<f64>> = geometry_lines
        .iter()
        .flat_map(|l| l.points.iter().copied())
        .collect();
    let line_normals = geometry_lines
        .iter()
        .flat_map(|l| l.outer_normal.iter().copied())
        .collect();
    let line_conormals: Vec<nalgebra::Vector3<f64>> = geometry_lines
        .iter()
        .flat_map(|l| {
            let mut l = l.clone();
            l.recompute_conormal();
            l.sign_vector
        })
        .collect();
    let bone_loss_mm = params.bone_loss_mm.unwrap_or(0.0);
    let line_points = restored(&clicked, &line_conormals, bone_loss_mm);
    let mut line_ranges = Vec::with_capacity(geometry_lines.len());
    let mut start = 0;
    for l in &geometry_lines {
        line_ranges.push((start..start + l.len(), l.closed));
        start += l.len();
    }
    let sample_points: Vec<Point3<f64>> = surface.samples.iter().map(|s| s.point).collect();
    let line_bounds = bounds_of(&line_points);
    PreparedFragment {
        bone_loss_mm,
        case_index,
        id: fragment.id.clone(),
        role,
        obb_area,
        lines,
        spaces,
        line_index: PointIndex::new(&line_points),
        line_normals,
        line_conormals,
        line_ranges,
        line_bounds,
        line_points,
        sample_index: PointIndex::new(&sample_points),
        surface,
    }
}
