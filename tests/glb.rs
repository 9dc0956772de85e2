//! The glTF writer on real meshes (the shared k3 example) and on a synthetic case, with
//! rigid transforms, checked by the Khronos glTF validator.

mod common;

use boneset::export::gltf::{scene_glb, SceneFragment};
use common::*;
use nalgebra::{Rotation3, Vector3};

fn rigid(i: usize) -> [[f64; 4]; 4] {
    let r = Rotation3::from_axis_angle(&Vector3::y_axis(), 0.3 * i as f64)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), 0.7);
    let m = r.matrix();
    let mut t = [[0.0; 4]; 4];
    for a in 0..3 {
        for b in 0..3 {
            t[a][b] = m[(a, b)];
        }
        t[a][3] = 10.0 * (i + a) as f64;
    }
    t[3][3] = 1.0;
    t
}

fn check(case: &boneset_engine::Case) {
    let frags: Vec<SceneFragment> = case
        .fragments
        .iter()
        .enumerate()
        .map(|(i, f)| SceneFragment {
            id: &f.id,
            mesh: &f.mesh,
            lines: &f.fracture_lines,
            transform: if i == 0 {
                [
                    [1.0, 0.0, 0.0, 0.0],
                    [0.0, 1.0, 0.0, 0.0],
                    [0.0, 0.0, 1.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0],
                ]
            } else {
                rigid(i)
            },
        })
        .collect();
    let glb = scene_glb(&frags, &case.id, 1, 0.5);
    // None: validate_glb said SKIPPED (a failure under BONESET_REQUIRE_TOOLS=1).
    if let Some(report) = validate_glb(&glb) {
        assert_eq!(report["numErrors"], 0, "{report}");
        assert_eq!(report["numWarnings"], 0, "{report}");
        assert_eq!(
            report["info"]["drawCallCount"].as_u64().unwrap() as usize,
            frags.len() + frags.iter().map(|f| f.lines.len()).sum::<usize>()
        );
    }
}

#[test]
fn scene_of_the_shared_k3_example_validates() {
    let Some(dir) = shared_example("k3-shell") else {
        return;
    };
    let loaded = boneset_io::load_case_dir(&dir, &boneset_io::Limits::default()).unwrap();
    check(&loaded.case);
}

#[test]
fn scene_of_a_phantom_case_validates() {
    let case = boneset_synth::generate(&boneset_synth::SynthSpec {
        fragments: 4,
        seed: 5,
        ..Default::default()
    })
    .unwrap();
    check(&case.case);
}
