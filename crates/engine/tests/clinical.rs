//! The clinical measures on a constructed humerus whose answers are known by construction:
//! a shaft along z with an elliptic distal end (the epicondyles) at a chosen angle, a head
//! cap of known radius and axis closed by a flat fracture surface, a greater tuberosity of
//! known height.

use boneset_engine::clinical::measure;
use boneset_engine::geometry::{to_rows, Rigid};
use boneset_engine::{Case, Fragment, Mesh, Params, Role};
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use std::collections::BTreeMap;
use std::f64::consts::PI;

/// An open tube along z from `z0` to `z1` with an elliptic section (semi-axes `ra` along the
/// direction at `angle` radians in the xy plane, `rb` across), centred at (`cx`, `cy`).
fn tube(cx: f64, cy: f64, z0: f64, z1: f64, ra: f64, rb: f64, angle: f64) -> Mesh {
    let (segs, rings) = (72usize, 40usize);
    let mut m = Mesh::default();
    for r in 0..=rings {
        let z = z0 + (z1 - z0) * r as f64 / rings as f64;
        for s in 0..segs {
            let t = 2.0 * PI * s as f64 / segs as f64;
            let (a, b) = (ra * t.cos(), rb * t.sin());
            let (x, y) = (
                a * angle.cos() - b * angle.sin(),
                a * angle.sin() + b * angle.cos(),
            );
            m.vertices.push(Point3::new(cx + x, cy + y, z));
        }
    }
    for r in 0..rings {
        for s in 0..segs {
            let i = |r: usize, s: usize| (r * segs + s % segs) as u32;
            m.triangles.push([i(r, s), i(r, s + 1), i(r + 1, s + 1)]);
            m.triangles.push([i(r, s), i(r + 1, s + 1), i(r + 1, s)]);
        }
    }
    m
}

fn append(a: &mut Mesh, b: Mesh) {
    let off = a.vertices.len() as u32;
    a.vertices.extend(b.vertices);
    a.triangles
        .extend(b.triangles.into_iter().map(|t| t.map(|i| i + off)));
}

/// A spherical cap of radius `r` about the unit `axis` (half-angle `half` degrees, 5° rings),
/// its zero meridian through +z, closed by a flat disc (the fracture surface).
fn head_cap(c: Point3<f64>, r: f64, axis: Vector3<f64>, half: f64) -> Mesh {
    let u = (Vector3::z() - axis * axis.z).normalize();
    let v = axis.cross(&u);
    let rings = (half / 5.0).round() as usize;
    let segs = 72usize;
    let mut m = Mesh::default();
    m.vertices.push(c + axis * r);
    for k in 1..=rings {
        let th = (5.0 * k as f64).to_radians();
        for s in 0..segs {
            let ph = 2.0 * PI * s as f64 / segs as f64;
            let d = axis * th.cos() + (u * ph.cos() + v * ph.sin()) * th.sin();
            m.vertices.push(c + d * r);
        }
    }
    let ring = |k: usize, s: usize| (1 + (k - 1) * segs + s % segs) as u32;
    for s in 0..segs {
        m.triangles.push([0, ring(1, s), ring(1, s + 1)]);
    }
    for k in 1..rings {
        for s in 0..segs {
            m.triangles
                .push([ring(k, s), ring(k + 1, s), ring(k + 1, s + 1)]);
            m.triangles
                .push([ring(k, s), ring(k + 1, s + 1), ring(k, s + 1)]);
        }
    }
    // The fracture surface: a fan from the base centre.
    let base = c + axis * r * (half.to_radians().cos());
    let centre = m.vertices.len() as u32;
    m.vertices.push(base);
    for s in 0..segs {
        m.triangles
            .push([centre, ring(rings, s + 1), ring(rings, s)]);
    }
    m
}

struct Bone {
    shaft: Mesh,
    head: Mesh,
    gt: Mesh,
}

const RADIUS: f64 = 22.0;
/// Head axis elevation above the plane perpendicular to the shaft: head-shaft angle 90 + 40.
const ELEVATION: f64 = 40.0;
/// Azimuth of the head axis in the xy plane, and of the epicondylar axis: 15° apart as lines.
const HEAD_AZIMUTH: f64 = 160.0;
const EPICONDYLE_AZIMUTH: f64 = -5.0;
const GT_TOP: f64 = -2.0;

fn bone(long_shaft: bool) -> Bone {
    let mut shaft = tube(0.0, 0.0, -150.0, -20.0, 11.0, 11.0, 0.0);
    if long_shaft {
        append(
            &mut shaft,
            tube(
                0.0,
                0.0,
                -200.0,
                -150.0,
                30.0,
                10.0,
                EPICONDYLE_AZIMUTH.to_radians(),
            ),
        );
    }
    let (el, az) = (ELEVATION.to_radians(), HEAD_AZIMUTH.to_radians());
    let axis = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
    let head = head_cap(Point3::new(-6.0, 0.0, 0.0), RADIUS, axis, 65.0);
    let gt = tube(22.0, 0.0, -15.0, GT_TOP, 12.0, 8.0, 0.0);
    Bone { shaft, head, gt }
}

fn moved(m: &Mesh, t: &Rigid) -> Mesh {
    Mesh {
        vertices: m.vertices.iter().map(|p| t * p).collect(),
        triangles: m.triangles.clone(),
    }
}

fn frag(id: &str, role: Role, mesh: Mesh) -> Fragment {
    Fragment {
        id: id.into(),
        role: Some(role),
        mesh,
        fracture_lines: vec![],
    }
}

/// The bone uploaded with every fragment moved by `d[k]` (its fractured position), and the
/// solution that puts them back in the shaft's frame: T_f = D_shaft D_f⁻¹.
fn case_and_solution(b: Bone, d: [Rigid; 3]) -> (Case, BTreeMap<String, [[f64; 4]; 4]>) {
    let case = Case {
        id: "constructed".into(),
        fragments: vec![
            frag("shaft", Role::Shaft, moved(&b.shaft, &d[0])),
            frag("head", Role::Head, moved(&b.head, &d[1])),
            frag("gt", Role::GreaterTuberosity, moved(&b.gt, &d[2])),
        ],
    };
    let mut t = BTreeMap::new();
    for (id, k) in [("shaft", 0), ("head", 1), ("gt", 2)] {
        t.insert(id.to_string(), to_rows(&(d[0] * d[k].inverse())));
    }
    (case, t)
}

fn rigid(axis: Vector3<f64>, deg: f64, t: Vector3<f64>) -> Rigid {
    Rigid::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_scaled_axis(axis.normalize() * deg.to_radians()),
    )
}

#[test]
fn measures_of_a_constructed_humerus_in_any_pose() {
    // The whole reduced bone in an arbitrary pose (the shaft's upload frame), every fragment
    // displaced differently: the measures do not depend on either.
    let d = [
        rigid(
            Vector3::new(1.0, 2.0, 3.0),
            37.0,
            Vector3::new(40.0, -25.0, 7.0),
        ),
        rigid(
            Vector3::new(-2.0, 1.0, 0.5),
            80.0,
            Vector3::new(-60.0, 10.0, 90.0),
        ),
        rigid(
            Vector3::new(0.3, -1.0, 2.0),
            150.0,
            Vector3::new(5.0, 70.0, -20.0),
        ),
    ];
    let (case, t) = case_and_solution(bone(true), d);
    let m = measure(&case, &Params::default(), &t).unwrap();
    let nsa = m.head_shaft_angle_deg.value.expect("defined");
    assert!(
        (nsa - (90.0 + ELEVATION)).abs() < 0.3,
        "head-shaft angle {nsa}"
    );
    let rv = m.head_retroversion_deg.value.expect("defined");
    let expected = HEAD_AZIMUTH - (EPICONDYLE_AZIMUTH + 180.0);
    assert!(
        (rv - expected.abs()).abs() < 0.5,
        "retroversion {rv}, expected {expected}"
    );
    let ht = m
        .head_height_above_greater_tuberosity_mm
        .value
        .expect("defined");
    assert!((ht - (RADIUS - GT_TOP)).abs() < 0.2, "height {ht}");
    let r = m.head_radius_mm.unwrap();
    assert!((r - RADIUS).abs() < 0.05, "radius {r}");
    assert_eq!(m.roles["gt"], Role::GreaterTuberosity);
}

#[test]
fn displacement_is_the_motion_back_from_the_fractured_position() {
    // The head was displaced 10 mm medially, the tuberosity rotated 30° about its own
    // centroid: reducing them moves the head 10 mm without rotation, and rotates the
    // tuberosity by 30° without moving its centroid.
    let b = bone(true);
    let gt_centre = {
        // The tube is symmetric: its area centroid is the middle of its axis.
        Vector3::new(22.0, 0.0, (-15.0 + GT_TOP) / 2.0)
    };
    let spin = Rigid::from_parts(
        Translation3::from(gt_centre),
        UnitQuaternion::from_scaled_axis(
            Vector3::new(1.0, 1.0, 0.0).normalize() * 30f64.to_radians(),
        ),
    ) * Rigid::from_parts(Translation3::from(-gt_centre), UnitQuaternion::identity());
    let d = [
        Rigid::identity(),
        Rigid::from_parts(
            Translation3::new(-10.0, 0.0, 0.0),
            UnitQuaternion::identity(),
        ),
        spin,
    ];
    let (case, t) = case_and_solution(b, d);
    let m = measure(&case, &Params::default(), &t).unwrap();
    let s = &m.displacement["shaft"];
    assert!(s.translation_mm < 1e-9 && s.rotation_deg < 1e-9);
    let h = &m.displacement["head"];
    assert!(
        (h.translation_mm - 10.0).abs() < 1e-6 && h.rotation_deg < 1e-6,
        "{h:?}"
    );
    let g = &m.displacement["gt"];
    assert!(
        g.translation_mm < 1e-6 && (g.rotation_deg - 30.0).abs() < 1e-6,
        "{g:?}"
    );
}

#[test]
fn retroversion_and_tuberosity_height_undefined_without_elbow_or_tuberosity() {
    let (mut case, t) = case_and_solution(bone(false), [Rigid::identity(); 3]);
    case.fragments[2].role = Some(Role::Other);
    let m = measure(&case, &Params::default(), &t).unwrap();
    assert!(m.head_shaft_angle_deg.value.is_some());
    assert!(m.head_retroversion_deg.value.is_none());
    assert!(m
        .head_retroversion_deg
        .undefined_reason
        .as_deref()
        .unwrap()
        .contains("elbow"));
    assert!(m.head_height_above_greater_tuberosity_mm.value.is_none());
    assert!(m
        .head_height_above_greater_tuberosity_mm
        .undefined_reason
        .as_deref()
        .unwrap()
        .contains("greater_tuberosity"));
}

#[test]
fn a_varus_head_has_a_smaller_angle() {
    // Lower the head's axis by 20° (varus): the measured angle drops by 20°.
    let b = bone(true);
    let (el, az) = ((ELEVATION - 20.0).to_radians(), HEAD_AZIMUTH.to_radians());
    let axis = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
    let b = Bone {
        head: head_cap(Point3::new(-6.0, 0.0, 0.0), RADIUS, axis, 65.0),
        ..b
    };
    let (case, t) = case_and_solution(b, [Rigid::identity(); 3]);
    let m = measure(&case, &Params::default(), &t).unwrap();
    let nsa = m.head_shaft_angle_deg.value.unwrap();
    assert!((nsa - (70.0 + ELEVATION)).abs() < 0.3, "{nsa}");
}
