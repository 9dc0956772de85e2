//! Property tests of the geometry invariants the method rests on: the reconstruction is
//! pose-invariant only if each building block is. Public API only.

use boneset_engine::fracture_line::{dedup, resample, FractureLine};
use boneset_engine::geometry::{
    fit_sphere, fit_sphere_weighted, from_rows, horn, principal_axes, rmse, to_rows,
    vertex_normals, Obb, Rigid,
};
use boneset_engine::scale_space::ScaleSpace;
use boneset_engine::{Mesh, Params};
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 96,
        // Failures are reported with their minimal input; no files in the source tree.
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// Any rigid transform: a rotation about any axis by any angle, a translation up to 500 mm.
fn rigid() -> impl Strategy<Value = Rigid> {
    (
        prop::array::uniform3(-1.0f64..1.0),
        -std::f64::consts::PI..std::f64::consts::PI,
        prop::array::uniform3(-500.0f64..500.0),
    )
        .prop_map(|(axis, angle, t)| {
            let axis = Vector3::from(axis)
                .try_normalize(1e-3)
                .unwrap_or_else(Vector3::z);
            let rot = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_unchecked(axis), angle);
            Rigid::from_parts(Translation3::new(t[0], t[1], t[2]), rot)
        })
}

fn point(r: f64) -> impl Strategy<Value = Point3<f64>> {
    prop::array::uniform3(-r..r).prop_map(Point3::from)
}

/// Points spread along three clearly different extents (so principal axes are well defined).
fn anisotropic_cloud() -> impl Strategy<Value = Vec<Point3<f64>>> {
    prop::collection::vec(prop::array::uniform3(-1.0f64..1.0), 30..200).prop_map(|v| {
        v.into_iter()
            .map(|[x, y, z]| Point3::new(40.0 * x, 15.0 * y, 4.0 * z))
            .collect()
    })
}

/// A smooth closed curve: an ellipse with a gentle out-of-plane wave, radii 20-60 mm,
/// sampled irregularly.
fn closed_curve() -> impl Strategy<Value = Vec<Point3<f64>>> {
    (
        20.0f64..60.0,
        0.6f64..1.0,
        0.0f64..3.0,
        40usize..120,
        0.0f64..0.4,
    )
        .prop_map(|(a, ratio, wave, n, jitter)| {
            (0..n)
                .map(|i| {
                    // Irregular but monotone parameter: hand annotation spacing.
                    let t = (i as f64 + jitter * ((i * 7919 % 13) as f64 / 13.0 - 0.5)) / n as f64
                        * std::f64::consts::TAU;
                    Point3::new(a * t.cos(), a * ratio * t.sin(), wave * (3.0 * t).sin())
                })
                .collect()
        })
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}

fn same_rigid(a: &Rigid, b: &Rigid, tol: f64) -> bool {
    let (ra, rb) = (to_rows(a), to_rows(b));
    (0..3).all(|r| (0..4).all(|c| close(ra[r][c], rb[r][c], tol)))
}

proptest! {
    #![proptest_config(config())]

    /// Horn's method recovers any rigid transform exactly from noise-free correspondences.
    #[test]
    fn horn_recovers_rigid_transforms(t in rigid(), src in prop::collection::vec(point(100.0), 4..60)) {
        let spread = Obb::of(&src).sides;
        prop_assume!(spread[2] > 1.0, "points must not be (nearly) collinear or coplanar");
        let dst: Vec<_> = src.iter().map(|p| t * p).collect();
        let got = horn(&src, &dst, None);
        prop_assert!(same_rigid(&got, &t, 1e-7), "got {:?}, want {:?}", got, t);
        prop_assert!(rmse(&got, &src, &dst) < 1e-6);
        prop_assert!((got.rotation.into_inner().norm() - 1.0).abs() < 1e-12, "a proper rotation");
    }

    /// Uniform weights are no weights; the weighted fit also recovers the transform.
    #[test]
    fn horn_with_uniform_weights_is_unweighted(t in rigid(), src in prop::collection::vec(point(100.0), 4..40), w in 0.1f64..10.0) {
        prop_assume!(Obb::of(&src).sides[2] > 1.0);
        let dst: Vec<_> = src.iter().map(|p| t * p).collect();
        let weights = vec![w; src.len()];
        let a = horn(&src, &dst, Some(&weights));
        let b = horn(&src, &dst, None);
        prop_assert!(same_rigid(&a, &b, 1e-8));
        prop_assert!(same_rigid(&a, &t, 1e-7));
    }

    /// The 4x4 rows of the result document round-trip every rigid transform.
    #[test]
    fn rows_round_trip(t in rigid()) {
        prop_assert!(same_rigid(&from_rows(&to_rows(&t)), &t, 1e-12));
    }

    /// The OBB (fragment area filter, section 3.2) does not depend on the fragment's pose.
    #[test]
    fn obb_area_is_invariant_under_rigid_motion(t in rigid(), pts in anisotropic_cloud()) {
        let a = Obb::of(&pts);
        let moved: Vec<_> = pts.iter().map(|p| t * p).collect();
        let b = Obb::of(&moved);
        prop_assert!(close(a.area(), b.area(), 1e-8), "{} vs {}", a.area(), b.area());
        for k in 0..3 {
            prop_assert!(close(a.sides[k], b.sides[k], 1e-8));
        }
        prop_assert!(a.sides[0] >= a.sides[1] && a.sides[1] >= a.sides[2], "longest first");
        prop_assert!((t * a.center - b.center).norm() < 1e-6 * (1.0 + a.center.coords.norm()));
    }

    /// A sphere fit recovers points on a sphere, and moves with them.
    #[test]
    fn sphere_fit_recovers_and_moves_with_the_points(
        t in rigid(),
        c in point(200.0),
        r in 5.0f64..80.0,
        dirs in prop::collection::vec(prop::array::uniform3(-1.0f64..1.0), 12..80),
    ) {
        let pts: Vec<_> = dirs
            .iter()
            .filter_map(|d| Vector3::from(*d).try_normalize(1e-2))
            // A cap of the sphere, as the humeral head is: the upper half only.
            .map(|d| c + Vector3::new(d.x, d.y, d.z.abs()) * r)
            .collect();
        prop_assume!(pts.len() >= 8 && Obb::of(&pts).sides[2] > r * 0.05);
        let s = fit_sphere(&pts).expect("points on a sphere fit");
        prop_assert!((s.center - c).norm() < 1e-6 * r, "centre {:?} vs {:?}", s.center, c);
        prop_assert!(close(s.radius, r, 1e-8));
        prop_assert!(s.rms < 1e-6 * r);
        let moved: Vec<_> = pts.iter().map(|p| t * p).collect();
        let m = fit_sphere(&moved).expect("moved points fit");
        prop_assert!((m.center - t * s.center).norm() < 1e-6 * r);
        prop_assert!(close(m.radius, s.radius, 1e-8));
    }

    /// The weighted sphere fit: weights of 1 are the unweighted fit bit for bit; a weight of
    /// zero removes a point (an outlier with no weight does not move the sphere).
    #[test]
    fn weighted_sphere_fit(
        c in point(200.0),
        r in 5.0f64..80.0,
        dirs in prop::collection::vec(prop::array::uniform3(-1.0f64..1.0), 12..80),
    ) {
        let mut pts: Vec<_> = dirs
            .iter()
            .filter_map(|d| Vector3::from(*d).try_normalize(1e-2))
            .map(|d| c + Vector3::new(d.x, d.y, d.z.abs()) * r)
            .collect();
        prop_assume!(pts.len() >= 8 && Obb::of(&pts).sides[2] > r * 0.05);
        let plain = fit_sphere(&pts).expect("points on a sphere fit");
        let ones = fit_sphere_weighted(&pts, Some(&vec![1.0; pts.len()])).expect("fits");
        prop_assert_eq!(plain.center, ones.center);
        prop_assert_eq!(plain.radius.to_bits(), ones.radius.to_bits());
        prop_assert_eq!(plain.rms.to_bits(), ones.rms.to_bits());
        pts.push(c + Vector3::new(3.0 * r, 0.0, 0.0));
        let mut w = vec![1.0; pts.len()];
        *w.last_mut().unwrap() = 0.0;
        let s = fit_sphere_weighted(&pts, Some(&w)).expect("fits");
        prop_assert!((s.center - c).norm() < 1e-6 * r && close(s.radius, r, 1e-8));
        prop_assert!(fit_sphere_weighted(&pts, Some(&w[1..])).is_none(), "one weight per point");
        prop_assert!(fit_sphere_weighted(&pts, Some(&vec![0.0; pts.len()])).is_none());
    }

    /// Principal axes: unit, orthogonal, by decreasing spread, turning with the points; the
    /// OBB is built on them.
    #[test]
    fn principal_axes_turn_with_the_points(t in rigid(), pts in anisotropic_cloud()) {
        let (c, axes) = principal_axes(&pts);
        let n = pts.len() as f64;
        let mean = pts.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n;
        prop_assert!((c.coords - mean).norm() < 1e-9);
        let spread = |a: &Vector3<f64>| pts.iter().map(|p| (p - c).dot(a).powi(2)).sum::<f64>();
        prop_assert!(spread(&axes[0]) >= spread(&axes[1]) && spread(&axes[1]) >= spread(&axes[2]));
        for i in 0..3 {
            prop_assert!(close(axes[i].norm(), 1.0, 1e-9));
            for j in i + 1..3 {
                prop_assert!(axes[i].dot(&axes[j]).abs() < 1e-9);
            }
        }
        let moved: Vec<_> = pts.iter().map(|p| t * p).collect();
        let (cm, am) = principal_axes(&moved);
        prop_assert!((cm - t * c).norm() < 1e-6);
        prop_assert!((am[0].dot(&(t.rotation * axes[0]))).abs() > 1.0 - 1e-6);
        prop_assert_eq!(Obb::of(&pts).axes, axes);
    }

    /// Resampling gives (nearly) equal spacing close to the one asked for, on loops and
    /// open lines, keeps an open line's ends, and commutes with rigid motion.
    #[test]
    fn resampling_has_the_requested_spacing(pts in closed_curve(), spacing in 0.5f64..2.0, closed in any::<bool>(), t in rigid()) {
        let pts = dedup(&pts, closed);
        let out = resample(&pts, closed, spacing);
        let segs: Vec<f64> = out.windows(2).map(|w| (w[1] - w[0]).norm())
            .chain(closed.then(|| (out[0] - out[out.len() - 1]).norm()))
            .collect();
        let mean = segs.iter().sum::<f64>() / segs.len() as f64;
        prop_assert!(close(mean, spacing, 0.03), "mean spacing {mean} for {spacing}");
        for s in &segs {
            prop_assert!(*s > 0.9 * spacing && *s < 1.05 * spacing, "a step of {s} for {spacing}");
        }
        if !closed {
            prop_assert!((out[0] - pts[0]).norm() < 1e-9);
            prop_assert!((out[out.len() - 1] - pts[pts.len() - 1]).norm() < 1e-9);
        }
        let moved: Vec<_> = pts.iter().map(|p| t * p).collect();
        let out2 = resample(&moved, closed, spacing);
        prop_assert_eq!(out.len(), out2.len());
        for (a, b) in out.iter().zip(&out2) {
            prop_assert!((t * a - b).norm() < 1e-6, "{:?} vs {:?}", t * a, b);
        }
    }

    /// Removing duplicates twice removes nothing more.
    #[test]
    fn dedup_is_idempotent(pts in prop::collection::vec(point(5.0), 0..40), repeat in 0usize..4, closed in any::<bool>()) {
        let mut with_dups = Vec::new();
        for p in &pts {
            for _ in 0..=repeat {
                with_dups.push(*p);
            }
        }
        let once = dedup(&with_dups, closed);
        prop_assert_eq!(dedup(&once, closed), once.clone());
        prop_assert!(once.len() <= pts.len());
    }

    /// Scale-space curvature (Eq. 1-3) is the same in any pose: the heart of the method.
    #[test]
    fn scale_space_curvature_is_invariant_under_rigid_motion(pts in closed_curve(), t in rigid()) {
        let points = resample(&pts, true, 1.0);
        let n = points.len();
        // Sign vectors pointing away from the loop's centre, as the conormal does.
        let sign_vector: Vec<_> = points
            .iter()
            .map(|p| Vector3::new(p.x, p.y, 0.0).normalize())
            .collect();
        let line = FractureLine {
            points,
            closed: true,
            outer_normal: vec![Vector3::z(); n],
            sign_vector,
        };
        let params = Params::default();
        let a = ScaleSpace::new(&line, &params);
        let b = ScaleSpace::new(&line.transformed(&t), &params);
        prop_assert_eq!(&a.scales, &b.scales);
        let kmax = a.k.iter().flatten().fold(0.0f64, |m, k| m.max(k.abs()));
        prop_assert!(kmax > 0.0 && kmax.is_finite());
        for (ka, kb) in a.k.iter().zip(&b.k) {
            for (x, y) in ka.iter().zip(kb) {
                prop_assert!((x - y).abs() <= 1e-9 * kmax.max(1e-3), "{x} vs {y}");
            }
        }
    }

    /// On a circle of radius R the signed curvature is -1/R at every point and scale when the
    /// sign vector points outwards (the curve bends away from it).
    #[test]
    fn scale_space_curvature_of_a_circle(r in 30.0f64..80.0, t in rigid()) {
        let n = (std::f64::consts::TAU * r).round() as usize;
        let points: Vec<_> = (0..n)
            .map(|i| {
                let a = i as f64 / n as f64 * std::f64::consts::TAU;
                Point3::new(r * a.cos(), r * a.sin(), 0.0)
            })
            .collect();
        let sign_vector = points.iter().map(|p| p.coords / r).collect();
        let line = FractureLine { points, closed: true, outer_normal: vec![Vector3::z(); n], sign_vector };
        let params = Params { scales: vec![3, 5, 8], ..Params::default() };
        let s = ScaleSpace::new(&line.transformed(&t), &params);
        for ks in &s.k {
            for k in ks {
                prop_assert!((k + 1.0 / r).abs() < 0.02 / r, "curvature {k}, want {}", -1.0 / r);
            }
        }
    }

    /// Surface area (the meshes' size checks) does not depend on the pose.
    #[test]
    fn mesh_area_is_invariant_under_rigid_motion(t in rigid(), verts in prop::collection::vec(point(50.0), 3..30), seed in any::<u64>()) {
        let n = verts.len() as u64;
        let triangles: Vec<[u32; 3]> = (0..n)
            .map(|i| {
                let h = seed.wrapping_mul(6364136223846793005).wrapping_add(i.wrapping_mul(1442695040888963407));
                [i as u32, ((h >> 20) % n) as u32, ((h >> 40) % n) as u32]
            })
            .collect();
        let a = Mesh { vertices: verts.clone(), triangles: triangles.clone() }.area();
        let b = Mesh { vertices: verts.iter().map(|p| t * p).collect(), triangles }.area();
        prop_assert!(close(a, b, 1e-9), "{a} vs {b}");
    }
}

/// Vertex normals: area-weighted, unit, pointing out of a closed outward mesh; zero for a
/// vertex no triangle uses.
#[test]
fn vertex_normals_of_a_tetrahedron() {
    let vertices = vec![
        Point3::new(0.0, 0.0, 0.0),
        Point3::new(1.0, 0.0, 0.0),
        Point3::new(0.0, 1.0, 0.0),
        Point3::new(0.0, 0.0, 1.0),
        Point3::new(5.0, 5.0, 5.0),
    ];
    let triangles = [[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]];
    let n = vertex_normals(&vertices, &triangles);
    assert_eq!(n.len(), 5);
    let centroid = Point3::new(0.25, 0.25, 0.25);
    for (v, n) in vertices[..4].iter().zip(&n) {
        assert!((n.norm() - 1.0).abs() < 1e-12);
        assert!(n.dot(&(v - centroid)) > 0.0, "outward at {v}");
    }
    // The corner at the origin: three unit right triangles of equal area, so the mean of
    // their normals -x, -y, -z.
    let want = -Vector3::new(1.0, 1.0, 1.0).normalize();
    assert!((n[0] - want).norm() < 1e-12, "{:?}", n[0]);
    assert_eq!(n[4], Vector3::zeros());
}
