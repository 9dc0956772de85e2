//! Run the engine on a case directory with a truth.json beside it and print per-fragment
//! errors (the generator's scorer, as `boneset eval` scores): `cargo run -p boneset-engine --example score_example -- ../shared/examples/k3-shell`.
use boneset_engine::geometry::from_rows;
use boneset_engine::{reconstruct, CancelToken, NoProgress, Params};
use boneset_synth::score::Scorer;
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
    let params = Params::default().with_overrides(&overrides).unwrap();
    let t0 = std::time::Instant::now();
    let res = reconstruct(&loaded.case, &params, &NoProgress, &CancelToken::new()).unwrap();
    println!("elapsed {:?} stats {:?}", t0.elapsed(), res.stats);
    println!("warnings {:?}", res.warnings);
    if let Some(best) = res.solutions.first() {
        println!("best warnings {:?}", best.warnings);
    }
    // The generator's scorer (the one `boneset eval` uses) reads truth.json and the
    // original surface it names.
    let scorer = Scorer::from_dir(Path::new(&dir)).unwrap();
    // SOLUTIONS=n prints the first n ranked solutions (3 by default).
    let shown = std::env::var("SOLUTIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    for s in res.solutions.iter().take(shown) {
        print!(
            "rank {} frem {:.3} conf {:.2} tree {} |",
            s.rank, s.frem, s.confidence, s.merge_tree
        );
        for f in scorer.score(&s.transforms).unwrap().fragments {
            print!(
                " {}: {:.2}mm {:.2}deg",
                f.id, f.displacement_mm, f.rotation_deg
            );
        }
        println!();
    }
    // FRAG lines (best solution): per fragment its error, its line with no partner and its
    // contacts (mm), and its bound: what a warning could be told from.
    if let Some(best) = res.solutions.first() {
        for f in scorer.score(&best.transforms).unwrap().fragments {
            let contact: f64 = best
                .contacts
                .iter()
                .filter(|c| c.fragments.contains(&f.id))
                .map(|c| c.length_mm)
                .sum();
            let unmatched = best.unmatched_line_mm.get(&f.id).copied().unwrap_or(0.0);
            let bound = best
                .uncertainty
                .get(&f.id)
                .map(|u| format!("{:.1} {:.1}", u.mm, u.deg))
                .unwrap_or_else(|| "- -".into());
            println!(
                "FRAG {} {:.2} {:.2} unmatched {unmatched:.1} contact {contact:.1} bound {bound}",
                f.id, f.displacement_mm, f.rotation_deg
            );
        }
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
