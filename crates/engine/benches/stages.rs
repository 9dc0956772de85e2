//! Criterion benchmarks of each stage (scale space, pairwise reduction, merge, search) and of
//! the whole engine per fragment count, on synthetic phantom cases (self-contained).
//! `cargo bench -p boneset-engine --bench stages`

use boneset_engine::fragments::{prepare, select, PreparedFragment};
use boneset_engine::matching::pairwise_reduction;
use boneset_engine::merge::merge_lines;
use boneset_engine::scale_space::ScaleSpace;
use boneset_engine::search::{search, search_units, Tracker};
use boneset_engine::{reconstruct, CancelToken, Case, NoProgress, Params};
use boneset_synth::{generate, MeshKind, Source, SynthSpec};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use std::time::Duration;

fn case(fragments: usize, seed: u64) -> Case {
    generate(&SynthSpec {
        source: Source::Phantom,
        fragments,
        kind: MeshKind::Shell,
        seed,
        ..Default::default()
    })
    .expect("phantom case")
    .case
}

fn prepared(case: &Case, params: &Params) -> Vec<PreparedFragment> {
    let sel = select(case, params).unwrap();
    sel.included
        .iter()
        .map(|&i| prepare(i, &case.fragments[i], sel.roles[i], sel.areas[i], params).unwrap())
        .collect()
}

fn stages(c: &mut Criterion) {
    let params = Params::default();
    let case3 = case(3, 7);
    let frags = prepared(&case3, &params);
    let mut g = c.benchmark_group("stages");
    g.sample_size(20).measurement_time(Duration::from_secs(5));
    g.bench_function("prepare_fragment (lines, outer cortex, scale space)", |b| {
        let sel = select(&case3, &params).unwrap();
        b.iter(|| prepare(0, &case3.fragments[0], sel.roles[0], sel.areas[0], &params).unwrap())
    });
    g.bench_function("scale_space (one line, 5 scales)", |b| {
        b.iter(|| ScaleSpace::new(&frags[1].lines[0], &params))
    });
    let pair = |a: &PreparedFragment, b: &PreparedFragment| {
        let la: Vec<_> = a.lines.iter().zip(&a.spaces).collect();
        let lb: Vec<_> = b.lines.iter().zip(&b.spaces).collect();
        let mut n = 0;
        pairwise_reduction(&la, &lb, &params, &mut n)
    };
    g.bench_function("pairwise_reduction (two fragments)", |b| {
        b.iter(|| pair(&frags[0], &frags[1]))
    });
    let best = pair(&frags[0], &frags[1])
        .into_iter()
        .next()
        .expect("a candidate");
    g.bench_function("merge (merged fracture line)", |b| {
        b.iter(|| merge_lines(&frags[0].lines, &frags[1].lines, &best, &params))
    });
    g.bench_function("search (3 fragments, subsets)", |b| {
        b.iter(|| {
            let t = Tracker::new(&NoProgress, search_units(3, params.search));
            search(&frags, &params, &t, &CancelToken::new()).unwrap()
        })
    });
    g.finish();
}

fn end_to_end(c: &mut Criterion) {
    let params = Params::default();
    let mut g = c.benchmark_group("reconstruct");
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    for n in 2..=5 {
        let case = case(n, 100 + n as u64);
        g.bench_with_input(BenchmarkId::new("fragments", n), &case, |b, case| {
            b.iter(|| reconstruct(case, &params, &NoProgress, &CancelToken::new()).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, stages, end_to_end);
criterion_main!(benches);
