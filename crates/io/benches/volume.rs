//! Criterion benchmark of a labelled volume from its bytes to fragment surfaces
//! ([`boneset_io::build_case`]: NRRD parse, label boxes, surface nets and smoothing of every
//! label in parallel), at the size the issue names: 512 x 512 x 400 voxels of 0.4 x 0.4 x
//! 1.0 mm with 5 labels shaped like proximal humerus fragments (a shaft cylinder, a head
//! ball, three tuberosity-sized ellipsoids), raw uint8, the case.json listing none.
//!
//! `cargo bench -p boneset-io --bench volume`; after the run it prints the process's peak
//! resident memory (VmHWM), which includes the volume's bytes held by the benchmark.

use boneset_io::{build_case, volume_manifest, Limits};
use criterion::{criterion_group, criterion_main, Criterion};
use std::collections::BTreeMap;
use std::time::Duration;

const DIMS: [usize; 3] = [512, 512, 400];
const SPACING: [f64; 3] = [0.4, 0.4, 1.0];

/// The NRRD file: five labels that never share a voxel, 2 mm apart at least.
fn volume_bytes() -> Vec<u8> {
    let head = format!(
        "NRRD0004\ntype: uint8\ndimension: 3\nsizes: {} {} {}\nspace: left-posterior-superior\n\
         space directions: ({},0,0) (0,{},0) (0,0,{})\nspace origin: (-102.4,-102.4,0)\nencoding: raw\n\n",
        DIMS[0], DIMS[1], DIMS[2], SPACING[0], SPACING[1], SPACING[2]
    );
    let mut out = head.into_bytes();
    out.reserve(DIMS.iter().product());
    // Centres and semi-axes in mm (world minus origin).
    let ellipsoids: [(u8, [f64; 3], [f64; 3]); 4] = [
        (2, [102.0, 102.0, 300.0], [24.0, 24.0, 24.0]), // head
        (3, [136.0, 95.0, 285.0], [9.0, 12.0, 16.0]),   // greater tuberosity
        (4, [96.0, 135.0, 280.0], [8.0, 7.0, 12.0]),    // lesser tuberosity
        (5, [70.0, 100.0, 275.0], [6.0, 10.0, 9.0]),    // a small piece
    ];
    for k in 0..DIMS[2] {
        let z = k as f64 * SPACING[2];
        for j in 0..DIMS[1] {
            let y = j as f64 * SPACING[1];
            for i in 0..DIMS[0] {
                let x = i as f64 * SPACING[0];
                let mut l = 0u8;
                // The shaft: a cylinder of radius 13 mm up to 250 mm.
                if z > 20.0 && z < 250.0 && (x - 102.0).powi(2) + (y - 102.0).powi(2) < 169.0 {
                    l = 1;
                }
                for (label, c, r) in &ellipsoids {
                    let d = ((x - c[0]) / r[0]).powi(2)
                        + ((y - c[1]) / r[1]).powi(2)
                        + ((z - c[2]) / r[2]).powi(2);
                    if d < 1.0 {
                        l = *label;
                    }
                }
                out.push(l);
            }
        }
    }
    out
}

fn bench(c: &mut Criterion) {
    let name = "fracture.seg.nrrd";
    let files = BTreeMap::from([(name.to_string(), volume_bytes())]);
    let manifest = volume_manifest(name);
    let limits = Limits {
        max_mesh_bytes: 1 << 30,
        ..Limits::default()
    };
    let loaded = build_case(&manifest, &files, &limits).expect("the bench volume is a case");
    let triangles: usize = loaded
        .case
        .fragments
        .iter()
        .map(|f| f.mesh.triangles.len())
        .sum();
    eprintln!(
        "512 x 512 x 400, {} labels: {triangles} triangles",
        loaded.case.fragments.len()
    );
    drop(loaded);
    let mut g = c.benchmark_group("volume");
    g.sample_size(10).measurement_time(Duration::from_secs(40));
    g.bench_function("512x512x400 5 labels to surfaces", |b| {
        b.iter(|| build_case(&manifest, &files, &limits).unwrap())
    });
    g.finish();
    if let Ok(status) = std::fs::read_to_string("/proc/self/status") {
        if let Some(l) = status.lines().find(|l| l.starts_with("VmHWM")) {
            eprintln!(
                "peak resident memory of the bench process: {}",
                l[6..].trim()
            );
        }
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
