//! Criterion benchmarks of the fixed cost of a reconstruction, the part that does not depend
//! on the search: reading the meshes and preparing the fragments (outer cortex, normals, k-d
//! trees, scale spaces). Cases come from the real humeri in `shared/data/humerus` (the
//! phantom when they are absent, said with SKIPPED), and from the same cases with every mesh
//! subdivided, to check that the cost stays linear in the triangles up to about 1 000 000.
//!
//! `cargo bench -p boneset-engine --bench fixed_cost` (`-- "read and prepare"` for the fixed
//! cost with the reading of the case directory); each benchmark's id carries the
//! triangle count, so time per 100 000 triangles is the median times 100 000 / triangles.

use boneset_engine::fragments::{prepare_sides, select, MIN_OTHER_SIDE_MM2};
use boneset_engine::{Case, Mesh, Params};
use boneset_io::{encode_mesh, read_mesh, Limits, MeshFormat};
use boneset_synth::meshops::subdivide_long_edges;
use boneset_synth::{generate, MeshKind, Source, SynthCase, SynthSpec};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rayon::prelude::*;
use std::path::PathBuf;
use std::time::Duration;

/// The bone to break: the real proximal humerus when `shared/` is there.
fn source() -> (String, Source) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/humerus/U35_F_proximal_humerus.stl");
    match boneset_io::read_mesh_file(&path, &Limits::default()) {
        Ok(m) => ("U35_F".into(), Source::Mesh(m)),
        Err(e) => {
            eprintln!("SKIPPED real meshes ({e}); benchmarking the phantom instead");
            ("phantom".into(), Source::Phantom)
        }
    }
}

fn synth_case(fragments: usize, seed: u64) -> SynthCase {
    let (_, src) = source();
    generate(&SynthSpec {
        source: src,
        fragments,
        kind: MeshKind::Shell,
        seed,
        ..Default::default()
    })
    .expect("synthetic case")
}

fn case(fragments: usize, seed: u64) -> Case {
    synth_case(fragments, seed).case
}

fn triangles(case: &Case) -> usize {
    case.fragments.iter().map(|f| f.mesh.triangles.len()).sum()
}

/// The case with every mesh's edges split until none is longer than `max_edge` (same surface,
/// more triangles; the lines stay on it).
fn densified(case: &Case, max_edge: f64) -> Case {
    let mut c = case.clone();
    for f in &mut c.fragments {
        f.mesh = subdivide_long_edges(&f.mesh, max_edge);
    }
    c
}

/// Everything a reconstruction does before its search: area filter and roles, then every
/// fragment prepared, in parallel as the pipeline does (with the other wall of a closed
/// non-reference fragment where it is large enough).
fn prepare_all(case: &Case, params: &Params) -> usize {
    let sel = select(case, params).unwrap();
    sel.included
        .par_iter()
        .map(|&i| {
            let min_other = if i == sel.reference {
                f64::INFINITY
            } else {
                MIN_OTHER_SIDE_MM2
            };
            let (likely, other) = prepare_sides(
                i,
                &case.fragments[i],
                sel.roles[i],
                sel.areas[i],
                params,
                min_other,
                None,
            )
            .unwrap();
            likely.line_points.len() + other.map_or(0, |o| o.line_points.len())
        })
        .sum()
}

fn prepare_bench(c: &mut Criterion) {
    let params = Params::default();
    let (label, _) = source();
    let base = case(3, 11);
    let mut g = c.benchmark_group(format!("prepare ({label}, 3 fragments)"));
    g.sample_size(10).measurement_time(Duration::from_secs(8));
    // Edge lengths chosen so the case grows from about 150 000 to about 1 000 000 triangles.
    for (name, case) in [
        ("as generated", base.clone()),
        ("edges <= 0.6 mm", densified(&base, 0.6)),
        ("edges <= 0.35 mm", densified(&base, 0.35)),
    ] {
        let n = triangles(&case);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(
            BenchmarkId::new(name, format!("{n} triangles")),
            &case,
            |b, case| b.iter(|| prepare_all(case, &params)),
        );
    }
    g.finish();
}

fn read_bench(c: &mut Criterion) {
    let base = case(3, 11);
    let mesh: &Mesh = &base
        .fragments
        .iter()
        .max_by_key(|f| f.mesh.triangles.len())
        .unwrap()
        .mesh;
    let limits = Limits::default();
    let mut g = c.benchmark_group("read (largest fragment)");
    g.sample_size(20).measurement_time(Duration::from_secs(4));
    g.throughput(Throughput::Elements(mesh.triangles.len() as u64));
    for (format, file) in [
        (MeshFormat::StlBinary, "f.stl"),
        (MeshFormat::PlyBinaryLittleEndian, "f.ply"),
        (MeshFormat::Obj, "f.obj"),
        (MeshFormat::PlyAscii, "f.ply"),
        (MeshFormat::StlAscii, "f.stl"),
    ] {
        let bytes = encode_mesh(mesh, format).unwrap();
        g.bench_with_input(
            BenchmarkId::new(format.name(), format!("{} triangles", mesh.triangles.len())),
            &bytes,
            |b, bytes| b.iter(|| read_mesh(file, bytes, &limits).unwrap()),
        );
    }
    g.finish();
}

/// The whole fixed cost as `boneset reconstruct` pays it: the case directory read (its meshes
/// in parallel, binary STL, binary PLY and OBJ as `boneset synth` writes them), then every
/// fragment prepared.
fn read_and_prepare_bench(c: &mut Criterion) {
    let params = Params::default();
    let (label, _) = source();
    let base = synth_case(3, 11);
    let root = std::env::temp_dir().join(format!("boneset-fixed-cost-{}", std::process::id()));
    let mut g = c.benchmark_group(format!("read and prepare ({label}, 3 fragments)"));
    g.sample_size(10).measurement_time(Duration::from_secs(8));
    for (name, max_edge) in [("as generated", None), ("edges <= 0.6 mm", Some(0.6))] {
        let mut sc = base.clone();
        if let Some(e) = max_edge {
            sc.case = densified(&sc.case, e);
        }
        let dir = root.join(name.replace([' ', '<', '=', '.'], "_"));
        sc.write(&dir).expect("case written");
        let case_dir = dir.join(&sc.truth.case_dir);
        let n = triangles(&sc.case);
        let limits = Limits::default();
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(
            BenchmarkId::new(name, format!("{n} triangles")),
            &case_dir,
            |b, case_dir| {
                b.iter(|| {
                    let loaded = boneset_io::load_case_dir(case_dir, &limits).unwrap();
                    prepare_all(&loaded.case, &params)
                })
            },
        );
    }
    g.finish();
    let _ = std::fs::remove_dir_all(&root);
}

criterion_group!(benches, prepare_bench, read_bench, read_and_prepare_bench);
criterion_main!(benches);
