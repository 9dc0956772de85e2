//! Development aid: engine measures under the TRUE poses of a synthetic case.
//! `cargo run --release -p boneset-engine --example diagnose -- SEED FRAGMENTS KIND(shell|open) SOURCE(0 phantom,1 U35,2 O35)`
use boneset_engine::assembly::{frem, interpenetration, total_contact, unmatched_length};
use boneset_engine::fragments::{prepare, select, PreparedFragment};
use boneset_engine::geometry::{from_rows, Rigid};
use boneset_engine::Params;
use boneset_synth::{generate, MeshKind, Source, SynthSpec};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let seed: u64 = a[1].parse().unwrap();
    let frags: usize = a[2].parse().unwrap();
    let kind = if a[3] == "shell" {
        MeshKind::Shell
    } else {
        MeshKind::Open
    };
    let source = source(&a[4]);
    let sc = generate(&SynthSpec {
        source,
        fragments: frags,
        kind,
        seed,
        ..Default::default()
    })
    .unwrap();
    let params = Params::default();
    let sel = select(&sc.case, &params).unwrap();
    let prepared: Vec<_> = sel
        .included
        .iter()
        .map(|&i| {
            prepare(
                i,
                &sc.case.fragments[i],
                sel.roles[i],
                sel.areas[i],
                &params,
            )
            .unwrap()
        })
        .collect();
    // True pose in the original frame: inv(D).
    let poses: Vec<Rigid> = prepared
        .iter()
        .map(|p| {
            let id = &p.id;
            let d = boneset_synth::matrix_rows(&sc.truth.fragments[id].d);
            from_rows(&d).inverse()
        })
        .collect();
    let n = prepared.len();
    let full = (1u32 << n) - 1;
    println!(
        "frem(true) {:.3}  contact(true) {:.1} mm",
        frem(&prepared, &poses, full),
        total_contact(&prepared, &poses, full, 2.0, 1.0)
    );
    report(&prepared, &poses, full);
}

/// The bone the case is broken from: `0` the phantom, `1` the shared U35 humerus, else O35.
fn source(which: &str) -> Source {
    let shared =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/humerus");
    let read = |name: &str| {
        Source::Mesh(boneset_io::read_mesh_file(&shared.join(name), &Default::default()).unwrap())
    };
    match which {
        "0" => Source::Phantom,
        "1" => read("U35_F_proximal_humerus.stl"),
        _ => read("O35_M_humerus_right.stl"),
    }
}

/// Per fragment at the true poses: its line and surface, what penetrates what, and how much
/// of each line is left unmatched.
fn report(prepared: &[PreparedFragment], poses: &[Rigid], full: u32) {
    let n = prepared.len();
    for f in prepared {
        let outer_area: f64 = f.surface.outer_areas.iter().sum();
        println!(
            "{}: line {} pts, outer area {:.0} of faces {}, samples {} (interior {})",
            f.id,
            f.line_points.len(),
            outer_area,
            f.surface.face_count(),
            f.surface.samples.len(),
            f.surface.samples.iter().filter(|s| s.interior).count()
        );
    }
    for i in 0..n {
        for j in 0..n {
            if i != j {
                let p = interpenetration(prepared, poses, 1 << i, 1 << j);
                if p > 0.0 {
                    println!(
                        "penetration {} vs {}: {:.3}",
                        prepared[i].id, prepared[j].id, p
                    );
                }
            }
        }
    }
    for (f, len) in unmatched_length(prepared, poses, full, 2.5, 1.0) {
        println!(
            "unmatched {}: {:.0} mm of {:.0}",
            prepared[f].id,
            len,
            prepared[f].line_points.len()
        );
    }
}
