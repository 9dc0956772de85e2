//! Run the engine on a case directory with a truth.json beside it and print per-fragment
//! errors: `cargo run -p boneset-engine --example score_example -- ../shared/examples/k3-shell`.
use boneset_engine::geometry::{from_rows, Rigid};
use boneset_engine::{reconstruct, CancelToken, NoProgress, Params};
use std::path::Path;

fn main() {
    let dir = std::env::args()
        .nth(1)
        .expect("case folder with case/ and truth.json");
    let overrides: serde_json::Value = std::env::args()
        .nth(2)
        .map(|s| serde_json::from_str(&s).unwrap())
        .unwrap_or(serde_json::json!({}));
    let loaded =
        boneset_io::load_case_dir(&Path::new(&dir).join("case"), &Default::default()).unwrap();
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(Path::new(&dir).join("truth.json")).unwrap())
            .unwrap();
    let params = Params::default().with_overrides(&overrides).unwrap();
    let t0 = std::time::Instant::now();
    let res = reconstruct(&loaded.case, &params, &NoProgress, &CancelToken::new()).unwrap();
    println!("elapsed {:?} stats {:?}", t0.elapsed(), res.stats);
    println!("warnings {:?}", res.warnings);
    let d = |id: &str| -> Rigid {
        let rows: [[f64; 4]; 4] =
            serde_json::from_value(truth["fragments"][id]["D"].clone()).unwrap();
        from_rows(&rows)
    };
    let reference = res.reference_fragment.clone();
    for s in res.solutions.iter().take(3) {
        let ts = from_rows(&s.transforms[&reference]) * d(&reference);
        print!(
            "rank {} frem {:.3} conf {:.2} tree {} |",
            s.rank, s.frem, s.confidence, s.merge_tree
        );
        for (id, m) in &s.transforms {
            let tf = from_rows(m) * d(id);
            let e = ts.inverse() * tf;
            // Displacement of the fragment's mesh points in the original frame.
            let frag = loaded.case.fragments.iter().find(|f| &f.id == id).unwrap();
            let dinv = d(id).inverse();
            let pts: Vec<_> = frag
                .mesh
                .vertices
                .iter()
                .step_by(10)
                .map(|p| dinv * p)
                .collect();
            let disp = pts.iter().map(|p| (e * p - p).norm()).sum::<f64>() / pts.len() as f64;
            print!(
                " {id}: {:.2}mm {:.2}deg",
                disp,
                e.rotation.angle().to_degrees()
            );
        }
        println!();
    }
    if res.solutions.len() > 1 {
        for (id, m) in &res.solutions[0].transforms {
            let a = from_rows(m);
            let b = from_rows(&res.solutions[1].transforms[id]);
            let e = a.inverse() * b;
            println!(
                "rank1 vs rank2 {id}: rot {:.3} deg, t {:.3}",
                e.rotation.angle().to_degrees(),
                e.translation.vector.norm()
            );
        }
    }
}
