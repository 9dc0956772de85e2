//! Fragments as a CT segmentation hands them over: cases from the real humerus
//! meshes of `shared/data/humerus`, voxelised at 0.4-1.0 mm (point spread 0-0.5 mm) and meshed
//! per fragment, as SOLID fragments (marrow filled) and as CT-made CORTICAL SHELLS, 2-5
//! fragments, every fragment randomly moved:
//! - at least 90 % of each kind within 5 mm and 10 degrees;
//! - every wrong result carries a warning;
//! - the detected mesh kind is reported for every fragment, and is right (solid or shell) for
//!   at least 90 % of the fragments of each kind.

mod common;

use boneset_engine::{Mesh, WarningCode};
use boneset_synth::{generate, MeshKind, Source, SynthSpec};

const CASES_PER_KIND: usize = 12;
const VOXELS: [f64; 4] = [0.6, 0.8, 0.4, 1.0];
const SPREADS: [f64; 3] = [0.0, 0.5, 0.3];

#[derive(Default, Debug)]
struct Tally {
    cases: usize,
    correct: usize,
    wrong: usize,
    wrong_warned: usize,
    fragments: usize,
    detected_solid: usize,
}

fn run_kind(meshes: &[Mesh], kind: MeshKind) -> Tally {
    let mut t = Tally::default();
    let mut seed = 15_000 + if kind == MeshKind::Solid { 0 } else { 500 };
    while t.cases < CASES_PER_KIND {
        seed += 1;
        let k = t.cases;
        let spec = SynthSpec {
            source: Source::Mesh(meshes[k % meshes.len()].clone()),
            fragments: [2, 3, 4, 5][k % 4],
            kind,
            line_noise: 0.3,
            voxel_size_mm: VOXELS[k % VOXELS.len()],
            point_spread_mm: SPREADS[k % SPREADS.len()],
            seed,
            ..Default::default()
        };
        let Ok(c) = generate(&spec) else {
            continue;
        };
        let label = format!(
            "{kind:?} n={} voxel {} spread {} seed {seed}",
            spec.fragments, spec.voxel_size_mm, spec.point_spread_mm
        );
        let (res, score, codes) = common::reconstruct_scored(&c, &label);
        t.cases += 1;
        if score.clinically_acceptable {
            t.correct += 1;
        } else {
            t.wrong += 1;
            if codes.iter().any(|&w| w != WarningCode::RoleInferred) {
                t.wrong_warned += 1;
            }
        }
        assert_eq!(
            res.mesh_kinds.len(),
            c.case.fragments.len(),
            "{label}: a mesh kind for every fragment"
        );
        t.fragments += res.mesh_kinds.len();
        t.detected_solid += res
            .mesh_kinds
            .values()
            .filter(|&&m| m == boneset_engine::MeshKind::Solid)
            .count();
        let errors: Vec<String> = score
            .fragments
            .iter()
            .map(|f| format!("{}:{:.1}mm/{:.1}°", f.id, f.displacement_mm, f.rotation_deg))
            .collect();
        eprintln!(
            "{label}: {} {} kinds {:?} warnings {codes:?}",
            if score.clinically_acceptable {
                "ok "
            } else {
                "BAD"
            },
            errors.join(" "),
            res.mesh_kinds.values().collect::<Vec<_>>()
        );
    }
    eprintln!("{kind:?}: {t:?}");
    t
}

#[test]
fn ct_made_solid_and_shell_fragments_are_reconstructed() {
    let Some(meshes) = common::humerus_meshes() else {
        return;
    };
    let mut failures = Vec::new();
    for kind in [MeshKind::Solid, MeshKind::CtShell] {
        let t = run_kind(&meshes, kind);
        if (t.correct as f64) < 0.9 * t.cases as f64 {
            failures.push(format!(
                "{kind:?}: {}/{} within the cut-off",
                t.correct, t.cases
            ));
        }
        if t.wrong_warned < t.wrong {
            failures.push(format!(
                "{kind:?}: {} of {} wrong results carry no warning",
                t.wrong - t.wrong_warned,
                t.wrong
            ));
        }
        eprintln!(
            "{kind:?}: {} of {} fragments detected as solid",
            t.detected_solid, t.fragments
        );
        let right = if kind == MeshKind::Solid {
            t.detected_solid
        } else {
            t.fragments - t.detected_solid
        };
        if (right as f64) < 0.9 * t.fragments as f64 {
            failures.push(format!(
                "{kind:?}: the mesh kind is right for {right} of {} fragments",
                t.fragments
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("; "));
}
