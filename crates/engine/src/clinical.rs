//! Clinical measures of a reduction, read off the reconstructed geometry as a shoulder surgeon
//! reads them off a radiograph or a CT: the head-shaft angle, the head's retroversion (where
//! the shaft reaches the elbow), the head's height above the greater tuberosity, and how far
//! each fragment moved from its fractured position. Definitions (also in docs/integrating.md):
//!
//! - shaft axis `a`: principal axis of the shaft fragment's surface (area-weighted), pointing
//!   proximally (towards the head's centre);
//! - head sphere: a robust least-squares sphere through the head fragment's outer cortex (as
//!   the engine finds it, `surface.rs`; re-fitted on the faces near it, so what is left
//!   of fracture surfaces does not pull it); articular surface: the outer faces on that
//!   sphere; head axis `h`: from the sphere's centre to their area centroid;
//! - head-shaft (neck-shaft) angle: the angle between `h` and the distal shaft direction `-a`
//!   (about 135° in a normal humerus, smaller in varus, larger in valgus);
//! - retroversion: the angle between `h` and the transepicondylar axis, both projected on the
//!   plane perpendicular to `a` (unsigned: a case does not say left or right). The
//!   transepicondylar axis is the widest direction of the distal tenth of the shaft; defined
//!   only when the shaft fragment reaches the elbow (at least 120 mm long, its distal tenth
//!   at least 1.8 times as wide as its middle);
//! - head height above the greater tuberosity: the most proximal point of the head minus the
//!   most proximal point of the greater tuberosity, along `a` (positive: the head is higher);
//!   defined when a fragment has role `greater_tuberosity`;
//! - displacement of a fragment: the motion from its uploaded (fractured) position to its
//!   reduced one, relative to the shaft: the distance its area centroid travels (mm) and the
//!   rotation angle (degrees). It is a clinical displacement only when the meshes were
//!   segmented from one scan, in one frame.

use crate::fracture_line::{dedup, resample};
use crate::fragments::select;
use crate::geometry::{fit_sphere, from_rows, Rigid};
use crate::result::Matrix4Rows;
use crate::surface::Surface;
use crate::{Case, EngineError, Mesh, Params, Role};
use nalgebra::{Matrix2, Matrix3, Point3, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Minimum shaft length (mm) for the distal end to be the elbow.
const ELBOW_MIN_LENGTH_MM: f64 = 120.0;
/// The distal tenth of a shaft that reaches the elbow is at least this much wider than its
/// middle (epicondyles about 60 mm, diaphysis about 20-25 mm).
const ELBOW_WIDTH_RATIO: f64 = 1.8;
/// The shaft's distal end and its middle, as fractions of its length from the distal end:
/// the widths the elbow test compares.
const DISTAL_SLAB: (f64, f64) = (0.0, 0.1);
const MIDDLE_SLAB: (f64, f64) = (0.4, 0.6);

/// One measure: its value, or why it is not defined for this case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Measure {
    /// The value (unit in the field name); `None` when not defined.
    pub value: Option<f64>,
    /// Why the value is not defined, in words a user can act on.
    pub undefined_reason: Option<String>,
}

impl Measure {
    fn of(v: f64) -> Self {
        if !v.is_finite() {
            return Measure::undefined("the geometry is degenerate for this measure");
        }
        Measure {
            value: Some(v),
            undefined_reason: None,
        }
    }
    fn undefined(why: impl Into<String>) -> Self {
        Measure {
            value: None,
            undefined_reason: Some(why.into()),
        }
    }
}

/// How far a fragment moved from its fractured (uploaded) position to its reduced one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Displacement {
    /// Distance travelled by the fragment's area centroid, mm.
    pub translation_mm: f64,
    /// Rotation angle, degrees.
    pub rotation_deg: f64,
}

/// The clinical measures of one solution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClinicalMeasures {
    /// Head-shaft (neck-shaft) angle, degrees.
    pub head_shaft_angle_deg: Measure,
    /// Head retroversion relative to the transepicondylar axis, degrees (unsigned).
    pub head_retroversion_deg: Measure,
    /// Height of the head's top above the greater tuberosity's top along the shaft, mm.
    pub head_height_above_greater_tuberosity_mm: Measure,
    /// Radius of the head's sphere, mm.
    pub head_radius_mm: Option<f64>,
    /// The fragments read as head, shaft and greater tuberosity (roles given or inferred).
    pub roles: BTreeMap<String, Role>,
    /// Per fragment of the solution.
    pub displacement: BTreeMap<String, Displacement>,
}

fn triangles<'a>(mesh: &'a Mesh, pose: &Rigid) -> impl Iterator<Item = (Point3<f64>, f64)> + 'a {
    let pose = *pose;
    mesh.triangles.iter().map(move |t| {
        let [a, b, c] = t.map(|i| pose * mesh.vertices[i as usize]);
        let area = (b - a).cross(&(c - a)).norm() * 0.5;
        (Point3::from((a.coords + b.coords + c.coords) / 3.0), area)
    })
}

/// Area centroid of a mesh (vertex mean for a mesh without area).
fn area_centroid(mesh: &Mesh) -> Point3<f64> {
    let (mut s, mut w) = (Vector3::zeros(), 0.0);
    for (c, a) in triangles(mesh, &Rigid::identity()) {
        s += c.coords * a;
        w += a;
    }
    if w > 0.0 {
        Point3::from(s / w)
    } else {
        let n = mesh.vertices.len().max(1) as f64;
        Point3::from(
            mesh.vertices
                .iter()
                .fold(Vector3::zeros(), |a, p| a + p.coords)
                / n,
        )
    }
}

/// Area-weighted principal axis of surfaces.
fn principal_axis(parts: &[(Point3<f64>, f64)]) -> Option<(Point3<f64>, Vector3<f64>)> {
    let w: f64 = parts.iter().map(|p| p.1).sum();
    if w <= 0.0 {
        return None;
    }
    let m = parts
        .iter()
        .fold(Vector3::zeros(), |s, p| s + p.0.coords * p.1)
        / w;
    let mut cov = Matrix3::zeros();
    for (p, a) in parts {
        let d = p.coords - m;
        cov += d * d.transpose() * *a;
    }
    let eig = cov.symmetric_eigen();
    let k = eig.eigenvalues.imax();
    Some((Point3::from(m), eig.eigenvectors.column(k).into_owned()))
}

/// The head sphere's refits keep the points within this many median residuals of it...
const SPHERE_INLIER_MEDIANS: f64 = 2.5;
/// ...or within this many mm, whichever is more (a well-fitting sphere's median is tiny).
const SPHERE_MIN_INLIER_MM: f64 = 0.5;

/// A sphere through `points`, re-fitted on the points near it (fracture surfaces and other
/// bone are off the sphere and would pull a plain fit).
fn robust_sphere(points: &[Point3<f64>]) -> Option<(Point3<f64>, f64)> {
    let mut s = fit_sphere(points)?;
    for _ in 0..15 {
        let mut res: Vec<f64> = points
            .iter()
            .map(|p| ((p - s.center).norm() - s.radius).abs())
            .collect();
        let inliers: Vec<Point3<f64>> = {
            let mut sorted = res.clone();
            sorted.sort_by(f64::total_cmp);
            let thr = (SPHERE_INLIER_MEDIANS * sorted[sorted.len() / 2]).max(SPHERE_MIN_INLIER_MM);
            points
                .iter()
                .zip(&res)
                .filter(|(_, r)| **r <= thr)
                .map(|(p, _)| *p)
                .collect()
        };
        res.clear();
        let next = fit_sphere(&inliers)?;
        let moved = (next.center - s.center).norm() + (next.radius - s.radius).abs();
        s = next;
        if moved < 1e-6 {
            break;
        }
    }
    Some((s.center, s.radius))
}

/// The clinical measures of a solution (fragment id to its transform) of `case`, with the
/// roles the engine uses (given in the manifest or inferred as in a reconstruction).
pub fn measure(
    case: &Case,
    params: &Params,
    transforms: &BTreeMap<String, Matrix4Rows>,
) -> Result<ClinicalMeasures, EngineError> {
    let selection = select(case, params)?;
    let parts: Vec<(usize, Rigid)> = case
        .fragments
        .iter()
        .enumerate()
        .filter_map(|(i, f)| transforms.get(&f.id).map(|m| (i, from_rows(m))))
        .collect();
    let role = |i: usize| selection.roles[i];
    let with_role = |r: Role| -> Vec<(usize, Rigid)> {
        parts
            .iter()
            .copied()
            .filter(|&(i, _)| role(i) == r)
            .collect()
    };
    let mut roles = BTreeMap::new();
    for &(i, _) in &parts {
        roles.insert(case.fragments[i].id.clone(), role(i));
    }
    let displacement = displacements(case, &parts);
    let heads = with_role(Role::Head);
    let shafts = with_role(Role::Shaft);
    let gts = with_role(Role::GreaterTuberosity);

    let head_outer = head_outer_cortex(case, params, &heads);
    let head_points: Vec<Point3<f64>> = head_outer.iter().map(|p| p.0).collect();
    let sphere = robust_sphere(&head_points);
    let shaft_tris: Vec<(Point3<f64>, f64)> = shafts
        .iter()
        .flat_map(|&(i, t)| triangles(&case.fragments[i].mesh, &t))
        .collect();
    let axis = principal_axis(&shaft_tris);

    let undefined_head = if heads.is_empty() {
        Some("no fragment of the solution has role `head` (and none could be inferred): set it in the manifest")
    } else if sphere.is_none() {
        Some("no sphere fits the head fragment's surface")
    } else {
        None
    };
    let mut out = ClinicalMeasures {
        head_shaft_angle_deg: Measure::undefined(""),
        head_retroversion_deg: Measure::undefined(""),
        head_height_above_greater_tuberosity_mm: Measure::undefined(""),
        head_radius_mm: sphere.map(|s| s.1),
        roles,
        displacement,
    };
    let (Some((centre, radius)), Some((shaft_mid, axis))) = (sphere, axis) else {
        out.undefined_angles(undefined_head.unwrap_or(
            "no fragment of the solution has role `shaft` with a surface: set it in the manifest",
        ));
        return Ok(out);
    };
    // Proximal is towards the head.
    let a = if (centre - shaft_mid).dot(&axis) >= 0.0 {
        axis
    } else {
        -axis
    };
    let Some(h) = articular_direction(&head_outer, centre, radius) else {
        out.undefined_angles("the head fragment has no articular surface on its sphere");
        return Ok(out);
    };
    out.head_shaft_angle_deg = Measure::of((-a).angle(&h).to_degrees());
    out.head_retroversion_deg = retroversion(&shaft_tris, &a, &h);

    out.head_height_above_greater_tuberosity_mm = head_height(case, &heads, &gts, &a);
    Ok(out)
}

/// How far each placed fragment moved from where it was uploaded: its area centroid's
/// translation and its rotation angle.
fn displacements(case: &Case, parts: &[(usize, Rigid)]) -> BTreeMap<String, Displacement> {
    parts
        .iter()
        .map(|&(i, t)| {
            let c = area_centroid(&case.fragments[i].mesh);
            (
                case.fragments[i].id.clone(),
                Displacement {
                    translation_mm: (t * c - c).norm(),
                    rotation_deg: t.rotation.angle().to_degrees(),
                },
            )
        })
        .collect()
}

/// The head's top above the greater tuberosity's along the proximal shaft axis `a`, or why
/// it is undefined.
fn head_height(
    case: &Case,
    heads: &[(usize, Rigid)],
    gts: &[(usize, Rigid)],
    a: &Vector3<f64>,
) -> Measure {
    if gts.is_empty() {
        return Measure::undefined(
            "no fragment of the solution has role `greater_tuberosity`: set it in the manifest",
        );
    }
    let top = |parts: &[(usize, Rigid)]| {
        parts
            .iter()
            .flat_map(|&(i, t)| case.fragments[i].mesh.vertices.iter().map(move |p| t * p))
            .map(|p| p.coords.dot(a))
            .fold(f64::NEG_INFINITY, f64::max)
    };
    Measure::of(top(heads) - top(gts))
}

impl ClinicalMeasures {
    /// The three head measures undefined, for the reason `why`.
    fn undefined_angles(&mut self, why: &str) {
        self.head_shaft_angle_deg = Measure::undefined(why);
        self.head_retroversion_deg = Measure::undefined(why);
        self.head_height_above_greater_tuberosity_mm = Measure::undefined(why);
    }
}

/// The head fragments' outer cortex only (the engine's own analysis of the surface), placed
/// by their transforms: face centres and areas. A shell's inner cortex is another, smaller
/// sphere, and its fracture surfaces are no sphere at all.
fn head_outer_cortex(
    case: &Case,
    params: &Params,
    heads: &[(usize, Rigid)],
) -> Vec<(Point3<f64>, f64)> {
    heads
        .iter()
        .flat_map(|&(i, t)| {
            let f = &case.fragments[i];
            let line: Vec<Point3<f64>> = f
                .fracture_lines
                .iter()
                .flat_map(|l| resample(&dedup(&l.points, l.closed), l.closed, params.r_fl))
                .collect();
            let s = Surface::new(&f.mesh, &line);
            s.outer_points
                .into_iter()
                .zip(s.outer_areas)
                .map(move |(p, a)| (t * p, a))
                .collect::<Vec<_>>()
        })
        .collect()
}

/// The direction from the head sphere's centre to the area centroid of the articular
/// surface (the head's outer faces on its sphere), if any face is on it.
fn articular_direction(
    head_outer: &[(Point3<f64>, f64)],
    centre: Point3<f64>,
    radius: f64,
) -> Option<Vector3<f64>> {
    let tol = (ARTICULAR_TOLERANCE * radius).max(ARTICULAR_MIN_TOLERANCE_MM);
    let (mut cap, mut cap_area) = (Vector3::zeros(), 0.0);
    for (c, ar) in head_outer {
        if ((c - centre).norm() - radius).abs() <= tol {
            cap += c.coords * *ar;
            cap_area += ar;
        }
    }
    (cap_area > 0.0)
        .then(|| (cap / cap_area - centre.coords).try_normalize(1e-9))
        .flatten()
}

/// A head face is on the articular surface when its distance from the sphere is within this
/// fraction of the radius (a real head is not a perfect sphere)...
const ARTICULAR_TOLERANCE: f64 = 0.05;
/// ...or within this many mm, whichever is more (mesh and segmentation noise).
const ARTICULAR_MIN_TOLERANCE_MM: f64 = 1.0;

/// Retroversion (see the module documentation), or why it is not defined.
fn retroversion(shaft: &[(Point3<f64>, f64)], a: &Vector3<f64>, h: &Vector3<f64>) -> Measure {
    // A frame of the plane perpendicular to the shaft.
    let u = a
        .cross(&Vector3::x())
        .try_normalize(1e-6)
        .unwrap_or_else(|| a.cross(&Vector3::y()).normalize());
    let v = a.cross(&u);
    let along: Vec<f64> = shaft.iter().map(|p| p.0.coords.dot(a)).collect();
    let (lo, hi) = along
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| {
            (l.min(x), h.max(x))
        });
    let length = hi - lo;
    // A NaN length (no surface) is no elbow either.
    if length.is_nan() || length < ELBOW_MIN_LENGTH_MM {
        return Measure::undefined(format!(
            "the shaft fragment is {length:.0} mm long and does not reach the elbow: \
             retroversion needs the transepicondylar axis"
        ));
    }
    // Width of a slab: the largest spread (PCA, 2D) of its surface across the shaft.
    let slab = |(from, to): (f64, f64)| -> Option<(f64, Vector2<f64>)> {
        let pts: Vec<(Vector2<f64>, f64)> = shaft
            .iter()
            .zip(&along)
            .filter(|(_, &x)| x >= lo + from * length && x <= lo + to * length)
            .map(|(p, _)| (Vector2::new(p.0.coords.dot(&u), p.0.coords.dot(&v)), p.1))
            .collect();
        let w: f64 = pts.iter().map(|p| p.1).sum();
        if pts.len() < 3 || w <= 0.0 {
            return None;
        }
        let m = pts.iter().fold(Vector2::zeros(), |s, p| s + p.0 * p.1) / w;
        let mut cov = Matrix2::zeros();
        for (p, a) in &pts {
            cov += (p - m) * (p - m).transpose() * *a;
        }
        let eig = cov.symmetric_eigen();
        let dir = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
        let (l, h) = pts
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| {
                let x = (p.0 - m).dot(&dir);
                (l.min(x), h.max(x))
            });
        Some((h - l, dir))
    };
    let (Some((distal_width, e)), Some((middle_width, _))) = (slab(DISTAL_SLAB), slab(MIDDLE_SLAB))
    else {
        return Measure::undefined("the shaft fragment's surface is too sparse to measure");
    };
    if distal_width < ELBOW_WIDTH_RATIO * middle_width {
        return Measure::undefined(format!(
            "the distal end of the shaft fragment ({distal_width:.0} mm wide, the middle \
             {middle_width:.0} mm) has no epicondyles: retroversion needs the elbow"
        ));
    }
    let hp = Vector2::new(h.dot(&u), h.dot(&v));
    let Some(hp) = hp.try_normalize(1e-6) else {
        return Measure::undefined("the head axis is parallel to the shaft");
    };
    Measure::of(libm::acos(hp.dot(&e).abs().min(1.0)).to_degrees())
}
