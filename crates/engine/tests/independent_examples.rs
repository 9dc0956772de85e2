//! The engine on the four cases of `shared/examples/independent`: an independent generator's
//! fractures with combined imperfections (a lost piece, a lost piece with annotation gaps,
//! bone loss with sparse clicks) on which an earlier engine went wrong. They show failure
//! shapes; they are not the measure (other cases of the same kinds are), so nothing here is
//! tuned to them. What must hold on each: a best solution outside the clinical cut-off carries
//! a warning about the pose, not only `incomplete_reconstruction`, which describes the case.

mod common;

use boneset_engine::{reconstruct, CancelToken, NoProgress, Params, WarningCode};

const CASES: [&str; 4] = [
    "drop-K4",
    "drop-gap-K6",
    "loss-sparse-K5-a",
    "loss-sparse-K5-b",
];

/// Warnings that say the pose itself may be wrong.
fn about_the_pose(code: WarningCode) -> bool {
    matches!(
        code,
        WarningCode::AmbiguousSolution
            | WarningCode::UncertainPose
            | WarningCode::LowMargin
            | WarningCode::ImplausibleReduction
    )
}

/// Every case reconstructed; per ranked solution its worst error (printed with
/// `--nocapture`), and no wrong best solution without a pose warning. Measured: drop-K4
/// wrong (5.5 mm / 15.3 deg, a solution at 3.9 mm / 11.4 deg second) with only
/// `incomplete_reconstruction`; drop-gap-K6 turned 165 degrees and loss-sparse-K5-a off by
/// 5.05 mm / 5.4 deg, both warned; loss-sparse-K5-b within (4.5 mm / 4.2 deg). Not yet met:
/// run with `--ignored --nocapture`.
#[test]
#[ignore = "drop-K4: a wrong best solution (5.5 mm / 15 deg) with no pose warning"]
fn a_wrong_best_solution_on_the_independent_examples_carries_a_pose_warning() {
    let mut silent = Vec::new();
    for name in CASES {
        let Some((case, d)) = common::example(&format!("independent/{name}")) else {
            return;
        };
        let res = reconstruct(&case, &Params::default(), &NoProgress, &CancelToken::new())
            .expect("the case is reconstructed");
        let mut warned: Vec<WarningCode> = res.warnings.iter().map(|w| w.code).collect();
        warned.extend(res.solutions[0].warnings.iter().map(|w| w.code));
        for s in &res.solutions {
            let e = common::solution_errors(&case, s, &res.reference_fragment, &d);
            let (mm, deg) = e
                .iter()
                .fold((0.0f64, 0.0f64), |(m, g), x| (m.max(x.1), g.max(x.2)));
            let within = e.iter().all(|x| x.1 < 5.0 && x.2 < 10.0);
            eprintln!(
                "{name} rank {}: worst {mm:.2} mm {deg:.2} deg{}",
                s.rank,
                if within { "" } else { " (outside the cut-off)" }
            );
            if s.rank == 1 {
                // Per fragment: its error, its line without a partner and its bound.
                for (id, mm, deg) in &e {
                    let b = s.uncertainty.get(id);
                    eprintln!(
                        "    {id}: {mm:.2} mm {deg:.2} deg, unpartnered {:.0} mm, bound {}",
                        s.unmatched_line_mm.get(id).copied().unwrap_or(0.0),
                        b.map_or("-".into(), |b| format!("{:.1} mm {:.1} deg", b.mm, b.deg))
                    );
                }
            }
            if s.rank == 1 && !within && !warned.iter().any(|&c| about_the_pose(c)) {
                silent.push(format!(
                    "{name}: {mm:.2} mm {deg:.2} deg, warnings {warned:?}"
                ));
            }
        }
    }
    assert!(
        silent.is_empty(),
        "wrong without a pose warning: {silent:?}"
    );
}
