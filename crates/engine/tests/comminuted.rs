//! Comminuted fractures (issue 9, item 4): the split lesser tuberosity of the 7-fragment plan
//! is a small shell piece from beside the bicipital groove, where the inner cortex bulges more
//! than the outer one. The engine of 01d4706 took the inner wall for the outer cortex there
//! and placed the piece turned over (lt2 at 179 degrees, no warning) in both cases below; the
//! other-side stage of the pipeline must place every fragment within 5 mm and 10 degrees.

mod common;

use boneset_synth::{generate, MeshKind, Source, SynthSpec};

#[test]
fn a_small_concave_shell_piece_is_not_turned_over() {
    let Some(meshes) = common::humerus_meshes() else {
        if std::env::var("BONESET_REQUIRE_SHARED").is_ok_and(|v| v == "1") {
            panic!("the real humerus meshes are missing, and BONESET_REQUIRE_SHARED=1 says they must be there");
        }
        return;
    };
    // (mesh: 0 O35, 1 U35; seed), 7 fragments each.
    for (m, seed) in [(0usize, 2u64), (1, 5)] {
        let c = generate(&SynthSpec {
            source: Source::Mesh(meshes[m].clone()),
            fragments: 7,
            kind: MeshKind::Shell,
            seed,
            ..Default::default()
        })
        .expect("the case generates");
        let label = format!("7 fragments, mesh {m}, seed {seed}");
        let (res, score, _) = common::reconstruct_scored(&c, &label);
        assert!(
            score.unplaced.is_empty(),
            "{label}: unplaced {:?}",
            score.unplaced
        );
        for f in &score.fragments {
            assert!(
                f.rotation_deg < 10.0 && f.displacement_mm < 5.0,
                "{label}: {} off by {:.1} mm / {:.1} deg (warnings {:?})",
                f.id,
                f.displacement_mm,
                f.rotation_deg,
                res.warnings.iter().map(|w| w.code).collect::<Vec<_>>()
            );
        }
    }
}
