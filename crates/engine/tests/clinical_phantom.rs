//! The clinical measures on the synthetic generator's bones, whose anatomy the generator
//! knows independently (its own head-sphere and articular-surface fit in the bone frame):
//! the measured head-shaft angle agrees with the generator's head axis (this test found that a
//! sphere through all of a shell's vertices fits its inner cortex).

use boneset_engine::clinical::measure;
use boneset_engine::geometry::{to_rows, Rigid};
use boneset_engine::{Case, Fragment, Params};
use boneset_synth::phantom::{phantom, PhantomParams};
use boneset_synth::{generate, MeshKind, Source, SynthSpec};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

#[test]
fn head_shaft_angle_of_the_phantom_matches_its_anatomy() {
    for (seed, kind) in [
        (3, MeshKind::Shell),
        (4, MeshKind::Open),
        (5, MeshKind::Shell),
    ] {
        let s = generate(&SynthSpec {
            source: Source::Phantom,
            fragments: 3,
            kind,
            seed,
            ..Default::default()
        })
        .unwrap();
        // The fragments in the bone frame (z proximal along the shaft), unmoved.
        let case = Case {
            id: "phantom".into(),
            fragments: s
                .fragments
                .iter()
                .map(|f| Fragment {
                    id: f.id.clone(),
                    role: Some(f.role),
                    mesh: f.mesh_original.clone(),
                    fracture_lines: vec![],
                })
                .collect(),
        };
        let t: BTreeMap<String, [[f64; 4]; 4]> = s
            .fragments
            .iter()
            .map(|f| (f.id.clone(), to_rows(&Rigid::identity())))
            .collect();
        let m = measure(&case, &Params::default(), &t).unwrap();
        // The same bone as the generator's: its first draw from the seeded generator.
        let anatomy = phantom(&PhantomParams::random(&mut ChaCha8Rng::seed_from_u64(seed))).anatomy;
        let expected = (-Vector3::z()).angle(&anatomy.head_axis).to_degrees();
        let got = m.head_shaft_angle_deg.value.unwrap();
        eprintln!("seed {seed} {kind:?}: head-shaft angle {got:.1}°, generator {expected:.1}°, radius {:?} vs {}", m.head_radius_mm, anatomy.head_radius);
        // The head fragment carries only part of the articular surface and the shaft
        // fragment's principal axis tilts a little from the bone's: measured 0.8°, 3.8° and
        // 6.3° apart on these three (radiographic readings vary by about 5°).
        assert!(
            (got - expected).abs() < 8.0,
            "seed {seed}: {got} vs {expected}"
        );
    }
}
