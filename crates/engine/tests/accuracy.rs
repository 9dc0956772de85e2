//! Accuracy on synthetic fractures (the procedural phantom, plus the real humerus meshes of
//! `shared/data/humerus` when present): every fragment within the clinical cut-off of 5 mm and
//! 10 degrees of the truth in at least 90 % of cases; and the default subset search picks the
//! same best solution as the paper's exhaustive enumeration in at least 95 % of cases.

mod common;

use boneset_engine::geometry::from_rows;
use boneset_engine::{reconstruct, CancelToken, Mesh, NoProgress, Params, Reconstruction};
use boneset_synth::score::Scorer;
use boneset_synth::{generate, MeshKind, Source, SynthCase, SynthSpec};

fn humerus_meshes() -> Vec<(String, Mesh)> {
    let Some(shared) = common::shared() else {
        return Vec::new();
    };
    ["U35_F_proximal_humerus.stl", "O35_M_humerus_right.stl"]
        .iter()
        .map(|f| {
            let m = boneset_io::read_mesh_file(
                &shared.join("data/humerus").join(f),
                &Default::default(),
            )
            .expect("shared humerus mesh reads");
            (f.to_string(), m)
        })
        .collect()
}

/// `count` cases per fragment count in `counts`, cycling through sources and mesh kinds.
fn suite(counts: &[usize], per_count: usize, seed0: u64) -> Vec<(String, SynthCase)> {
    let meshes = humerus_meshes();
    let mut out = Vec::new();
    for &n in counts {
        let mut made = 0;
        let mut seed = seed0 + 1000 * n as u64;
        while made < per_count {
            seed += 1;
            assert!(
                seed < seed0 + 1000 * n as u64 + 10 * per_count as u64 + 50,
                "too many failed generations"
            );
            let pick = made % (meshes.len() + 1);
            let (label, source) = if pick == 0 {
                ("phantom".to_string(), Source::Phantom)
            } else {
                (
                    meshes[pick - 1].0.clone(),
                    Source::Mesh(meshes[pick - 1].1.clone()),
                )
            };
            let kind = if (made / (meshes.len() + 1)).is_multiple_of(2) {
                MeshKind::Shell
            } else {
                MeshKind::Open
            };
            let spec = SynthSpec {
                source,
                fragments: n,
                kind,
                line_noise: 0.3,
                seed,
                ..Default::default()
            };
            match generate(&spec) {
                Ok(c) => {
                    out.push((format!("n={n} {label} {kind:?} seed {seed}"), c));
                    made += 1;
                }
                Err(e) => eprintln!("generation of seed {seed} failed ({e}); next seed"),
            }
        }
    }
    out
}

fn run(c: &SynthCase, params: &Params) -> Reconstruction {
    reconstruct(&c.case, params, &NoProgress, &CancelToken::new())
        .expect("the engine reconstructs the case")
}

#[test]
fn at_least_90_percent_of_40_synthetic_cases_are_within_5_mm_and_10_degrees() {
    let cases = suite(&[2, 3, 4, 5], 10, 0);
    assert!(cases.len() >= 40);
    let params = Params::default();
    let mut table: std::collections::BTreeMap<usize, (usize, usize)> = Default::default();
    let mut good = 0;
    for (label, c) in &cases {
        let res = run(c, &params);
        let score = Scorer::from_synth(c)
            .score(&res.solutions[0].transforms)
            .expect("scores");
        let worst = score
            .fragments
            .iter()
            .map(|f| format!("{}:{:.1}mm/{:.1}°", f.id, f.displacement_mm, f.rotation_deg))
            .collect::<Vec<_>>()
            .join(" ");
        eprintln!(
            "{label}: {} {worst}",
            if score.clinically_acceptable {
                "ok "
            } else {
                "BAD"
            }
        );
        let e = table.entry(c.case.fragments.len()).or_default();
        e.1 += 1;
        if score.clinically_acceptable {
            e.0 += 1;
            good += 1;
        }
    }
    for (n, (ok, all)) in &table {
        eprintln!("{n} fragments: {ok}/{all} within 5 mm and 10°");
    }
    let rate = good as f64 / cases.len() as f64;
    eprintln!("overall {good}/{} = {:.1} %", cases.len(), rate * 100.0);
    assert!(
        rate >= 0.9,
        "only {:.1} % of cases within the clinical cut-off",
        rate * 100.0
    );
}

#[test]
fn default_search_and_exhaustive_mode_choose_the_same_best_solution() {
    let cases = suite(&[2, 3, 4], 7, 50_000);
    let default = Params::default();
    let exhaustive = Params {
        search: boneset_engine::SearchMode::Exhaustive,
        ..Params::default()
    };
    let mut same = 0;
    for (label, c) in &cases {
        let a = run(c, &default);
        let b = run(c, &exhaustive);
        let mut agree = true;
        for (id, m) in &a.solutions[0].transforms {
            let ta = from_rows(m);
            let tb = from_rows(&b.solutions[0].transforms[id]);
            let e = ta.inverse() * tb;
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
            "{label}: {} (frem {:.3} vs {:.3}; {} vs {} ms)",
            if agree { "same" } else { "DIFFERENT" },
            a.solutions[0].frem,
            b.solutions[0].frem,
            a.stats.elapsed_ms,
            b.stats.elapsed_ms
        );
        same += agree as usize;
    }
    let rate = same as f64 / cases.len() as f64;
    eprintln!("same best solution in {same}/{} cases", cases.len());
    assert!(
        rate >= 0.95,
        "default and exhaustive agree in only {:.1} % of cases",
        rate * 100.0
    );
}
