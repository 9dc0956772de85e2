//! Stages on known geometry from the synthetic phantom (self-contained: no shared data):
//! opposite curvature signs across a shared break on both mesh kinds, merged lines of a real
//! reduction, fragment filtering by area, and pose invariance.

use boneset_engine::assembly::members_of;
use boneset_engine::fragments::{prepare, select, PreparedFragment};
use boneset_engine::geometry::{from_rows, PointIndex, Rigid};
use boneset_engine::matching::pairwise_reduction;
use boneset_engine::merge::merge_lines;
use boneset_engine::{
    reconstruct, CancelToken, FractureLineInput, Fragment, Mesh, NoProgress, Params, Role,
};
use boneset_synth::{generate, matrix_rows, MeshKind, Source, SynthCase, SynthSpec};
use nalgebra::{Point3, Translation3, Unit, UnitQuaternion, Vector3};

fn phantom(fragments: usize, kind: MeshKind, seed: u64) -> SynthCase {
    phantom_with_noise(fragments, kind, seed, 0.3)
}

fn phantom_with_noise(fragments: usize, kind: MeshKind, seed: u64, line_noise: f64) -> SynthCase {
    generate(&SynthSpec {
        source: Source::Phantom,
        fragments,
        kind,
        seed,
        line_noise,
        ..Default::default()
    })
    .expect("phantom case")
}

fn prepared(c: &SynthCase, params: &Params) -> (Vec<PreparedFragment>, Vec<Rigid>) {
    let sel = select(&c.case, params).unwrap();
    let frags: Vec<PreparedFragment> = sel
        .included
        .iter()
        .map(|&i| prepare(i, &c.case.fragments[i], sel.roles[i], sel.areas[i], params).unwrap())
        .collect();
    // True pose of each fragment in the original frame: inv(D).
    let poses = frags
        .iter()
        .map(|f| from_rows(&matrix_rows(&c.truth.fragments[&f.id].d)).inverse())
        .collect();
    (frags, poses)
}

#[test]
fn matching_lines_get_opposite_curvature_signs_on_shells_and_open_patches() {
    let params = Params::default();
    // Without annotation noise nearly every shared point; with 0.3 mm noise most.
    for (noise, needed) in [(0.0, 0.95), (0.3, 0.9)] {
        for kind in [MeshKind::Shell, MeshKind::Open] {
            for seed in 1..=3 {
                let c = phantom_with_noise(4, kind, seed, noise);
                let (frags, poses) = prepared(&c, &params);
                let scale = params.scales.iter().position(|&d| d == 10).unwrap();
                let (mut opposite, mut total) = (0usize, 0usize);
                let mut prod = 0.0;
                for a in 0..frags.len() {
                    for b in (a + 1)..frags.len() {
                        let lb = &frags[b].lines[0];
                        let pts_b: Vec<Point3<f64>> =
                            lb.points.iter().map(|p| poses[b] * p).collect();
                        let idx = PointIndex::new(&pts_b);
                        let la = &frags[a].lines[0];
                        let near: Vec<Option<(usize, f64)>> = la
                            .points
                            .iter()
                            .map(|p| idx.nearest(&(poses[a] * p)))
                            .collect();
                        let d = params.scales[scale] as isize;
                        for i in 0..la.len() {
                            // Only where the whole fitting window lies on the shared break: near a
                            // triple junction the two lines part and their curvatures legitimately differ.
                            let shared = (-d..=d).all(|t| {
                                near[la.wrap(i as isize + t)].is_some_and(|(_, dist)| dist < 1.0)
                            });
                            let Some((j, _)) = near[i] else { continue };
                            let (ka, kb) = (
                                frags[a].spaces[0].k[scale][i],
                                frags[b].spaces[0].k[scale][j],
                            );
                            // Away from weak curvature, where the sign is noise.
                            if shared && ka.abs().min(kb.abs()) > 0.02 {
                                total += 1;
                                opposite += (ka * kb < 0.0) as usize;
                                prod += ka * kb;
                            }
                        }
                    }
                }
                let frac = opposite as f64 / total.max(1) as f64;
                eprintln!("noise {noise} {kind:?} seed {seed}: {opposite}/{total} opposite ({:.0} %), Σ ka·kb = {prod:.3}", 100.0 * frac);
                assert!(
                    total > 50,
                    "{kind:?}: too few shared points with clear curvature"
                );
                assert!(
                frac > needed,
                "noise {noise} {kind:?} seed {seed}: only {:.0} % of shared points have opposite signs",
                100.0 * frac
            );
                assert!(prod < 0.0);
            }
        }
    }
}

#[test]
fn lines_are_oriented_so_a_shared_break_runs_in_opposite_directions() {
    let params = Params::default();
    for kind in [MeshKind::Shell, MeshKind::Open] {
        let c = phantom(3, kind, 11);
        let (frags, poses) = prepared(&c, &params);
        let (mut opposite, mut total) = (0, 0);
        for a in 0..frags.len() {
            for b in 0..frags.len() {
                if a == b {
                    continue;
                }
                let lb = &frags[b].lines[0];
                let pts_b: Vec<Point3<f64>> = lb.points.iter().map(|p| poses[b] * p).collect();
                let idx = PointIndex::new(&pts_b);
                let la = &frags[a].lines[0];
                for i in 0..la.len() {
                    let Some((j, d)) = idx.nearest(&(poses[a] * la.points[i])) else {
                        continue;
                    };
                    if d < 0.7 {
                        total += 1;
                        let ta = poses[a] * la.tangent(i);
                        let tb = poses[b] * lb.tangent(j);
                        opposite += (ta.dot(&tb) < 0.0) as usize;
                    }
                }
            }
        }
        let frac = opposite as f64 / total as f64;
        assert!(
            frac > 0.95,
            "{kind:?}: only {:.0} % of shared points run in opposite directions",
            100.0 * frac
        );
    }
}

#[test]
fn merging_the_best_reduction_of_two_neighbours_gives_one_loop_at_about_r_fl() {
    let params = Params::default();
    let c = phantom(3, MeshKind::Shell, 5);
    let (frags, _) = prepared(&c, &params);
    let (shaft, head) = (
        frags.iter().position(|f| f.role == Role::Shaft).unwrap(),
        frags.iter().position(|f| f.role == Role::Head).unwrap(),
    );
    let la: Vec<_> = frags[shaft]
        .lines
        .iter()
        .zip(&frags[shaft].spaces)
        .collect();
    let lb: Vec<_> = frags[head].lines.iter().zip(&frags[head].spaces).collect();
    let mut n = 0;
    let cands = pairwise_reduction(&la, &lb, &params, &mut n);
    assert!(!cands.is_empty() && cands.len() <= params.b_max);
    assert!(
        cands.windows(2).all(|w| w[0].prem <= w[1].prem),
        "sorted by prem"
    );
    let merged = merge_lines(&frags[shaft].lines, &frags[head].lines, &cands[0], &params);
    assert_eq!(merged.len(), 1, "two loops merge into one");
    let m = &merged[0];
    assert!(m.closed);
    let spacing: Vec<f64> = (0..m.len())
        .map(|i| (m.points[(i + 1) % m.len()] - m.points[i]).norm())
        .collect();
    let mean = spacing.iter().sum::<f64>() / spacing.len() as f64;
    assert!((mean - params.r_fl).abs() < 0.05, "mean spacing {mean}");
    assert!(
        spacing.iter().all(|&d| d < 1.6 * params.r_fl),
        "a gap in the merged line"
    );
    // The merged loop is shorter than the two loops together: the matched stretch is gone.
    assert!((m.len() as f64) < (frags[shaft].lines[0].len() + frags[head].lines[0].len()) as f64);
}

#[test]
fn small_fragments_are_excluded_with_the_reason() {
    let c = phantom(3, MeshKind::Open, 2);
    let mut case = c.case.clone();
    // A 10 x 10 mm chip: OBB area about 100 mm², below 195.
    let chip = Mesh {
        vertices: vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(10.0, 0.0, 0.0),
            Point3::new(10.0, 10.0, 0.0),
            Point3::new(0.0, 10.0, 0.0),
        ],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
    };
    let line = (0..40)
        .map(|i| {
            let t = i as f64 / 40.0 * std::f64::consts::TAU;
            Point3::new(5.0 + 4.0 * t.cos(), 5.0 + 4.0 * t.sin(), 0.0)
        })
        .collect();
    case.fragments.push(Fragment {
        id: "chip".into(),
        role: None,
        mesh: chip,
        fracture_lines: vec![FractureLineInput {
            points: line,
            closed: true,
        }],
    });
    let res = reconstruct(&case, &Params::default(), &NoProgress, &CancelToken::new()).unwrap();
    assert_eq!(res.excluded_fragments.len(), 1);
    assert_eq!(res.excluded_fragments[0].id, "chip");
    assert!(
        res.excluded_fragments[0]
            .reason
            .contains("below min_fragment_area 195"),
        "{}",
        res.excluded_fragments[0].reason
    );
    assert!(!res.solutions[0].transforms.contains_key("chip"));
    assert_eq!(res.reference_fragment, "shaft");
}

#[test]
fn phantom_case_is_pose_invariant() {
    let params = Params::default();
    let c = phantom(4, MeshKind::Shell, 21);
    let base = reconstruct(&c.case, &params, &NoProgress, &CancelToken::new()).unwrap();
    let mut s = 99u64;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64) / ((1u64 << 53) as f64)
    };
    let motions: Vec<Rigid> = c
        .case
        .fragments
        .iter()
        .map(|_| {
            let axis = Unit::new_normalize(Vector3::new(next() - 0.5, next() - 0.5, next() - 0.5));
            Rigid::from_parts(
                Translation3::from(Vector3::new(next() - 0.5, next() - 0.5, next() - 0.5) * 400.0),
                UnitQuaternion::from_axis_angle(&axis, next() * std::f64::consts::PI),
            )
        })
        .collect();
    let mut moved = c.case.clone();
    for (f, m) in moved.fragments.iter_mut().zip(&motions) {
        f.mesh.vertices.iter_mut().for_each(|v| *v = m * *v);
        f.fracture_lines
            .iter_mut()
            .for_each(|l| l.points.iter_mut().for_each(|p| *p = m * *p));
    }
    let res = reconstruct(&moved, &params, &NoProgress, &CancelToken::new()).unwrap();
    let r = c
        .case
        .fragments
        .iter()
        .position(|f| f.id == base.reference_fragment)
        .unwrap();
    let ref_id = &base.reference_fragment;
    for (i, f) in c.case.fragments.iter().enumerate() {
        let a = from_rows(&base.solutions[0].transforms[ref_id]).inverse()
            * from_rows(&base.solutions[0].transforms[&f.id]);
        let b = (from_rows(&res.solutions[0].transforms[ref_id]) * motions[r]).inverse()
            * (from_rows(&res.solutions[0].transforms[&f.id]) * motions[i]);
        let diff = (a.to_homogeneous() - b.to_homogeneous()).abs().max();
        assert!(
            diff < 1e-6,
            "{}: relative transforms differ by {diff:e}",
            f.id
        );
    }
    let _ = members_of(0);
}

#[test]
fn open_fracture_lines_are_matched_too() {
    // Annotations that stop short of closing the loop (`closed: false`): every line loses a
    // tenth of its points at one place.
    let c = phantom(3, MeshKind::Shell, 4);
    let mut case = c.case.clone();
    for f in case.fragments.iter_mut() {
        for l in f.fracture_lines.iter_mut() {
            let n = l.points.len();
            l.points.rotate_left(n / 3);
            l.points.truncate(n - n / 10);
            l.closed = false;
        }
    }
    let res = reconstruct(&case, &Params::default(), &NoProgress, &CancelToken::new()).unwrap();
    let score = boneset_synth::score::Scorer::from_synth(&c)
        .score(&res.solutions[0].transforms)
        .unwrap();
    for f in &score.fragments {
        eprintln!(
            "{}: {:.2} mm {:.2}°",
            f.id, f.displacement_mm, f.rotation_deg
        );
    }
    assert!(
        score.clinically_acceptable,
        "open lines: not within 5 mm and 10°"
    );
}

#[test]
fn missing_roles_are_inferred_and_said() {
    let c = phantom(4, MeshKind::Open, 8);
    let mut case = c.case.clone();
    for f in case.fragments.iter_mut() {
        f.role = None;
    }
    let res = reconstruct(&case, &Params::default(), &NoProgress, &CancelToken::new()).unwrap();
    assert_eq!(
        res.reference_fragment, "shaft",
        "the shaft is the most elongated fragment"
    );
    let inferred: Vec<&str> = res
        .warnings
        .iter()
        .filter(|w| w.code == "role_inferred")
        .map(|w| w.message.as_str())
        .collect();
    assert!(
        inferred
            .iter()
            .any(|m| m.contains("`shaft`") && m.contains("shaft")),
        "{inferred:?}"
    );
    assert!(
        inferred
            .iter()
            .any(|m| m.contains("`head` was taken as the head")),
        "{inferred:?}"
    );
}
