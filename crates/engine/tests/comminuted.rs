//! Comminuted fractures: the split lesser tuberosity of the 7-fragment plan is a small shell
//! piece from beside the bicipital groove, where the inner cortex bulges more than the outer
//! one. Taking the inner wall for the outer cortex there places the piece turned over (lt2 at
//! 179 degrees, no warning) in the first two cases below; the other-side stage of the pipeline
//! must place every fragment within 5 mm and 10 degrees.
//!
//! Two more from `boneset eval --counts 7,8` (U35) that were turned over once the other side
//! was tried: seed 52 (7 fragments), where the trim meant for merged walls left lt2's concave
//! outer cortex 2 mm² of 161; seed 68 (8 fragments), where gt and lt2 both had the wrong wall
//! and each swap was tried on assemblies built with the other's wrong side.

mod common;

use boneset_synth::{generate, MeshKind, Source, SynthSpec};

#[test]
fn a_small_concave_shell_piece_is_not_turned_over() {
    let Some(meshes) = common::humerus_meshes() else {
        return;
    };
    // (mesh: 0 O35, 1 U35; seed; fragments).
    for (m, seed, fragments) in [(0usize, 2u64, 7usize), (1, 5, 7), (1, 52, 7), (1, 68, 8)] {
        let c = generate(&SynthSpec {
            source: Source::Mesh(meshes[m].clone()),
            fragments,
            kind: MeshKind::Shell,
            seed,
            ..Default::default()
        })
        .expect("the case generates");
        let label = format!("{fragments} fragments, mesh {m}, seed {seed}");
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
