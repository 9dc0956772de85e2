//! Criterion benchmark of finding fracture lines on fragments uploaded without them (the issue
//! asks at most 30 ms per 100 000 triangles, so that a case without lines costs at most 10 %
//! more than with them): fragments broken from the real proximal humerus of
//! `shared/data/humerus` (the phantom when it is absent, said with SKIPPED), of each mesh kind;
//! each id carries the case's triangle count, so time per 100 000 triangles is the median
//! times 100 000 / triangles.
//!
//! `cargo bench -p boneset-engine --bench line_finding`

use boneset_engine::fracture_surface::find_lines;
use boneset_synth::{generate, MeshKind, Source, SynthSpec};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::path::PathBuf;
use std::time::Duration;

fn source() -> (String, Source) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/humerus/U35_F_proximal_humerus.stl");
    match boneset_io::read_mesh_file(&path, &Default::default()) {
        Ok(m) => ("U35_F".into(), Source::Mesh(m)),
        Err(e) => {
            eprintln!(
                "SKIPPED: the real humerus ({}: {e}); the phantom instead",
                path.display()
            );
            ("phantom".into(), Source::Phantom)
        }
    }
}

fn bench(c: &mut Criterion) {
    let (name, src) = source();
    let mut g = c.benchmark_group("find_lines");
    g.sample_size(10).measurement_time(Duration::from_secs(8));
    for (kind, voxel) in [
        (MeshKind::Shell, 0.6),
        (MeshKind::Open, 0.6),
        (MeshKind::CtShell, 0.6),
        (MeshKind::Solid, 0.6),
        (MeshKind::Solid, 0.4),
    ] {
        let case = generate(&SynthSpec {
            source: src.clone(),
            fragments: 4,
            kind,
            voxel_size_mm: voxel,
            seed: 230,
            ..SynthSpec::default()
        })
        .expect("a 4-fragment case")
        .case;
        let triangles: usize = case.fragments.iter().map(|f| f.mesh.triangles.len()).sum();
        g.throughput(Throughput::Elements(triangles as u64));
        let id = format!("{name} {kind:?} voxel {voxel} mm, {triangles} triangles");
        g.bench_with_input(BenchmarkId::from_parameter(id), &case, |b, case| {
            b.iter(|| {
                for f in &case.fragments {
                    let _ = find_lines(&f.mesh);
                }
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
