//! Tests of the generator and the scoring (they need crate internals, hence here).

use super::*;
use crate::meshops::{boundary_loops, check_closed, edge_components, signed_volume};
use crate::score::Scorer;
use nalgebra::Unit;
use std::path::PathBuf;
use std::time::Instant;

/// The real humerus meshes (skipped loudly without them, a failure under
/// `BONESET_REQUIRE_SHARED=1`).
fn shared_humerus() -> Option<PathBuf> {
    boneset_testkit::shared_path("data/humerus")
}

fn spec(seed: u64, fragments: usize, kind: MeshKind) -> SynthSpec {
    SynthSpec {
        fragments,
        kind,
        seed,
        ..SynthSpec::default()
    }
}

fn dist_to_polyline(p: &Point3<f64>, line: &[Point3<f64>]) -> f64 {
    let n = line.len();
    (0..n)
        .map(|i| {
            let (a, b) = (line[i], line[(i + 1) % n]);
            let ab = b - a;
            let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-18)).clamp(0.0, 1.0);
            (p - (a + ab * t)).norm()
        })
        .fold(f64::INFINITY, f64::min)
}

fn inverse(d: &Matrix4<f64>) -> Matrix4<f64> {
    d.try_inverse().expect("rigid transforms invert")
}

fn apply(m: &Matrix4<f64>, p: &Point3<f64>) -> Point3<f64> {
    m.transform_point(p)
}

/// Everything a generated case must satisfy.
fn check_case(c: &SynthCase, s: &SynthSpec) {
    assert_eq!(c.fragments.len(), s.fragments);
    let present = c.fragments.iter().filter(|f| !f.missing).count();
    assert_eq!(c.case.fragments.len(), present);
    assert_eq!(present, s.fragments - usize::from(s.drop_fragment));
    assert!(!c.fragments[0].missing, "the shaft is never dropped");
    assert!(check_closed(&c.original).is_closed_and_oriented());
    for f in &c.fragments {
        let m = &f.mesh_original;
        match s.kind {
            MeshKind::Shell | MeshKind::Solid | MeshKind::CtShell => {
                let ch = check_closed(m);
                assert!(
                    ch.is_closed_and_oriented(),
                    "{}: shell not closed: {ch:?}",
                    f.id
                );
                assert!(signed_volume(m) > 0.0, "{}: shell inside out", f.id);
            }
            MeshKind::Open => {
                let loops = boundary_loops(&m.triangles).unwrap();
                assert_eq!(loops.len(), 1, "{}: {} boundary loops", f.id, loops.len());
                assert_eq!(edge_components(&m.triangles).0, 1, "{}", f.id);
            }
        }
        if !s.kind.is_ct() {
            let outer_tris: Vec<[u32; 3]> = m
                .triangles
                .iter()
                .filter(|t| t.iter().all(|&i| (i as usize) < f.outer_points.len()))
                .copied()
                .collect();
            assert_eq!(boundary_loops(&outer_tris).unwrap().len(), 1, "{}", f.id);
        }
        assert!(c.truth.fragments[&f.id].area_obb_mm2 > fracture::MIN_OBB_AREA);
        assert!(f.clean_line.len() >= 20);
    }
    if s.bone_loss == 0.0 && !s.kind.is_ct() {
        // Neighbours' lines coincide: every clean line point lies on another fragment's line.
        for (i, f) in c.fragments.iter().enumerate() {
            for p in &f.clean_line {
                let d = c
                    .fragments
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, g)| dist_to_polyline(p, &g.clean_line))
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    d < 0.2,
                    "{}: line point {p:?} is {d:.3} mm from any neighbour's line",
                    f.id
                );
            }
        }
        // The outer pieces tile the unbroken surface.
        let total: f64 = c
            .fragments
            .iter()
            .map(|f| {
                let n = f.outer_points.len() as u32;
                Mesh {
                    vertices: f.mesh_original.vertices.clone(),
                    triangles: f
                        .mesh_original
                        .triangles
                        .iter()
                        .filter(|t| t.iter().all(|&i| i < n))
                        .copied()
                        .collect(),
                }
                .area()
            })
            .sum();
        let orig = c.original.area();
        assert!(
            (total - orig).abs() < 1e-6 * orig,
            "pieces {total} vs original {orig}"
        );
        let scorer = Scorer::from_synth(c);
        for f in &c.fragments {
            for p in f.outer_points.iter().step_by(7) {
                assert!(scorer.distance_to_original(p) < 1e-9);
            }
        }
    }
    if s.kind == MeshKind::Shell {
        // The inner cortex lies about one thickness inside the outer surface.
        let t = c.truth.synth.as_ref().unwrap().cortical_thickness_mm;
        let scorer = Scorer::from_synth(c);
        let (mut bad, mut all) = (0usize, 0usize);
        for f in &c.fragments {
            let n = f.outer_points.len();
            for p in f.mesh_original.vertices[n..2 * n].iter().step_by(3) {
                let d = scorer.distance_to_original(p);
                all += 1;
                if !(0.6 * t..=1.15 * t).contains(&d) {
                    bad += 1;
                }
            }
        }
        eprintln!("inner cortex: {bad} of {all} sampled vertices off the offset (t = {t:.2} mm)");
        assert!(
            (bad as f64) < 0.01 * all as f64,
            "{bad} of {all} inner vertices misplaced"
        );
    }
    // D as documented: inv(D) takes the case back onto the original.
    let tol = 6.0 * s.mesh_noise + 1e-4;
    let ltol = 6.0 * s.line_noise + 1e-3;
    for cf in &c.case.fragments {
        let f = c.fragments.iter().find(|f| f.id == cf.id).unwrap();
        let back = inverse(&c.truth.fragments[&f.id].d);
        assert_eq!(cf.mesh.vertices.len(), f.mesh_original.vertices.len());
        assert_eq!(cf.mesh.triangles, f.mesh_original.triangles);
        for (p, q) in cf.mesh.vertices.iter().zip(&f.mesh_original.vertices) {
            let e = (apply(&back, p) - q).norm();
            assert!(e < tol, "{}: vertex off by {e}", f.id);
        }
        let default = s.annotation.is_default();
        if default {
            assert_eq!(cf.fracture_lines.len(), 1);
        }
        let truth = c.truth.fragments[&f.id].annotation.as_ref().unwrap();
        assert_eq!(truth.lines.len(), cf.fracture_lines.len());
        for (line, lt) in cf.fracture_lines.iter().zip(&truth.lines) {
            assert_eq!(line.closed, lt.closed);
            assert_eq!(line.points.len(), lt.points);
            assert!(!default || line.closed);
            let mut len = 0.0;
            let segs = line.points.len() - usize::from(!line.closed);
            for k in 0..line.points.len() {
                if k < segs {
                    len += (line.points[(k + 1) % line.points.len()] - line.points[k]).norm();
                }
                let p = apply(&back, &line.points[k]);
                let e = dist_to_polyline(&p, &f.clean_line);
                assert!(e < ltol, "{}: line point {e:.3} mm off", f.id);
            }
            if default {
                let mean_spacing = len / line.points.len() as f64;
                assert!((0.9..2.5).contains(&mean_spacing), "spacing {mean_spacing}");
            }
        }
    }
}

#[test]
fn phantom_is_watertight_oriented_and_humerus_sized() {
    for seed in 0..3 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let p = phantom::phantom(&PhantomParams::random(&mut rng));
        let ch = check_closed(&p.mesh);
        assert!(ch.is_closed_and_oriented(), "seed {seed}: {ch:?}");
        assert_eq!(edge_components(&p.mesh.triangles).0, 1);
        let vol = signed_volume(&p.mesh);
        assert!(vol > 0.0, "seed {seed}: volume {vol}");
        let e = meshops::mean_edge_length(&p.mesh);
        assert!((0.6..1.3).contains(&e), "mean edge {e}");
        let (lo, hi) = p.mesh.vertices.iter().fold(
            (
                Vector3::repeat(f64::INFINITY),
                Vector3::repeat(f64::NEG_INFINITY),
            ),
            |(lo, hi), v| (lo.inf(&v.coords), hi.sup(&v.coords)),
        );
        let ext = hi - lo;
        assert!(
            (40.0..65.0).contains(&ext.x) && (35.0..65.0).contains(&ext.y),
            "{ext:?}"
        );
        assert!((115.0..165.0).contains(&ext.z), "{ext:?}");
    }
}

#[test]
fn frame_detection_recovers_the_phantom_anatomy() {
    for right in [true, false] {
        let params = PhantomParams {
            right,
            ..PhantomParams::default()
        };
        let p = phantom::phantom(&params);
        let bone = prepare_mesh(&p.mesh, 1.5).unwrap();
        let a = &bone.anatomy;
        let truth_c = bone.input_to_frame * p.anatomy.head_centre;
        assert!(
            (a.head_radius - params.head_radius).abs() < 1.5,
            "radius {}",
            a.head_radius
        );
        eprintln!(
            "right {right}: radius {:.2} vs {:.2}, centre {:?} vs {:?}, rim {:.1} vs {:.1}",
            a.head_radius,
            params.head_radius,
            a.head_centre,
            truth_c,
            a.rim_offset,
            p.anatomy.rim_offset
        );
        assert!((a.head_centre - truth_c).norm() < 2.0);
        let axis_err = (bone.input_to_frame.rotation * p.anatomy.head_axis)
            .angle(&a.head_axis)
            .to_degrees();
        assert!(axis_err < 12.0, "head axis off by {axis_err}°");
        let nsa = a.head_axis.angle(&-Vector3::z()).to_degrees();
        assert!((125.0..145.0).contains(&nsa), "neck-shaft angle {nsa}");
        let rim = a.rim_offset - p.anatomy.rim_offset;
        assert!(rim.abs() < 4.0, "articular margin off by {rim} mm");
        // The found frame's x is lateral without retroversion, so compare groove angles
        // through the phantom's own frame.
        let x_in = bone.input_to_frame.inverse().rotation * Vector3::x();
        let offset = x_in.y.atan2(x_in.x);
        let g = a.groove_angle + offset;
        let diff = (g - p.anatomy.groove_angle).sin().asin().to_degrees().abs();
        eprintln!(
            "groove {:.1} vs {:.1}",
            g.to_degrees(),
            p.anatomy.groove_angle.to_degrees()
        );
        assert!(diff < 15.0, "right {right}: groove off by {diff}°");
        assert_eq!(a.gt_direction, p.anatomy.gt_direction);
    }
}

#[test]
fn phantom_cases_of_every_size_and_kind_are_valid() {
    for fragments in 2..=5 {
        for kind in [MeshKind::Shell, MeshKind::Open] {
            let s = spec(fragments as u64 * 10 + 1, fragments, kind);
            let c = generate(&s).unwrap_or_else(|e| panic!("{fragments} {kind:?}: {e}"));
            check_case(&c, &s);
        }
    }
}

#[test]
fn noise_free_case_lands_exactly_on_the_original() {
    let s = SynthSpec {
        line_noise: 0.0,
        mesh_noise: 0.0,
        kind: MeshKind::Open,
        seed: 7,
        ..SynthSpec::default()
    };
    let c = generate(&s).unwrap();
    check_case(&c, &s);
    let scorer = Scorer::from_synth(&c);
    for cf in &c.case.fragments {
        let back = inverse(&c.truth.fragments[&cf.id].d);
        for p in &cf.mesh.vertices {
            assert!(scorer.distance_to_original(&apply(&back, p)) < 1e-4);
        }
    }
}

#[test]
fn bone_loss_and_dropped_fragment() {
    for kind in [MeshKind::Shell, MeshKind::Open] {
        let s = SynthSpec {
            bone_loss: 1.0,
            drop_fragment: true,
            kind,
            seed: 3,
            ..SynthSpec::default()
        };
        let c = generate(&s).unwrap();
        check_case(&c, &s);
        let dropped: Vec<&SynthFragment> = c.fragments.iter().filter(|f| f.missing).collect();
        assert_eq!(dropped.len(), 1);
        assert!(c.truth.fragments[&dropped[0].id].missing);
        // Neighbours no longer touch: line points keep about 2 mm apart.
        let (a, b) = (&c.fragments[0], &c.fragments[1]);
        let gap = a
            .clean_line
            .iter()
            .map(|p| dist_to_polyline(p, &b.clean_line))
            .fold(f64::INFINITY, f64::min);
        assert!(gap > 1.0, "shaft and head lines {gap} mm apart");
    }
}

#[test]
fn same_seed_same_case_other_seed_other_case() {
    let a = generate(&spec(42, 4, MeshKind::Shell)).unwrap();
    let b = generate(&spec(42, 4, MeshKind::Shell)).unwrap();
    assert_eq!(a.case, b.case);
    assert_eq!(a.truth, b.truth);
    assert_eq!(a.original, b.original);
    let c = generate(&spec(43, 4, MeshKind::Shell)).unwrap();
    assert_ne!(a.case, c.case);
    // Files too, byte for byte.
    let base = std::env::temp_dir().join(format!("boneset-synth-det-{}", std::process::id()));
    let (da, db) = (base.join("a"), base.join("b"));
    a.write(&da).unwrap();
    b.write(&db).unwrap();
    let mut rels = vec![
        "truth.json".to_string(),
        "original.ply".into(),
        "case/case.json".into(),
    ];
    rels.extend(a.fragments.iter().map(|f| format!("case/{}", f.mesh_file)));
    for rel in &rels {
        let (x, y) = (std::fs::read(da.join(rel)), std::fs::read(db.join(rel)));
        assert!(x.is_ok(), "{rel} missing");
        assert_eq!(x.unwrap(), y.unwrap(), "{rel} differs");
    }
    assert_eq!(std::fs::read_dir(da.join("case")).unwrap().count(), 5);
    std::fs::remove_dir_all(&base).ok();
}

#[test]
fn written_case_matches_the_examples_layout_and_reads_back() {
    let c = generate(&spec(5, 3, MeshKind::Open)).unwrap();
    let dir = std::env::temp_dir().join(format!("boneset-synth-write-{}", std::process::id()));
    c.write(&dir).unwrap();
    let t = read_truth(&dir.join("truth.json")).unwrap();
    assert_eq!(t, c.truth);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("truth.json")).unwrap()).unwrap();
    assert_eq!(v["format"], "boneset-truth/1");
    assert_eq!(v["case_dir"], "case");
    assert_eq!(v["original"], "original.ply");
    assert_eq!(v["reference"], "shaft");
    let d = &v["fragments"]["head"]["D"];
    assert_eq!(d.as_array().unwrap().len(), 4);
    assert_eq!(d[3], serde_json::json!([0.0, 0.0, 0.0, 1.0]));
    assert_eq!(v["fragments"]["gt"]["role"], "other");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("case/case.json")).unwrap())
            .unwrap();
    assert_eq!(m["format"], "boneset-case/1");
    assert_eq!(m["units"], "mm");
    let frs = m["fragments"].as_array().unwrap();
    assert_eq!(frs.len(), 3);
    for f in frs {
        assert!(dir.join("case").join(f["mesh"].as_str().unwrap()).is_file());
        assert_eq!(f["fracture_lines"][0]["closed"], true);
    }
    let exts: std::collections::BTreeSet<&str> = frs
        .iter()
        .map(|f| f["mesh"].as_str().unwrap().rsplit('.').next().unwrap())
        .collect();
    assert_eq!(exts.len(), 3, "STL, PLY and OBJ mixed");
    // The written case reads back exactly.
    let loaded =
        boneset_io::load_case_dir(&dir.join("case"), &boneset_io::Limits::default()).unwrap();
    assert_eq!(loaded.case, c.case);
    let orig =
        boneset_io::read_mesh_file(&dir.join("original.ply"), &boneset_io::Limits::default())
            .unwrap();
    assert_eq!(orig.triangles, c.original.triangles);
    // Scoring from the files alone agrees with the in-memory scorer on the true answer.
    let s = Scorer::from_original_faces(&t, &c.original).unwrap();
    let r = s.score(&s.true_transforms()).unwrap();
    assert!(r.clinically_acceptable);
    let s = Scorer::from_dir(&dir).unwrap();
    let r = s.score(&s.true_transforms()).unwrap();
    assert!(r.clinically_acceptable && r.fragments.len() == 3);
    assert!(
        r.fragments.iter().all(|f| f.distance_mean_mm < 1e-4),
        "{r:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn scoring_is_zero_for_the_truth_and_right_for_known_errors() {
    let c = generate(&spec(11, 4, MeshKind::Shell)).unwrap();
    let scorer = Scorer::from_synth(&c);
    let truth_t = scorer.true_transforms();
    let r = scorer.score(&truth_t).unwrap();
    assert!(r.clinically_acceptable);
    assert!(r.missing.is_empty() && r.unplaced.is_empty());
    assert_eq!(r.fragments.len(), 4);
    for f in &r.fragments {
        assert!(f.rotation_deg < 1e-6, "{f:?}");
        assert!(f.displacement_mm < 1e-9, "{f:?}");
        assert!(f.distance_mean_mm < 1e-6, "{f:?}");
    }
    // Pose invariance of the convention: any common motion of all transforms changes nothing.
    let g = Isometry3::from_parts(
        Translation3::new(30.0, -20.0, 5.0),
        UnitQuaternion::from_euler_angles(0.3, -1.0, 2.0),
    )
    .to_homogeneous();
    let moved: BTreeMap<String, [[f64; 4]; 4]> = truth_t
        .iter()
        .map(|(k, v)| (k.clone(), matrix_rows(&(g * matrix_from_rows(v)))))
        .collect();
    assert!(scorer
        .score(&moved)
        .unwrap()
        .fragments
        .iter()
        .all(|f| f.displacement_mm < 1e-6));

    // The head rotated by 10° about an axis through its centroid: E_head = P.
    let head = c.fragments.iter().find(|f| f.id == "head").unwrap();
    let n = head.outer_points.len() as f64;
    let centre = Point3::from(
        head.outer_points
            .iter()
            .fold(Vector3::zeros(), |s, p| s + p.coords)
            / n,
    );
    let axis = Unit::new_normalize(Vector3::new(0.3, -0.5, 0.8));
    let rot = UnitQuaternion::from_axis_angle(&axis, 10f64.to_radians());
    let p = Isometry3::from_parts(Translation3::from(centre.coords - rot * centre.coords), rot)
        .to_homogeneous();
    let ds = c.truth.fragments["shaft"].d;
    let dh = c.truth.fragments["head"].d;
    let mut t = truth_t.clone();
    t.insert("head".into(), matrix_rows(&(ds * p * inverse(&dh))));
    let r = scorer.score(&t).unwrap();
    let h = r.fragments.iter().find(|f| f.id == "head").unwrap();
    assert!((h.rotation_deg - 10.0).abs() < 1e-6, "{h:?}");
    let expected: f64 = head
        .outer_points
        .iter()
        .map(|q| {
            let v = q - centre;
            let radial = v - axis.into_inner() * v.dot(&axis);
            2.0 * (5f64.to_radians()).sin() * radial.norm()
        })
        .sum::<f64>()
        / n;
    assert!(
        (h.displacement_mm - expected).abs() < 1e-6,
        "{} vs {expected}",
        h.displacement_mm
    );
    assert!(h.distance_mean_mm > 0.0 && h.distance_mean_mm <= h.displacement_mm + 1e-9);
    assert!(
        !h.acceptable && !r.clinically_acceptable,
        "10° is not below 10°"
    );
    assert!(r
        .fragments
        .iter()
        .filter(|f| f.id != "head")
        .all(|f| f.acceptable));

    // A 3 mm shift of the greater tuberosity is acceptable, 6 mm is not.
    let dg = c.truth.fragments["gt"].d;
    for (shift, ok) in [(3.0, true), (6.0, false)] {
        let p = Translation3::new(shift, 0.0, 0.0).to_homogeneous();
        let mut t = truth_t.clone();
        t.insert("gt".into(), matrix_rows(&(ds * p * inverse(&dg))));
        let r = scorer.score(&t).unwrap();
        let f = r.fragments.iter().find(|f| f.id == "gt").unwrap();
        assert!((f.displacement_mm - shift).abs() < 1e-9);
        assert!(f.rotation_deg < 1e-6);
        assert!(f.distance_mean_mm <= shift + 1e-9);
        assert_eq!(f.acceptable, ok);
        assert_eq!(r.clinically_acceptable, ok);
    }
    // A fragment without a transform is unplaced, a missing reference an error.
    let mut t = truth_t.clone();
    t.remove("lt");
    let r = scorer.score(&t).unwrap();
    assert_eq!(r.unplaced, vec!["lt".to_string()]);
    assert!(!r.clinically_acceptable);
    t.remove("shaft");
    assert!(scorer.score(&t).is_err());
}

#[test]
fn generating_a_phantom_case_reports_its_time() {
    let start = Instant::now();
    let p = phantom::phantom(&PhantomParams::default());
    eprintln!(
        "phantom alone: {:.0} ms",
        start.elapsed().as_secs_f64() * 1e3
    );
    drop(p);
    let start = Instant::now();
    let c = generate(&spec(99, 5, MeshKind::Shell)).unwrap();
    let ms = start.elapsed().as_secs_f64() * 1e3;
    eprintln!(
        "phantom case, 5 shells: {ms:.0} ms, {} attempts",
        c.truth.synth.as_ref().unwrap().attempts
    );
    for f in &c.fragments {
        let len: f64 = (0..f.clean_line.len())
            .map(|k| (f.clean_line[(k + 1) % f.clean_line.len()] - f.clean_line[k]).norm())
            .sum();
        eprintln!(
            "  {:5} {:6} triangles, OBB area {:6.0} mm², line {:5.1} mm",
            f.id,
            f.mesh_original.triangles.len(),
            c.truth.fragments[&f.id].area_obb_mm2,
            len
        );
    }
    // Its time is reported, not bounded (a duration bound fails on a busy machine).
    check_case(&c, &spec(99, 5, MeshKind::Shell));
}

fn shared_case(file: &str, kind: MeshKind, fragments: usize, seed: u64) {
    let Some(dir) = shared_humerus() else { return };
    let mesh = boneset_io::read_mesh_file(&dir.join(file), &boneset_io::Limits::default()).unwrap();
    let start = Instant::now();
    let bone = prepare_mesh(&mesh, 1.5).unwrap();
    let prep = start.elapsed().as_secs_f64() * 1e3;
    let a = &bone.anatomy;
    let nsa = a.head_axis.angle(&-Vector3::z()).to_degrees();
    eprintln!(
        "{file}: head radius {:.1} mm, neck-shaft angle {nsa:.0}°, groove {:.0}°, {} triangles, prepared in {prep:.0} ms",
        a.head_radius,
        a.groove_angle.to_degrees(),
        bone.mesh.triangles.len()
    );
    assert!((18.0..30.0).contains(&a.head_radius));
    assert!((115.0..155.0).contains(&nsa), "neck-shaft angle {nsa}");
    assert!(check_closed(&bone.mesh).is_closed_and_oriented());
    assert!(meshops::mean_edge_length(&bone.mesh) < 1.5);
    let s = SynthSpec {
        source: Source::Bone(Box::new(bone)),
        fragments,
        kind,
        seed,
        attribution: Some("CC BY 4.0, doi:10.5281/zenodo.4536684".into()),
        ..SynthSpec::default()
    };
    let start = Instant::now();
    let c = generate(&s).unwrap_or_else(|e| panic!("{file}: {e}"));
    eprintln!(
        "  {kind:?} x{fragments}: {:.0} ms, {} attempts",
        start.elapsed().as_secs_f64() * 1e3,
        c.truth.synth.as_ref().unwrap().attempts
    );
    for f in &c.fragments {
        eprintln!(
            "    {:5} {:6} triangles, OBB {:6.0} mm², {} line points",
            f.id,
            f.mesh_original.triangles.len(),
            c.truth.fragments[&f.id].area_obb_mm2,
            c.case
                .fragments
                .iter()
                .find(|g| g.id == f.id)
                .map_or(0, |g| g.fracture_lines[0].points.len())
        );
    }
    check_case(&c, &s);
}

#[test]
fn case_from_the_whole_male_humerus() {
    shared_case("O35_M_humerus_right.stl", MeshKind::Shell, 4, 1);
    shared_case("O35_M_humerus_right.stl", MeshKind::Open, 5, 2);
}

#[test]
fn case_from_the_proximal_female_humerus() {
    shared_case("U35_F_proximal_humerus.stl", MeshKind::Open, 4, 3);
    shared_case("U35_F_proximal_humerus.stl", MeshKind::Shell, 3, 4);
}

/// Writes a shaded orthographic view of a mesh as an uncompressed PNG (for looking at it).
#[allow(dead_code)]
fn render_png(meshes: &[(&Mesh, [f64; 3])], view: nalgebra::Rotation3<f64>, path: &Path) {
    let (w, h) = (600usize, 800usize);
    let mut z = vec![f64::NEG_INFINITY; w * h];
    let mut img = vec![[255u8; 3]; w * h];
    let all: Vec<Point3<f64>> = meshes
        .iter()
        .flat_map(|(m, _)| m.vertices.iter().map(|p| view * p))
        .collect();
    let lo = all
        .iter()
        .fold(Vector3::repeat(f64::INFINITY), |a, p| a.inf(&p.coords));
    let hi = all
        .iter()
        .fold(Vector3::repeat(f64::NEG_INFINITY), |a, p| a.sup(&p.coords));
    let s = ((w as f64 - 20.0) / (hi.x - lo.x)).min((h as f64 - 20.0) / (hi.y - lo.y));
    let light = Vector3::new(0.3, 0.4, 1.0).normalize();
    for (m, col) in meshes {
        for t in &m.triangles {
            let [a, b, c] = t.map(|i| view * m.vertices[i as usize]);
            let n = (b - a).cross(&(c - a));
            if n.norm() == 0.0 {
                continue;
            }
            let n = n.normalize();
            let shade = if n.z > 0.0 {
                0.25 + 0.75 * n.dot(&light).max(0.0)
            } else {
                0.15
            };
            let px = |p: &Point3<f64>| ((p.x - lo.x) * s + 10.0, (hi.y - p.y) * s + 10.0, p.z);
            let (pa, pb, pc) = (px(&a), px(&b), px(&c));
            let minx = pa.0.min(pb.0).min(pc.0).floor().max(0.0) as usize;
            let maxx = (pa.0.max(pb.0).max(pc.0).ceil() as usize).min(w - 1);
            let miny = pa.1.min(pb.1).min(pc.1).floor().max(0.0) as usize;
            let maxy = (pa.1.max(pb.1).max(pc.1).ceil() as usize).min(h - 1);
            let area = (pb.0 - pa.0) * (pc.1 - pa.1) - (pb.1 - pa.1) * (pc.0 - pa.0);
            if area.abs() < 1e-12 {
                continue;
            }
            for y in miny..=maxy {
                for x in minx..=maxx {
                    let (fx, fy) = (x as f64 + 0.5, y as f64 + 0.5);
                    let w0 = ((pb.0 - fx) * (pc.1 - fy) - (pb.1 - fy) * (pc.0 - fx)) / area;
                    let w1 = ((pc.0 - fx) * (pa.1 - fy) - (pc.1 - fy) * (pa.0 - fx)) / area;
                    let w2 = 1.0 - w0 - w1;
                    if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                        continue;
                    }
                    let depth = w0 * pa.2 + w1 * pb.2 + w2 * pc.2;
                    if depth > z[y * w + x] {
                        z[y * w + x] = depth;
                        img[y * w + x] = col.map(|c| (c * shade * 255.0) as u8);
                    }
                }
            }
        }
    }
    // PNG with stored (uncompressed) deflate blocks.
    fn crc32(data: &[u8]) -> u32 {
        let mut c = 0xffff_ffffu32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xedb8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
    let mut raw = Vec::new();
    for y in 0..h {
        raw.push(0u8);
        for x in 0..w {
            raw.extend_from_slice(&img[y * w + x]);
        }
    }
    let mut z = vec![0x78u8, 0x01];
    for (i, chunk) in raw.chunks(65535).enumerate() {
        let last = (i + 1) * 65535 >= raw.len();
        z.push(u8::from(last));
        z.extend_from_slice(&(chunk.len() as u16).to_le_bytes());
        z.extend_from_slice(&(!(chunk.len() as u16)).to_le_bytes());
        z.extend_from_slice(chunk);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &x in &raw {
        a = (a + x as u32) % 65521;
        b = (b + a) % 65521;
    }
    z.extend_from_slice(&((b << 16) | a).to_be_bytes());
    let mut png = vec![0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
    let mut chunk = |kind: &[u8], data: &[u8]| {
        png.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut c = kind.to_vec();
        c.extend_from_slice(data);
        png.extend_from_slice(&c);
        png.extend_from_slice(&crc32(&c).to_be_bytes());
    };
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&(w as u32).to_be_bytes());
    ihdr.extend_from_slice(&(h as u32).to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(b"IHDR", &ihdr);
    chunk(b"IDAT", &z);
    chunk(b"IEND", &[]);
    std::fs::write(path, png).unwrap();
}

#[test]
#[ignore = "writes pictures to /tmp for a person to look at"]
fn pictures() {
    let p = phantom::phantom(&PhantomParams::default());
    eprintln!(
        "phantom: {} vertices, {} triangles, area {:.0} mm², check {:?}",
        p.mesh.vertices.len(),
        p.mesh.triangles.len(),
        p.mesh.area(),
        check_closed(&p.mesh)
    );
    let front = nalgebra::Rotation3::from_euler_angles(-std::f64::consts::FRAC_PI_2, 0.0, 0.0);
    render_png(
        &[(&p.mesh, [0.9, 0.85, 0.7])],
        front,
        Path::new("/tmp/phantom_front.png"),
    );
    let side =
        front * nalgebra::Rotation3::from_euler_angles(0.0, 0.0, -std::f64::consts::FRAC_PI_2);
    render_png(
        &[(&p.mesh, [0.9, 0.85, 0.7])],
        side,
        Path::new("/tmp/phantom_side.png"),
    );
    let top = nalgebra::Rotation3::identity();
    render_png(
        &[(&p.mesh, [0.9, 0.85, 0.7])],
        top,
        Path::new("/tmp/phantom_top.png"),
    );
    // Slice profile: outer radius by angle at the tuberosity level.
    let mut prof = [0.0f64; 36];
    for v in &p.mesh.vertices {
        if v.z > -22.0 && v.z < -6.0 {
            let b = ((v.y.atan2(v.x).to_degrees() + 180.0) / 10.0) as usize % 36;
            prof[b] = prof[b].max((v.x * v.x + v.y * v.y).sqrt());
        }
    }
    eprintln!("{:?}", prof.map(|x| x.round()));
    let colours = [
        [0.85, 0.85, 0.8],
        [0.9, 0.5, 0.4],
        [0.4, 0.7, 0.9],
        [0.5, 0.85, 0.5],
        [0.9, 0.8, 0.3],
    ];
    let mut sources = vec![("phantom".to_string(), Source::Phantom)];
    if let Some(dir) = shared_humerus() {
        for f in ["O35_M_humerus_right.stl", "U35_F_proximal_humerus.stl"] {
            let m =
                boneset_io::read_mesh_file(&dir.join(f), &boneset_io::Limits::default()).unwrap();
            sources.push((f[..3].to_string(), Source::Mesh(m)));
        }
    }
    if let Some(dir) = shared_humerus() {
        for f in ["O35_M_humerus_right.stl", "U35_F_proximal_humerus.stl"] {
            let m =
                boneset_io::read_mesh_file(&dir.join(f), &boneset_io::Limits::default()).unwrap();
            let bone = prepare_mesh(&m, 1.5).unwrap();
            let a = &bone.anatomy;
            let (mut cap, mut rest) = (Mesh::default(), Mesh::default());
            cap.vertices = bone.mesh.vertices.clone();
            rest.vertices = bone.mesh.vertices.clone();
            for t in &bone.mesh.triangles {
                let [p, q, r] = t.map(|i| bone.mesh.vertices[i as usize]);
                let c = Point3::from((p.coords + q.coords + r.coords) / 3.0);
                let n = (q - p).cross(&(r - p)).normalize();
                let d = c - a.head_centre;
                if (d.norm() - a.head_radius).abs() < 1.0 && n.dot(&d) > 0.9 * d.norm() {
                    cap.triangles.push(*t);
                } else {
                    rest.triangles.push(*t);
                }
            }
            let parts = [(&cap, [0.9, 0.4, 0.3]), (&rest, [0.85, 0.85, 0.8])];
            render_png(
                &parts,
                front,
                Path::new(&format!("/tmp/cap_{}_front.png", &f[..3])),
            );
            render_png(
                &parts,
                side,
                Path::new(&format!("/tmp/cap_{}_side.png", &f[..3])),
            );
            eprintln!("{f}: head axis {:?}, rim {:.1}", a.head_axis, a.rim_offset);
        }
    }
    for (name, source) in sources {
        let c = generate(&SynthSpec {
            source,
            fragments: 5,
            seed: 1,
            ..SynthSpec::default()
        })
        .unwrap();
        let outers: Vec<Mesh> = c
            .fragments
            .iter()
            .map(|f| {
                let n = f.outer_points.len() as u32;
                Mesh {
                    vertices: f.mesh_original.vertices.clone(),
                    triangles: f
                        .mesh_original
                        .triangles
                        .iter()
                        .filter(|t| t.iter().all(|&i| i < n))
                        .copied()
                        .collect(),
                }
            })
            .collect();
        let parts: Vec<(&Mesh, [f64; 3])> = outers.iter().zip(colours).collect();
        let sl = &c.fragments[0].clean_line;
        let (zl, zh) = sl.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| {
            (a.0.min(p.z), a.1.max(p.z))
        });
        eprintln!(
            "{name}: shaft line z from {zl:.1} to {zh:.1}, {} points",
            sl.len()
        );
        for (view, r) in [
            ("front", front),
            ("side", side),
            (
                "back",
                front * nalgebra::Rotation3::from_euler_angles(0.0, 0.0, std::f64::consts::PI),
            ),
        ] {
            render_png(
                &parts,
                r,
                Path::new(&format!("/tmp/case_{name}_{view}.png")),
            );
        }
    }
}

#[test]
#[ignore = "many cases: run by hand to check robustness"]
fn many_seeds() {
    let mut bones = vec![("phantom".to_string(), None)];
    if let Some(dir) = shared_humerus() {
        for f in ["O35_M_humerus_right.stl", "U35_F_proximal_humerus.stl"] {
            let m =
                boneset_io::read_mesh_file(&dir.join(f), &boneset_io::Limits::default()).unwrap();
            bones.push((f[..3].to_string(), Some(prepare_mesh(&m, 1.5).unwrap())));
        }
    }
    for (name, bone) in &bones {
        let start = Instant::now();
        let (mut max_att, mut total_att, mut count) = (0, 0, 0);
        for seed in 0..40u64 {
            let s = SynthSpec {
                source: bone
                    .clone()
                    .map_or(Source::Phantom, |b| Source::Bone(Box::new(b))),
                fragments: 2 + (seed as usize % 4),
                kind: if seed % 2 == 0 {
                    MeshKind::Shell
                } else {
                    MeshKind::Open
                },
                bone_loss: if seed % 5 == 0 { 1.0 } else { 0.0 },
                drop_fragment: seed % 7 == 0,
                seed: 1000 + seed,
                ..SynthSpec::default()
            };
            let c = generate(&s).unwrap_or_else(|e| panic!("{name} seed {seed}: {e}"));
            check_case(&c, &s);
            let a = c.truth.synth.as_ref().unwrap().attempts;
            max_att = max_att.max(a);
            total_att += a;
            count += 1;
        }
        eprintln!(
            "{name}: {count} cases in {:.1} s, attempts mean {:.2} max {max_att}",
            start.elapsed().as_secs_f64(),
            total_att as f64 / count as f64
        );
    }
}

#[test]
#[ignore = "writes a sample case to /tmp/boneset-synth-sample for a person to look at"]
fn sample_case() {
    let c = generate(&spec(1, 4, MeshKind::Shell)).unwrap();
    c.write(Path::new("/tmp/boneset-synth-sample")).unwrap();
}

fn shared_bone(file: &str) -> Option<Bone> {
    let dir = shared_humerus()?;
    let mesh = boneset_io::read_mesh_file(&dir.join(file), &boneset_io::Limits::default()).unwrap();
    Some(prepare_mesh(&mesh, 1.5).unwrap())
}

/// Arc-length position of `p` on a closed polyline (its nearest segment).
fn arc_position(p: &Point3<f64>, line: &[Point3<f64>]) -> f64 {
    let n = line.len();
    let (mut best, mut at, mut s) = (f64::INFINITY, 0.0, 0.0);
    for i in 0..n {
        let (a, b) = (line[i], line[(i + 1) % n]);
        let ab = b - a;
        let len = ab.norm();
        let t = ((p - a).dot(&ab) / (len * len).max(1e-18)).clamp(0.0, 1.0);
        let d = (p - (a + ab * t)).norm();
        if d < best {
            best = d;
            at = s + t * len;
        }
        s += len;
    }
    at
}

/// The case read back through boneset-io after writing equals the generated one.
fn reads_back(c: &SynthCase, tag: &str) {
    let dir = std::env::temp_dir().join(format!("boneset-synth-{tag}-{}", std::process::id()));
    c.write(&dir).unwrap();
    let loaded =
        boneset_io::load_case_dir(&dir.join("case"), &boneset_io::Limits::default()).unwrap();
    assert_eq!(loaded.case, c.case, "{tag}: the written case reads back");
    assert_eq!(read_truth(&dir.join("truth.json")).unwrap(), c.truth);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_lost_fragment_is_absent_from_the_case_and_marked_in_the_truth() {
    for (seed, n) in [(21u64, 3usize), (22, 5)] {
        let s = SynthSpec {
            drop_fragment: true,
            fragments: n,
            seed,
            ..SynthSpec::default()
        };
        let c = generate(&s).unwrap();
        check_case(&c, &s);
        let info = c.truth.synth.as_ref().unwrap();
        let lost = info.dropped.clone().expect("the dropped fragment is named");
        assert_ne!(lost, "shaft");
        assert!(c.truth.fragments[&lost].missing);
        assert!(c.case.fragments.iter().all(|f| f.id != lost));
        assert_eq!(c.case.fragments.len(), n - 1);
        assert_eq!(c.truth.fragments.len(), n);
        reads_back(&c, "lost");
        let v = c.truth.to_json();
        assert_eq!(v["synth"]["dropped"], lost.as_str());
        assert_eq!(v["fragments"][&lost]["missing"], true);
    }
}

#[test]
fn annotation_gaps_leave_the_asked_stretch_unclicked_on_the_asked_fragments() {
    let s = SynthSpec {
        fragments: 4,
        seed: 31,
        line_noise: 0.0,
        annotation: AnnotationSpec {
            gap_fragments: 0.5,
            gap_fraction: 0.25,
            ..AnnotationSpec::default()
        },
        ..SynthSpec::default()
    };
    let c = generate(&s).unwrap();
    let mut gapped = 0;
    for cf in &c.case.fragments {
        let f = c.fragments.iter().find(|f| f.id == cf.id).unwrap();
        let a = c.truth.fragments[&cf.id].annotation.clone().unwrap();
        let loop_mm = polyline_length(&f.clean_line, true);
        assert!((a.loop_mm - loop_mm).abs() < 1e-6);
        if a.gap_mm == 0.0 {
            // Ungapped fragments keep one closed loop.
            assert_eq!(cf.fracture_lines.len(), 1);
            assert!(cf.fracture_lines[0].closed);
            continue;
        }
        gapped += 1;
        assert!((a.gap_mm - 0.25 * loop_mm).abs() < 1e-6, "{a:?}");
        assert!((a.annotated_mm() - 0.75 * loop_mm).abs() < 1e-6, "{a:?}");
        assert_eq!(cf.fracture_lines.len(), 1);
        let line = &cf.fracture_lines[0];
        assert!(!line.closed, "a gapped line is open");
        // No click falls in the gap: positions along the loop lie in the annotated stretch.
        let back = inverse(&c.truth.fragments[&cf.id].d);
        let start = a.lines[0].start_mm;
        let pts: Vec<f64> = line
            .points
            .iter()
            .map(|p| (arc_position(&apply(&back, p), &f.clean_line) - start).rem_euclid(loop_mm))
            .collect();
        for &x in &pts {
            assert!(
                x <= a.lines[0].length_mm + 0.01 || x >= loop_mm - 0.01,
                "{}: click at {x:.2} mm of {loop_mm:.1}, in the gap after {:.1}",
                cf.id,
                a.lines[0].length_mm
            );
        }
        // The ends are where the stretch ends: first and last click 0.75 of the loop apart.
        let ends = (arc_position(&apply(&back, line.points.last().unwrap()), &f.clean_line)
            - arc_position(&apply(&back, &line.points[0]), &f.clean_line))
        .rem_euclid(loop_mm);
        assert!(
            (ends - 0.75 * loop_mm).abs() < 0.05,
            "ends {ends} of {loop_mm}"
        );
    }
    assert_eq!(gapped, 2, "half of the 4 fragments");
    reads_back(&c, "gaps");
}

#[test]
fn several_lines_per_fragment_and_unclosed_lines() {
    let multi = SynthSpec {
        fragments: 4,
        seed: 41,
        annotation: AnnotationSpec {
            max_lines_per_fragment: 3,
            ..AnnotationSpec::default()
        },
        ..SynthSpec::default()
    };
    let c = generate(&multi).unwrap();
    let mut counts = Vec::new();
    for cf in &c.case.fragments {
        let a = c.truth.fragments[&cf.id].annotation.clone().unwrap();
        assert_eq!(a.lines.len(), cf.fracture_lines.len());
        assert!((2..=3).contains(&cf.fracture_lines.len()), "{}", cf.id);
        assert!(cf.fracture_lines.iter().all(|l| !l.closed));
        // 0.5-3 mm between consecutive lines, and one 0.5-3 mm end gap.
        let missing = a.loop_mm - a.annotated_mm();
        let k = a.lines.len() as f64;
        assert!(
            missing >= 0.5 * k - 1e-6 && missing <= 3.0 * k + 1e-6,
            "{missing} mm unannotated"
        );
        counts.push(cf.fracture_lines.len());
    }
    reads_back(&c, "multi");
    let open = SynthSpec {
        annotation: AnnotationSpec {
            unclosed: true,
            ..AnnotationSpec::default()
        },
        line_noise: 0.0,
        ..multi.clone()
    };
    let c = generate(&open).unwrap();
    for cf in &c.case.fragments {
        assert_eq!(cf.fracture_lines.len(), 1);
        let l = &cf.fracture_lines[0];
        assert!(!l.closed);
        let gap = (l.points[0] - l.points[l.points.len() - 1]).norm();
        assert!((0.3..3.0).contains(&gap), "{}: ends {gap} mm apart", cf.id);
    }
}

#[test]
fn sparse_clicks_are_spaced_as_asked() {
    let s = SynthSpec {
        fragments: 3,
        seed: 51,
        line_noise: 0.0,
        annotation: AnnotationSpec {
            click_spacing_mm: [2.5, 5.0],
            ..AnnotationSpec::default()
        },
        ..SynthSpec::default()
    };
    let c = generate(&s).unwrap();
    for cf in &c.case.fragments {
        let l = &cf.fracture_lines[0];
        assert!(l.closed);
        let steps: Vec<f64> = l.points.windows(2).map(|w| (w[1] - w[0]).norm()).collect();
        let mean = steps.iter().sum::<f64>() / steps.len() as f64;
        // Chords are at most the arc steps; on a smooth loop nearly them.
        assert!((2.3..=5.0).contains(&mean), "{}: mean step {mean}", cf.id);
        assert!(steps.iter().all(|&d| d <= 5.0 + 1e-6), "{steps:?}");
    }
}

#[test]
fn annotation_conditions_leave_the_fracture_and_poses_unchanged() {
    let base = spec(61, 4, MeshKind::Shell);
    let a = generate(&base).unwrap();
    let b = generate(&SynthSpec {
        annotation: AnnotationSpec {
            gap_fragments: 1.0,
            gap_fraction: 0.2,
            max_lines_per_fragment: 2,
            click_spacing_mm: [1.0, 4.0],
            unclosed: false,
        },
        ..base.clone()
    })
    .unwrap();
    assert_eq!(a.original, b.original);
    for (x, y) in a.case.fragments.iter().zip(&b.case.fragments) {
        assert_eq!(x.mesh, y.mesh);
        assert_eq!(a.truth.fragments[&x.id].d, b.truth.fragments[&y.id].d);
        assert_ne!(x.fracture_lines, y.fracture_lines);
    }
}

#[test]
fn comminuted_cases_of_6_to_8_fragments_are_valid() {
    for n in 6..=8 {
        for kind in [MeshKind::Shell, MeshKind::Open] {
            let s = spec(70 + n as u64, n, kind);
            let c = generate(&s).unwrap_or_else(|e| panic!("{n} {kind:?}: {e}"));
            check_case(&c, &s);
            let ids: Vec<&str> = c.case.fragments.iter().map(|f| f.id.as_str()).collect();
            assert_eq!(ids.len(), n);
            assert!(ids.contains(&"head2"));
            eprintln!(
                "{n} fragments ({kind:?}): {} attempts, areas {:?}",
                c.truth.synth.as_ref().unwrap().attempts,
                c.fragments
                    .iter()
                    .map(|f| c.truth.fragments[&f.id].area_obb_mm2.round())
                    .collect::<Vec<_>>()
            );
        }
    }
}

/// What every CT-like case must satisfy besides being valid.
fn check_ct_case(c: &SynthCase, s: &SynthSpec) {
    let info = c.truth.synth.as_ref().unwrap();
    assert_eq!(info.kind, s.kind);
    assert_eq!(info.voxel_size_mm, Some(s.voxel_size_mm));
    let h = s.voxel_size_mm;
    let scorer = Scorer::from_synth(c);
    let t = info.cortical_thickness_mm;
    for f in &c.fragments {
        let m = &f.mesh_original;
        let ch = check_closed(m);
        assert!(
            ch.is_closed_and_oriented(),
            "{}: not watertight: {ch:?}",
            f.id
        );
        assert_eq!(edge_components(&m.triangles).0, 1, "{}", f.id);
        let vol = signed_volume(m);
        assert!(vol > 0.0, "{}: inside out", f.id);
        // Voxel size respected: surface nets' edges are about one voxel.
        let e = meshops::mean_edge_length(m);
        assert!(
            (0.6 * h..1.4 * h).contains(&e),
            "{}: mean edge {e} at {h} mm voxels",
            f.id
        );
        // The mesh encloses about the fragment's voxels.
        let vox = f.voxels as f64 * h * h * h;
        assert!(
            (vol - vox).abs() < 0.35 * vox,
            "{}: volume {vol} vs voxels {vox}",
            f.id
        );
        // Near the bone: every vertex within a voxel or two of the outer surface (shells:
        // within the cortex), and the solid's inside reaches deep.
        let depth: Vec<f64> = m
            .vertices
            .iter()
            .step_by(5)
            .map(|p| scorer.distance_to_original(p))
            .collect();
        let deepest = depth.iter().copied().fold(0.0, f64::max);
        match s.kind {
            MeshKind::CtShell => assert!(
                deepest < t + 2.0 * h + 0.5,
                "{}: a CT shell vertex {deepest} mm deep (cortex {t})",
                f.id
            ),
            MeshKind::Solid => assert!(
                deepest > t + 2.0,
                "{}: a solid fragment reaches only {deepest} mm deep",
                f.id
            ),
            _ => unreachable!(),
        }
        // The clean line lies on the mesh.
        let index = meshops::SurfaceIndex::new(m);
        for p in &f.clean_line {
            assert!(index.distance(p) < 1e-6);
        }
        // Near the fracture edge (solid) or the cortex centre (shell).
        let far = f
            .clean_line
            .iter()
            .filter(|p| {
                let d = scorer.distance_to_original(p);
                match s.kind {
                    MeshKind::Solid => d > 1.5 * h + 0.5,
                    _ => (d - 0.5 * t).abs() > 1.5 * h + 0.5,
                }
            })
            .count();
        assert!(
            far * 20 < f.clean_line.len(),
            "{}: {far} of {} line points off where they belong",
            f.id,
            f.clean_line.len()
        );
    }
}

#[test]
fn ct_like_solid_and_shell_fragments_are_closed_and_respect_the_voxel_size() {
    for (kind, h, psf, n, seed) in [
        (MeshKind::Solid, 0.8, 0.0, 3usize, 81u64),
        (MeshKind::Solid, 1.0, 0.5, 4, 82),
        (MeshKind::CtShell, 0.6, 0.3, 3, 83),
    ] {
        let s = SynthSpec {
            kind,
            voxel_size_mm: h,
            point_spread_mm: psf,
            fragments: n,
            seed,
            ..SynthSpec::default()
        };
        let start = Instant::now();
        let c = generate(&s).unwrap_or_else(|e| panic!("{kind:?} {h}: {e}"));
        eprintln!(
            "{kind:?} at {h} mm, spread {psf}: {:.0} ms, triangles {:?}",
            start.elapsed().as_secs_f64() * 1e3,
            c.fragments
                .iter()
                .map(|f| f.mesh_original.triangles.len())
                .collect::<Vec<_>>()
        );
        check_ct_case(&c, &s);
        assert_eq!(c.truth.to_json()["synth"]["kind"], kind.as_str());
        reads_back(&c, kind.as_str());
    }
}

#[test]
fn ct_like_cases_from_the_real_humeri() {
    let Some(bone) = shared_bone("U35_F_proximal_humerus.stl") else {
        return;
    };
    for (kind, h, n, seed) in [
        (MeshKind::Solid, 0.6, 4usize, 91u64),
        (MeshKind::CtShell, 0.8, 3, 92),
    ] {
        let s = SynthSpec {
            source: Source::Bone(Box::new(bone.clone())),
            kind,
            voxel_size_mm: h,
            point_spread_mm: 0.3,
            fragments: n,
            seed,
            ..SynthSpec::default()
        };
        let c = generate(&s).unwrap_or_else(|e| panic!("{kind:?}: {e}"));
        check_ct_case(&c, &s);
    }
}

#[test]
fn issue_9_conditions_on_the_real_humeri() {
    let Some(bone) = shared_bone("O35_M_humerus_right.stl") else {
        return;
    };
    let base = SynthSpec {
        source: Source::Bone(Box::new(bone)),
        fragments: 4,
        seed: 95,
        ..SynthSpec::default()
    };
    let lost = SynthSpec {
        drop_fragment: true,
        bone_loss: 1.0,
        ..base.clone()
    };
    let c = generate(&lost).unwrap();
    check_case(&c, &lost);
    let gaps = SynthSpec {
        annotation: AnnotationSpec {
            gap_fragments: 0.5,
            gap_fraction: 0.25,
            max_lines_per_fragment: 2,
            click_spacing_mm: [2.5, 5.0],
            unclosed: false,
        },
        line_noise: 0.8,
        ..base.clone()
    };
    let c = generate(&gaps).unwrap();
    assert!(c
        .case
        .fragments
        .iter()
        .all(|f| f.fracture_lines.len() >= 2 || !f.fracture_lines[0].closed));
    let comminuted = SynthSpec {
        fragments: 7,
        ..base
    };
    let c = generate(&comminuted).unwrap_or_else(|e| panic!("7 fragments: {e}"));
    check_case(&c, &comminuted);
}

#[test]
fn volume_case_is_a_label_map_of_the_displaced_fragments() {
    let c = generate(&spec(21, 4, MeshKind::Solid)).unwrap();
    let disp = VolumeDisplacement {
        max_shift_mm: 4.0,
        max_rotation_deg: 8.0,
        seed: 21,
    };
    let v = c.volume_case(&disp).unwrap();
    assert_eq!(v.manifest.volume.as_deref(), Some(volume::VOLUME_FILE));
    let vol = boneset_io::read_volume(volume::VOLUME_FILE, &v.nifti_gz, &Default::default())
        .expect("the reader takes the writer's file");
    assert_eq!(vol.frame, boneset_io::WorldFrame::Ras);
    assert_eq!(vol.dims, v.dims);
    let g = c.grid.as_ref().unwrap();
    for (l, f) in c.fragments.iter().enumerate() {
        let spec = &v.manifest.fragments[l];
        assert_eq!(
            (spec.id.as_str(), spec.label),
            (f.id.as_str(), Some(l as u16 + 1))
        );
        // The label's voxels are, moved back by the truth, the piece's voxels in the unbroken
        // bone; and at most a few percent of the piece's voxels went to overlaps.
        let d = v.truth.fragments[&f.id].d;
        let inv = inverse(&d);
        let (mut s0, mut n0) = (Vector3::zeros(), 0usize);
        for (i, &x) in g.label.iter().enumerate() {
            if x as usize == l {
                let ijk = [i % g.n[0], (i / g.n[0]) % g.n[1], i / (g.n[0] * g.n[1])];
                s0 += g.pos(ijk[0], ijk[1], ijk[2]).coords;
                n0 += 1;
            }
        }
        let (mut n1, mut off_piece) = (0usize, 0usize);
        for (i, &x) in vol.labels.iter().enumerate() {
            if usize::from(x) == l + 1 {
                let n = vol.dims;
                let ijk = [i % n[0], (i / n[0]) % n[1], i / (n[0] * n[1])].map(|a| a as f64);
                let q = (apply(&inv, &vol.voxel_to_world(ijk)) - g.lo) / g.h;
                let s = [q.x, q.y, q.z].map(|c| c.round() as usize);
                off_piece += usize::from(g.label[g.idx(s[0], s[1], s[2])] as usize != l);
                n1 += 1;
            }
        }
        // Resampled per label (trilinear), so a voxel at the piece's edge may round to a
        // neighbour of it: a few, never many.
        assert!(
            off_piece * 50 < n1,
            "{}: {off_piece} of {n1} voxels off the piece",
            f.id
        );
        assert_eq!(v.voxels[&f.id], n1);
        assert!(
            n1 as f64 > 0.95 * n0 as f64,
            "{}: {n1} of {n0} voxels",
            f.id
        );
        let centre = Point3::from(s0 / n0 as f64);
        let moved = apply(&d, &centre);
        let trace = d[(0, 0)] + d[(1, 1)] + d[(2, 2)];
        let angle = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
        let shift = (moved - centre).norm();
        if f.id == v.truth.reference {
            assert!(angle < 1e-9 && shift < 1e-9);
        } else {
            assert!((2.3..=8.01).contains(&angle), "{}: {angle} degrees", f.id);
            assert!((1.1..=4.01).contains(&shift), "{}: {shift} mm", f.id);
        }
    }
}
