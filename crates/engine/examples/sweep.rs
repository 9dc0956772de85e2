//! Quick accuracy sweep on synthetic cases (development aid; `boneset eval` is the real one):
//! `cargo run --release -p boneset-engine --example sweep -- COUNT [PARAMS_JSON] [FRAGS]`.
use boneset_engine::{reconstruct, CancelToken, NoProgress, Params};
use boneset_synth::{generate, score::Scorer, MeshKind, Source, SynthSpec};

fn main() {
    let count: u64 = std::env::args().nth(1).map_or(20, |s| s.parse().unwrap());
    let overrides: serde_json::Value = std::env::args()
        .nth(2)
        .map_or(serde_json::json!({}), |s| serde_json::from_str(&s).unwrap());
    let only: Option<usize> = std::env::args().nth(3).map(|s| s.parse().unwrap());
    let params = Params::default().with_overrides(&overrides).unwrap();
    let shared =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/humerus");
    let meshes: Vec<boneset_engine::Mesh> =
        ["U35_F_proximal_humerus.stl", "O35_M_humerus_right.stl"]
            .iter()
            .filter_map(|f| boneset_io::read_mesh_file(&shared.join(f), &Default::default()).ok())
            .collect();
    let mut ok = 0;
    let mut times = Vec::new();
    for seed in 0..count {
        let frags = only.unwrap_or(2 + (seed % 4) as usize);
        let source = match seed % 3 {
            0 => Source::Phantom,
            k => meshes
                .get(k as usize - 1)
                .cloned()
                .map_or(Source::Phantom, Source::Mesh),
        };
        let kind = if seed % 2 == 0 {
            MeshKind::Shell
        } else {
            MeshKind::Open
        };
        let spec = SynthSpec {
            source,
            fragments: frags,
            kind,
            seed: 1000 + seed,
            ..Default::default()
        };
        let sc = match generate(&spec) {
            Ok(c) => c,
            Err(e) => {
                println!("seed {seed}: generation failed: {e}");
                continue;
            }
        };
        let t = std::time::Instant::now();
        let res = reconstruct(&sc.case, &params, &NoProgress, &CancelToken::new());
        let el = t.elapsed().as_secs_f64();
        times.push(el);
        let scorer = Scorer::from_synth(&sc);
        match res {
            Ok(r) => {
                let s = scorer.score(&r.solutions[0].transforms).unwrap();
                if s.clinically_acceptable {
                    ok += 1;
                }
                let detail: Vec<String> = s
                    .fragments
                    .iter()
                    .map(|f| format!("{}:{:.1}mm/{:.1}°", f.id, f.displacement_mm, f.rotation_deg))
                    .collect();
                let w: Vec<&str> = r.warnings.iter().map(|w| w.code.as_str()).collect();
                println!(
                    "seed {seed} n={frags} {:?} {:?} {} t={el:.2}s frem={:.3} {} {:?}",
                    spec.kind,
                    match spec.source {
                        Source::Phantom => "phantom",
                        _ => "mesh",
                    },
                    if s.clinically_acceptable {
                        "OK "
                    } else {
                        "BAD"
                    },
                    r.solutions[0].frem,
                    detail.join(" "),
                    w
                );
            }
            Err(e) => println!("seed {seed} n={frags}: engine error {e}"),
        }
    }
    times.sort_by(|a, b| a.total_cmp(b));
    println!(
        "acceptable {ok}/{count}; median time {:.2}s",
        times.get(times.len() / 2).copied().unwrap_or(0.0)
    );
}
