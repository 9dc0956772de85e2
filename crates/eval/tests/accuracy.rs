//! The engine's accuracy on the evaluation's own cases (`boneset eval`'s plan, generation and
//! scoring, so the test and docs/evaluation.md's tables measure the same thing): the procedural
//! phantom, plus the real humerus meshes of `shared/data/humerus` when present. Every
//! fragment within the clinical cut-off of 5 mm and 10 degrees of the truth in at least 90 %
//! of the main table's 40 cases; and the default subset search picks the same best solution
//! as the paper's exhaustive enumeration in at least 95 % of cases.

use boneset_engine::geometry::from_rows;
use boneset_engine::{reconstruct, CancelToken, NoProgress, Params, SearchMode};
use boneset_eval::{generate_case, load_sources, plan, run_case, EvalArgs};
use clap::Parser;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    eval: EvalArgs,
}

/// `boneset eval` with these arguments, on the real humeri too when `../shared` has them.
fn args(extra: &[&str]) -> EvalArgs {
    let mut argv = vec!["eval".to_string(), "--quiet".into()];
    // Without the shared folder the real humeri are left out (phantom only), loudly.
    if let Some(dir) = boneset_testkit::shared_path("data/humerus") {
        for f in ["U35_F_proximal_humerus.stl", "O35_M_humerus_right.stl"] {
            argv.push("--source".into());
            argv.push(dir.join(f).display().to_string());
        }
    }
    argv.extend(extra.iter().map(|s| s.to_string()));
    Cli::parse_from(argv).eval
}

#[test]
fn at_least_90_percent_of_40_synthetic_cases_are_within_5_mm_and_10_degrees() {
    let args = args(&["--per-count", "10", "--counts", "2,3,4,5"]);
    let (bones, names) = load_sources(&args.sources).expect("the humerus meshes prepare");
    let specs = plan(&args, &names, &serde_json::json!({}));
    assert_eq!(specs.len(), 40);
    let mut table: std::collections::BTreeMap<usize, (usize, usize)> = Default::default();
    let mut good = 0;
    for spec in &specs {
        let r = run_case(spec, &bones);
        assert!(r.error.is_none(), "{spec:?}: {:?}", r.error);
        let detail = r
            .fragments
            .iter()
            .map(|f| format!("{}:{:.1}mm/{:.1}°", f.id, f.displacement_mm, f.rotation_deg))
            .collect::<Vec<_>>()
            .join(" ");
        eprintln!(
            "n={} {} {:?} seed {}: {} {detail}",
            spec.fragments,
            spec.source,
            spec.kind,
            spec.seed,
            if r.acceptable { "ok " } else { "BAD" }
        );
        let e = table.entry(spec.fragments).or_default();
        e.1 += 1;
        if r.acceptable {
            e.0 += 1;
            good += 1;
        }
    }
    for (n, (ok, all)) in &table {
        eprintln!("{n} fragments: {ok}/{all} within 5 mm and 10°");
    }
    let rate = good as f64 / specs.len() as f64;
    eprintln!("overall {good}/{} = {:.1} %", specs.len(), rate * 100.0);
    assert!(
        rate >= 0.9,
        "only {:.1} % of cases within the clinical cut-off",
        rate * 100.0
    );
}

#[test]
fn default_search_and_exhaustive_mode_choose_the_same_best_solution() {
    let args = args(&["--per-count", "7", "--counts", "2,3,4", "--seed", "50000"]);
    let (bones, names) = load_sources(&args.sources).expect("the humerus meshes prepare");
    let specs = plan(&args, &names, &serde_json::json!({}));
    let exhaustive = Params {
        search: SearchMode::Exhaustive,
        ..Params::default()
    };
    let mut same = 0;
    for spec in &specs {
        let (c, default) = generate_case(spec, &bones).expect("the case generates");
        let run = |p: &Params| {
            reconstruct(&c.case, p, &NoProgress, &CancelToken::new())
                .expect("the engine reconstructs the case")
        };
        let (a, b) = (run(&default), run(&exhaustive));
        let mut agree = true;
        for (id, m) in &a.solutions[0].transforms {
            let e = from_rows(m).inverse() * from_rows(&b.solutions[0].transforms[id]);
            let frag = c.case.fragments.iter().find(|f| &f.id == id).unwrap();
            let disp = frag
                .mesh
                .vertices
                .iter()
                .map(|p| (e * p - p).norm())
                .sum::<f64>()
                / frag.mesh.vertices.len() as f64;
            if disp > 5.0 || e.rotation.angle().to_degrees() > 10.0 {
                agree = false;
            }
        }
        eprintln!(
            "n={} {} {:?} seed {}: {} (frem {:.3} vs {:.3}; {} vs {} ms)",
            spec.fragments,
            spec.source,
            spec.kind,
            spec.seed,
            if agree { "same" } else { "DIFFERENT" },
            a.solutions[0].frem,
            b.solutions[0].frem,
            a.stats.elapsed_ms,
            b.stats.elapsed_ms
        );
        same += agree as usize;
    }
    let rate = same as f64 / specs.len() as f64;
    eprintln!("same best solution in {same}/{} cases", specs.len());
    assert!(
        rate >= 0.95,
        "default and exhaustive agree in only {:.1} % of cases",
        rate * 100.0
    );
}
