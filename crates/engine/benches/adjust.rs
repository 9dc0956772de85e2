//! Criterion benchmark of the interactive adjustment (target: 200 ms for 5 fragments, the
//! time a viewer can wait after the surgeon lets go of a fragment): a 5-fragment phantom
//! case, one fragment nudged by 2 mm and 2°, one locked; cold (the fragments prepared in the
//! call) and in a session (prepared once per job, `PreparedCase`).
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
    let params = Params::default();
    let case = generate(&SynthSpec {
        source: Source::Phantom,
        fragments: 5,
        kind: MeshKind::Shell,
        seed: 105,
        ..Default::default()
    })
    .expect("phantom case")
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
    let mut g = c.benchmark_group("adjust");
    g.sample_size(20).measurement_time(Duration::from_secs(10));
    g.bench_function("5 fragments, one nudged, one locked", |b| {
        b.iter(|| adjust(&case, &params, &r, 1, &edits, &locked).unwrap())
    });
    let prepared = PreparedCase::new(&case, &params, &r).unwrap();
    g.bench_function("5 fragments, one nudged, one locked, prepared once", |b| {
        b.iter(|| adjust_prepared(&prepared, &case, &params, &r, 1, &edits, &locked).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
