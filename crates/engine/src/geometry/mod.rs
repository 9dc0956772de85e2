//! Geometry shared by every stage: rigid transforms (with the result document's 4x4 rows and
//! the rotation angle), Horn's absolute orientation and its RMSE, principal axes and
//! oriented bounding boxes, (weighted) sphere fits, triangle and vertex normals, and a point
//! index for nearest-neighbour and radius queries.

mod fit;
mod index;
mod rigid;

pub use fit::{
    fit_sphere, fit_sphere_weighted, principal_axes, triangle_normal, vertex_normals, Obb, Sphere,
};
pub use index::PointIndex;
pub use rigid::{aligned_rmse, from_rows, horn, rmse, rotation_deg, to_rows, Rigid};

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(crate) fn random_rigid(rng: &mut impl Rng, max_t: f64) -> Rigid {
        let axis = Vector3::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        );
        let angle = rng.random::<f64>() * std::f64::consts::PI;
        let t = Vector3::new(
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
            rng.random::<f64>() - 0.5,
        ) * 2.0
            * max_t;
        Isometry3::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle),
        )
    }

    #[test]
    fn horn_recovers_random_transforms() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let truth = random_rigid(&mut rng, 200.0);
            let n = rng.random_range(3..60);
            let src: Vec<Point3<f64>> = (0..n)
                .map(|_| {
                    Point3::new(
                        rng.random::<f64>() * 50.0,
                        rng.random::<f64>() * 30.0,
                        rng.random::<f64>() * 10.0,
                    )
                })
                .collect();
            let dst: Vec<Point3<f64>> = src.iter().map(|p| truth * p).collect();
            let est = horn(&src, &dst, None);
            let d = est.inverse() * truth;
            assert!(
                d.rotation.angle() < 1e-7,
                "rotation error {}",
                d.rotation.angle()
            );
            assert!(d.translation.vector.norm() < 1e-6);
            assert!(est.rotation.to_rotation_matrix().matrix().determinant() > 0.999);
            assert!(rmse(&est, &src, &dst) < 1e-6);
        }
    }

    #[test]
    fn aligned_rmse_equals_horn_then_rmse() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for case in 0..400 {
            let truth = random_rigid(&mut rng, 300.0);
            let n = rng.random_range(3..80);
            let noise = [0.0, 0.05, 0.5, 3.0][case % 4];
            // Curves like fracture lines (near collinear at times), and blobs.
            let src: Vec<Point3<f64>> = (0..n)
                .map(|i| {
                    let t = i as f64;
                    if case % 3 == 0 {
                        Point3::new(t, 0.01 * t * t, 0.0)
                    } else {
                        Point3::new(
                            rng.random::<f64>() * 40.0,
                            rng.random::<f64>() * 20.0,
                            rng.random::<f64>() * 5.0,
                        )
                    }
                })
                .collect();
            let dst: Vec<Point3<f64>> = src
                .iter()
                .map(|p| {
                    truth * p
                        + Vector3::new(
                            rng.random::<f64>() - 0.5,
                            rng.random::<f64>() - 0.5,
                            rng.random::<f64>() - 0.5,
                        ) * noise
                })
                .collect();
            let want = rmse(&horn(&src, &dst, None), &src, &dst);
            let got = aligned_rmse(&src, &dst);
            // RMSE² comes from a difference of sums of order n·extent², so a perfect fit
            // reads as up to ~1e-5 mm (the square root of the rounding); a residual of the
            // size the matching ranks (0.01 mm and up) agrees to 1e-8 relative.
            let tolerance = if want > 0.01 { 1e-8 * want } else { 1e-5 };
            assert!(
                (got - want).abs() <= tolerance,
                "case {case}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn horn_never_returns_a_reflection() {
        // A planar mirrored point set: the best orthogonal fit is a reflection, Horn must not.
        let src = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(0.0, 1.0, 0.0),
            Point3::new(1.0, 1.0, 0.0),
        ];
        let dst: Vec<_> = src.iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
        let est = horn(&src, &dst, None);
        assert!(est.rotation.to_rotation_matrix().matrix().determinant() > 0.999);
    }

    #[test]
    fn sphere_fit_and_obb() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let c = Point3::new(100.0, -40.0, 7.0);
        let pts: Vec<_> = (0..500)
            .map(|_| {
                let v = Vector3::new(
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>().abs(),
                )
                .normalize();
                c + v * 23.0
            })
            .collect();
        let s = fit_sphere(&pts).unwrap();
        assert!((s.radius - 23.0).abs() < 1e-6 && (s.center - c).norm() < 1e-6);
        let box_pts: Vec<_> = (0..1000)
            .map(|_| {
                Point3::new(
                    rng.random::<f64>() * 40.0,
                    rng.random::<f64>() * 10.0,
                    rng.random::<f64>() * 2.0,
                )
            })
            .collect();
        let obb = Obb::of(&box_pts);
        assert!((obb.sides[0] - 40.0).abs() < 1.0 && (obb.sides[1] - 10.0).abs() < 1.0);
        assert!((obb.area() - 400.0).abs() < 30.0);
    }

    #[test]
    fn point_index_matches_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<_> = (0..300)
            .map(|_| {
                Point3::new(
                    rng.random::<f64>(),
                    rng.random::<f64>(),
                    rng.random::<f64>(),
                ) * 10.0
            })
            .collect();
        let idx = PointIndex::new(&pts);
        for _ in 0..50 {
            let q = Point3::new(
                rng.random::<f64>(),
                rng.random::<f64>(),
                rng.random::<f64>(),
            ) * 10.0;
            let (i, d) = idx.nearest(&q).unwrap();
            let best = pts
                .iter()
                .map(|p| (p - q).norm())
                .fold(f64::INFINITY, f64::min);
            assert!((d - best).abs() < 1e-12 && ((pts[i] - q).norm() - best).abs() < 1e-12);
            let mut w = idx.within(&q, 2.0);
            w.sort();
            let brute: Vec<_> = (0..pts.len())
                .filter(|&k| (pts[k] - q).norm() <= 2.0)
                .collect();
            assert_eq!(w, brute);
            // Bounded queries: the nearest within r, or nothing; also from far outside.
            for r in [0.3, 1.0, 2.5, 40.0, f64::INFINITY] {
                for far in [0.0, 15.0] {
                    let q = q + Vector3::new(far, -far, far);
                    let best = (0..pts.len())
                        .map(|k| (k, (pts[k] - q).norm()))
                        .filter(|&(_, d)| d <= r)
                        .min_by(|a, b| a.1.total_cmp(&b.1));
                    let got = idx.nearest_within(&q, r);
                    assert_eq!(got.map(|g| g.0), best.map(|b| b.0), "r {r} far {far}");
                    let found = idx.any_within(&q, r, |_| true);
                    assert_eq!(found, best.is_some());
                }
            }
        }
        let empty = PointIndex::new(&[]);
        assert!(empty.nearest(&Point3::origin()).is_none());
        assert!(empty.nearest_within(&Point3::origin(), 1.0).is_none());
        assert!(empty.within(&Point3::origin(), 1.0).is_empty());
    }
}
