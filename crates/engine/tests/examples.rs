//! The engine on the two shared example cases: the transform convention, pose invariance,
//! determinism across thread counts, progress and cancellation.

mod common;

use boneset_engine::geometry::{from_rows, Rigid};
use boneset_engine::{
    reconstruct, CancelToken, EngineError, NoProgress, Params, ProgressSink, Stage,
};
use nalgebra::{Translation3, Unit, UnitQuaternion, Vector3};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

#[test]
fn shared_examples_are_reconstructed_within_the_clinical_cut_off() {
    for name in ["k3-shell", "k4-open"] {
        let Some((case, d)) = common::example(name) else {
            return;
        };
        let res = reconstruct(&case, &Params::default(), &NoProgress, &CancelToken::new()).unwrap();
        assert_eq!(res.reference_fragment, "shaft");
        assert!(res.excluded_fragments.is_empty());
        for (id, mm, deg) in common::errors(&case, &res, &d) {
            eprintln!("{name} {id}: {mm:.2} mm {deg:.2} deg");
            // Clinical cut-off 5 mm / 10°; the method reaches far better on these.
            assert!(
                mm < 2.0 && deg < 4.0,
                "{name} {id}: {mm:.2} mm {deg:.2} deg"
            );
        }
        let s = &res.solutions[0];
        let id = from_rows(&s.transforms["shaft"]);
        assert!(
            id.translation.vector.norm() < 1e-12 && id.rotation.angle() < 1e-12,
            "reference is the identity"
        );
    }
}

fn random_motion(seed: u64) -> Rigid {
    // A small deterministic generator: any rotation, translations up to 150 mm.
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64) / ((1u64 << 53) as f64)
    };
    let axis = Unit::new_normalize(Vector3::new(next() - 0.5, next() - 0.5, next() - 0.5));
    let angle = next() * std::f64::consts::PI;
    let t = Vector3::new(next() - 0.5, next() - 0.5, next() - 0.5) * 300.0;
    Rigid::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_axis_angle(&axis, angle),
    )
}

#[test]
fn random_rigid_motions_of_the_input_change_no_relative_transform() {
    let Some((case, _)) = common::example("k3-shell") else {
        return;
    };
    let params = Params::default();
    let base = reconstruct(&case, &params, &NoProgress, &CancelToken::new()).unwrap();
    for trial in 0..3u64 {
        let motions: Vec<Rigid> = (0..case.fragments.len())
            .map(|i| random_motion(trial * 10 + i as u64))
            .collect();
        let res = reconstruct(
            &common::moved(&case, &motions),
            &params,
            &NoProgress,
            &CancelToken::new(),
        )
        .unwrap();
        let r = case
            .fragments
            .iter()
            .position(|f| f.id == base.reference_fragment)
            .unwrap();
        for (i, f) in case.fragments.iter().enumerate() {
            // T'_f M_f relative to T'_r M_r must equal T_f relative to T_r.
            let a = from_rows(&base.solutions[0].transforms[&f.id]);
            let ar = from_rows(&base.solutions[0].transforms[&base.reference_fragment]);
            let b = from_rows(&res.solutions[0].transforms[&f.id]) * motions[i];
            let br = from_rows(&res.solutions[0].transforms[&base.reference_fragment]) * motions[r];
            let ea = (ar.inverse() * a).to_homogeneous();
            let eb = (br.inverse() * b).to_homogeneous();
            let diff = (ea - eb).abs().max();
            assert!(
                diff < 1e-6,
                "trial {trial} fragment {}: relative transforms differ by {diff:e}",
                f.id
            );
        }
    }
}

#[test]
fn results_are_identical_whatever_the_thread_count() {
    let Some((case, _)) = common::example("k3-shell") else {
        return;
    };
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let mut r = pool.install(|| {
            reconstruct(&case, &Params::default(), &NoProgress, &CancelToken::new()).unwrap()
        });
        r.stats.elapsed_ms = 0;
        serde_json::to_string(&r).unwrap()
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
}

struct Recorder {
    total: AtomicU64,
    steps: Mutex<Vec<(u64, u64, Stage)>>,
    cancel_after: Option<(u64, CancelToken)>,
}

impl ProgressSink for Recorder {
    fn start(&self, total: u64) {
        assert_eq!(
            self.total.swap(total, Ordering::SeqCst),
            0,
            "start is called once"
        );
    }
    fn advance(&self, done: u64, total: u64, stage: Stage) {
        self.steps.lock().unwrap().push((done, total, stage));
        if let Some((n, c)) = &self.cancel_after {
            if done >= *n {
                c.cancel();
            }
        }
    }
}

#[test]
fn progress_counts_up_to_the_total_announced_first() {
    let Some((case, _)) = common::example("k3-shell") else {
        return;
    };
    let rec = Recorder {
        total: AtomicU64::new(0),
        steps: Mutex::new(Vec::new()),
        cancel_after: None,
    };
    reconstruct(&case, &Params::default(), &rec, &CancelToken::new()).unwrap();
    let total = rec.total.load(Ordering::SeqCst);
    let steps = rec.steps.lock().unwrap();
    assert!(total > 3);
    assert_eq!(steps.len() as u64, total, "one call per unit");
    let mut done: Vec<u64> = steps.iter().map(|s| s.0).collect();
    done.sort();
    assert_eq!(done, (1..=total).collect::<Vec<_>>());
    assert!(steps.iter().all(|s| s.1 == total));
    assert_eq!(steps.iter().filter(|s| s.2 == Stage::ScaleSpace).count(), 3);
    assert!(
        steps.iter().any(|s| s.2 == Stage::Search) && steps.iter().any(|s| s.2 == Stage::Refine)
    );
}

#[test]
fn cancellation_stops_the_run_at_a_checkpoint() {
    let Some((case, _)) = common::example("k4-open") else {
        return;
    };
    let cancel = CancelToken::new();
    let rec = Recorder {
        total: AtomicU64::new(0),
        steps: Mutex::new(Vec::new()),
        cancel_after: Some((5, cancel.clone())),
    };
    let t = std::time::Instant::now();
    let r = reconstruct(&case, &Params::default(), &rec, &cancel);
    assert_eq!(r.unwrap_err(), EngineError::Cancelled);
    let total = rec.total.load(Ordering::SeqCst);
    assert!(
        (rec.steps.lock().unwrap().len() as u64) < total,
        "stopped before the end"
    );
    eprintln!("cancelled after {:?}", t.elapsed());
    // Cancelled before it starts.
    let c = CancelToken::new();
    c.cancel();
    assert_eq!(
        reconstruct(&case, &Params::default(), &NoProgress, &c).unwrap_err(),
        EngineError::Cancelled
    );
}
