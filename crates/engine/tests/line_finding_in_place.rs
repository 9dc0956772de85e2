//! Fracture lines found on CT-made solid fragments that lie where the CT left them (each
//! fragment turned about its centroid by up to `ROT` degrees and shifted by up to 2 mm),
//! against the generator's true lines: the neighbours tell the fracture faces (they face
//! one) from the outer cortex. The same cases as `line_finding.rs`.

mod common;

use boneset_engine::fracture_surface::{find_lines_among, Neighbours};
use boneset_engine::Mesh;
use boneset_synth::{generate, MeshKind, Source, SynthSpec};
use common::{dense, dist_to_polyline};
use nalgebra::{Matrix4, Point3, Rotation3, Translation3, Unit, Vector3};

/// Not yet met: with the fragments where the CT left them, the found lines of CT solids lie
/// within 1 mm of the truth over 80 % of their length and cover 86 % of the true lines at up
/// to 8 degrees of rotation (`ROT=8`), 74 % / 79 % at 20 (the default), 67 % / 73 % at 30,
/// with 2-4 of 34 fragments without a line; moved apart (`MOVED=1`) 63 % / 60 %. Run with
/// `--ignored --nocapture` to measure.
#[test]
#[ignore = "CT solids' found lines: 74 % within 1 mm at 20 degrees, not yet 90 %"]
fn lines_found_on_ct_solids_in_place() {
    let sources: Vec<Source> = match common::humerus_meshes() {
        Some(m) => m.into_iter().map(Source::Mesh).collect(),
        None => vec![Source::Phantom],
    };
    let n: usize = std::env::var("N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(7);
    let rot: f64 = std::env::var("ROT")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20.0);
    let ct = std::env::var("MOVED").is_err();
    let kind = MeshKind::Solid;
    let (mut on, mut found_len, mut cov, mut truth_len, mut none) = (0.0, 0.0, 0.0, 0.0, 0);
    for k in 0..n {
        let spec = SynthSpec {
            source: sources[k % sources.len()].clone(),
            fragments: [2, 3, 4, 5, 6, 7, 8][k % 7],
            kind,
            line_noise: 0.3,
            voxel_size_mm: [0.6, 0.4, 0.8, 1.0][k % 4],
            point_spread_mm: [0.0, 0.3][k % 2],
            drop_fragment: k % 5 == 4,
            seed: 23_000 + k as u64,
            ..SynthSpec::default()
        };
        let Ok(c) = generate(&spec) else { continue };
        let frags: Vec<_> = c.fragments.iter().filter(|f| !f.missing).collect();
        // Meshes and back transforms (to the original frame).
        let mut meshes: Vec<Mesh> = Vec::new();
        let mut backs: Vec<Matrix4<f64>> = Vec::new();
        for (j, f) in frags.iter().enumerate() {
            if ct {
                let m = &f.mesh_original;
                let cen = m
                    .vertices
                    .iter()
                    .fold(Vector3::zeros(), |a, p| a + p.coords)
                    / m.vertices.len() as f64;
                let s = (k * 31 + j * 7) as f64;
                let axis = Unit::new_normalize(Vector3::new(
                    s.sin(),
                    (1.3 * s).cos(),
                    0.5 + (0.7 * s).sin(),
                ));
                let ang = rot * (0.3 + 0.7 * (0.5 + 0.5 * (2.1 * s).sin())) * std::f64::consts::PI
                    / 180.0;
                let shift = Vector3::new((0.9 * s).sin(), (1.7 * s).cos(), (2.3 * s).sin()) * 2.0;
                let mm: Matrix4<f64> = Translation3::from(cen + shift).to_homogeneous()
                    * Rotation3::from_axis_angle(&axis, ang).to_homogeneous()
                    * Translation3::from(-cen).to_homogeneous();
                let verts = m
                    .vertices
                    .iter()
                    .map(|p| Point3::from_homogeneous(mm * p.to_homogeneous()).unwrap())
                    .collect();
                meshes.push(Mesh {
                    vertices: verts,
                    triangles: m.triangles.clone(),
                });
                backs.push(mm.try_inverse().unwrap());
            } else {
                meshes.push(
                    c.case
                        .fragments
                        .iter()
                        .find(|g| g.id == f.id)
                        .unwrap()
                        .mesh
                        .clone(),
                );
                backs.push(f.d.try_inverse().unwrap());
            }
        }
        let refs: Vec<&Mesh> = meshes.iter().collect();
        let nb = Neighbours::of(&refs);
        for (j, f) in frags.iter().enumerate() {
            let (mut o, mut fl, mut cv, mut tl) = (0.0, 0.0, 0.0, 0.0);
            match find_lines_among(
                &meshes[j],
                if std::env::var("NONB").is_ok() {
                    None
                } else {
                    Some((&nb, j))
                },
            ) {
                Err(e) => {
                    none += 1;
                    eprintln!("{} {}: NONE {e}", c.truth.case_id, f.id);
                }
                Ok(found) => {
                    let mut fp = Vec::new();
                    for l in &found.lines {
                        let pts: Vec<Point3<f64>> = l
                            .points
                            .iter()
                            .map(|p| {
                                Point3::from_homogeneous(backs[j] * p.to_homogeneous()).unwrap()
                            })
                            .collect();
                        for (p, w) in dense(&pts, l.closed) {
                            if dist_to_polyline(&p, &f.clean_line, true) <= 1.0 {
                                o += w;
                            }
                            fl += w;
                        }
                        fp.push((pts, l.closed));
                    }
                    for (p, w) in dense(&f.clean_line, true) {
                        if fp.iter().any(|(l, cl)| dist_to_polyline(&p, l, *cl) <= 1.0) {
                            cv += w;
                        }
                        tl += w;
                    }
                    eprintln!(
                        "{} {} {:.1}mm: {} lines prec {:.0}% of {:.0}, cov {:.0}% of {:.0}",
                        c.truth.case_id,
                        f.id,
                        spec.voxel_size_mm,
                        found.lines.len(),
                        100.0 * o / fl.max(1e-9),
                        fl,
                        100.0 * cv / tl.max(1e-9),
                        tl
                    );
                }
            }
            on += o;
            found_len += fl;
            cov += cv;
            truth_len += tl;
        }
    }
    eprintln!(
        "in place: found line within 1 mm of the truth {:.1} % of its length, true line \
         covered {:.1} %, {none} fragments without a line",
        100.0 * on / found_len,
        100.0 * cov / truth_len,
    );
    assert!(on >= 0.9 * found_len && cov >= 0.9 * truth_len && none == 0);
}

/// The neighbours count only where the fragments lie in place: a CT-made case's fragments as
/// generated (each beside its neighbours) are, the same fragments moved apart are not.
#[test]
fn fragments_in_place_are_told_from_fragments_moved_apart() {
    for (fragments, seed) in [(3, 23_101), (5, 23_102)] {
        let spec = SynthSpec {
            source: Source::Phantom,
            fragments,
            kind: MeshKind::Solid,
            voxel_size_mm: 0.8,
            seed,
            ..SynthSpec::default()
        };
        let c = generate(&spec).expect("a solid case");
        let present: Vec<_> = c.fragments.iter().filter(|f| !f.missing).collect();
        let imaged: Vec<&Mesh> = present.iter().map(|f| &f.mesh_original).collect();
        assert!(
            Neighbours::of(&imaged).in_place(),
            "{fragments} fragments as imaged"
        );
        let moved: Vec<&Mesh> = c.case.fragments.iter().map(|f| &f.mesh).collect();
        assert!(
            !Neighbours::of(&moved).in_place(),
            "{fragments} fragments moved apart"
        );
    }
}
