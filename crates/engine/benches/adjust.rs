//! Criterion benchmark of the interactive adjustment (target: 200 ms for 5 fragments, the
//! time a viewer can wait after the surgeon lets go of a fragment): a 5-fragment case from
//! the phantom and one from a real humerus (when `shared/` is there), one fragment nudged by
//! 2 mm and 2°, one locked; cold (the fragments prepared in the call) and in a session
//! (prepared once per job, `PreparedCase`).
//! `cargo bench -p boneset-engine --bench adjust`

use boneset_engine::adjust::{adjust, adjust_prepared, PreparedCase};
use boneset_engine::geometry::{from_rows, to_rows, Rigid};
use boneset_engine::{reconstruct, CancelToken, NoProgress, Params};
use boneset_synth::{generate, MeshKind, Source, SynthSpec};
use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("adjust");
    g.sample_size(20).measurement_time(Duration::from_secs(10));
    bench_source(&mut g, "phantom", Source::Phantom);
    // Real-mesh cases carry more triangles than the phantom: time them too when `shared/`
    // is beside the repository.
    let real = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/humerus/U35_F_proximal_humerus.stl");
    match boneset_io::read_mesh_file(&real, &Default::default()) {
        Ok(mesh) => bench_source(&mut g, "U35 humerus", Source::Mesh(mesh)),
        Err(e) => eprintln!(
            "SKIPPED: the real-mesh adjustment ({}: {e})",
            real.display()
        ),
    }
    g.finish();
}

fn bench_source(
    g: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    name: &str,
    source: Source,
) {
    let params = Params::default();
    let case = generate(&SynthSpec {
        source,
        fragments: 5,
        kind: MeshKind::Shell,
        seed: 105,
        ..Default::default()
    })
    .expect("5-fragment case")
    .case;
    let r = reconstruct(&case, &params, &NoProgress, &CancelToken::new()).unwrap();
    let s = &r.solutions[0];
    let mut others = s.transforms.keys().filter(|k| **k != r.reference_fragment);
    let nudge = others.next().unwrap().clone();
    let lock = others.next().unwrap().clone();
    let step = Rigid::from_parts(
        Translation3::new(2.0, 0.0, 0.0),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 1.0, 0.0) * 2f64.to_radians()),
    );
    let edits = BTreeMap::from([(
        nudge.clone(),
        to_rows(&(step * from_rows(&s.transforms[&nudge]))),
    )]);
    let locked = BTreeSet::from([lock]);
    g.bench_function(
        format!("{name}: 5 fragments, one nudged, one locked"),
        |b| b.iter(|| adjust(&case, &params, &r, 1, &edits, &locked).unwrap()),
    );
    let prepared = PreparedCase::new(&case, &params, &r).unwrap();
    g.bench_function(
        format!("{name}: 5 fragments, one nudged, one locked, prepared once"),
        |b| b.iter(|| adjust_prepared(&prepared, &case, &params, &r, 1, &edits, &locked).unwrap()),
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
