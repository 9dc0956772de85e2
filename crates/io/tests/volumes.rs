//! Labelled volumes written by the reference libraries (nibabel, pynrrd; see
//! tests/support/make_volumes.py) read back: the voxel-to-world transform, the labels, and the
//! extracted surfaces where the script says the labels are in world mm, for anisotropic voxels
//! on an oblique grid. Without python3, numpy, nibabel or pynrrd the tests say SKIPPED, and fail
//! with BONESET_REQUIRE_TOOLS=1.

use boneset_engine::{Mesh, Role};
use boneset_io::{
    build_case, label_mesh, load_case_dir, read_volume, LabelVolume, Limits, WorldFrame,
};
use nalgebra::Vector3;
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The fixtures' directory and expected.json, made once per test process.
fn fixtures() -> Option<&'static (PathBuf, Value)> {
    static DIR: OnceLock<Option<(PathBuf, Value)>> = OnceLock::new();
    DIR.get_or_init(|| {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/support/make_volumes.py");
        let out = std::env::temp_dir().join(format!("boneset-volumes-{}", std::process::id()));
        let run = std::process::Command::new("python3").arg(&script).arg(&out).output();
        let why = match run {
            Err(e) => format!("python3 cannot be run ({e})"),
            Ok(o) if !o.status.success() => format!(
                "{} failed (are numpy, nibabel and pynrrd installed? pip install nibabel pynrrd): {}",
                script.display(),
                String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("")
            ),
            Ok(_) => {
                let expected = std::fs::read(out.join("expected.json")).expect("expected.json");
                return Some((out, serde_json::from_slice(&expected).expect("expected.json")));
            }
        };
        if std::env::var("BONESET_REQUIRE_TOOLS").is_ok_and(|v| v == "1") {
            panic!("{why}, and BONESET_REQUIRE_TOOLS=1 says the fixtures must be made");
        }
        eprintln!("\n*** SKIPPED: {why} ***\n");
        None
    })
    .as_ref()
}

fn vec3(v: &Value) -> Vector3<f64> {
    Vector3::new(
        v[0].as_f64().unwrap(),
        v[1].as_f64().unwrap(),
        v[2].as_f64().unwrap(),
    )
}

fn read(dir: &Path, name: &str) -> LabelVolume {
    let bytes = std::fs::read(dir.join(name)).unwrap();
    read_volume(name, &bytes, &Limits::default()).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// Signed volume enclosed by a mesh (positive when it is closed and wound outwards).
fn signed_volume(m: &Mesh) -> f64 {
    m.triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| m.vertices[i as usize].coords);
            a.dot(&b.cross(&c)) / 6.0
        })
        .sum()
}

/// Every edge in exactly two triangles, once in each direction: closed, manifold, oriented.
fn assert_closed_oriented(m: &Mesh, what: &str) {
    let mut edges: HashMap<(u32, u32), usize> = HashMap::new();
    for t in &m.triangles {
        for e in 0..3 {
            *edges.entry((t[e], t[(e + 1) % 3])).or_default() += 1;
        }
    }
    for (&(a, b), &n) in &edges {
        assert_eq!(n, 1, "{what}: directed edge {a}->{b} used {n} times");
        assert_eq!(
            edges.get(&(b, a)),
            Some(&1),
            "{what}: edge {a}-{b} is a border"
        );
    }
}

/// Area-weighted centroid of a closed surface.
fn surface_centroid(m: &Mesh) -> Vector3<f64> {
    let (mut sum, mut area) = (Vector3::zeros(), 0.0);
    for t in &m.triangles {
        let [a, b, c] = t.map(|i| m.vertices[i as usize].coords);
        let w = (b - a).cross(&(c - a)).norm() * 0.5;
        sum += (a + b + c) / 3.0 * w;
        area += w;
    }
    sum / area
}

/// The ball and the box come out where the script put them, in the file's world frame.
fn check_labels(v: &LabelVolume, e: &Value, name: &str) {
    assert_eq!(
        v.dims.to_vec(),
        e["dims"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect::<Vec<_>>(),
        "{name}"
    );
    for (r, row) in e["affine"].as_array().unwrap().iter().enumerate() {
        for c in 0..4 {
            let want = row[c].as_f64().unwrap();
            // NIfTI stores the transform as f32.
            assert!(
                (v.affine[(r, c)] - want).abs() < 1e-4,
                "{name}: affine[{r}][{c}] = {} not {want}",
                v.affine[(r, c)]
            );
        }
    }
    let sp = v.spacing();
    for a in 0..3 {
        assert!(
            (sp[a] - e["spacing"][a].as_f64().unwrap()).abs() < 1e-5,
            "{name}: spacing {sp:?}"
        );
    }
    let counts: BTreeMap<u16, usize> = v.present_labels().into_iter().collect();
    assert_eq!(
        counts[&1] as u64,
        e["ball"]["voxels"].as_u64().unwrap(),
        "{name}"
    );
    assert_eq!(
        counts[&2] as u64,
        e["box"]["voxels"].as_u64().unwrap(),
        "{name}"
    );

    // The ball: radius 9 mm on voxels of 0.4 x 0.4 x 2.5 mm.
    let (ball, stats) = label_mesh(v, 1).unwrap();
    assert_eq!(stats.kept_voxels, counts[&1]);
    assert_closed_oriented(&ball, &format!("{name} ball"));
    let centre = vec3(&e["ball"]["centre"]);
    let r = e["ball"]["radius"].as_f64().unwrap();
    let off = (surface_centroid(&ball) - centre).norm();
    let d: Vec<f64> = ball
        .vertices
        .iter()
        .map(|p| (p.coords - centre).norm())
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let worst = d.iter().map(|x| (x - r).abs()).fold(0.0, f64::max);
    eprintln!(
        "{name}: ball centroid off by {off:.3} mm, mean radius {mean:.3} mm (true {r}), worst radial error {worst:.3} mm, {} triangles",
        ball.triangles.len()
    );
    assert!(off < 0.2, "{name}: ball centroid {off} mm from its centre");
    assert!((mean - r).abs() < 0.3, "{name}: mean radius {mean}");
    // Within the largest voxel's half diagonal of the true sphere.
    assert!(worst < 1.35, "{name}: a vertex {worst} mm off the sphere");
    let vol = signed_volume(&ball);
    let true_vol = 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
    assert!(
        (vol / true_vol - 1.0).abs() < 0.05,
        "{name}: ball volume {vol} vs {true_vol}"
    );

    // The box: its centre, and its half-extents along the (oblique) grid axes.
    let (bx, _) = label_mesh(v, 2).unwrap();
    assert_closed_oriented(&bx, &format!("{name} box"));
    let centre = vec3(&e["box"]["centre"]);
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &bx.vertices {
        for a in 0..3 {
            let x = (p.coords - centre).dot(&vec3(&e["box"]["axes"][a]));
            lo[a] = lo[a].min(x);
            hi[a] = hi[a].max(x);
        }
    }
    for a in 0..3 {
        let half = e["box"]["half_extents"][a].as_f64().unwrap();
        eprintln!(
            "{name}: box along axis {a}: {:.3} .. {:.3} mm (true ±{half})",
            lo[a], hi[a]
        );
        // The flat faces stay within a tenth of a voxel of the segmentation's faces.
        let tol = 0.1 * sp[a];
        assert!(
            (hi[a] - half).abs() < tol && (lo[a] + half).abs() < tol,
            "{name}: box axis {a}: {} .. {} not ±{half}",
            lo[a],
            hi[a]
        );
    }
    let vol = signed_volume(&bx);
    let true_vol = 8.0
        * (0..3)
            .map(|a| e["box"]["half_extents"][a].as_f64().unwrap())
            .product::<f64>();
    eprintln!("{name}: box volume {vol:.0} mm³ (true {true_vol:.0}; smoothing rounds its edges)");
    assert!(
        vol < true_vol && vol > 0.93 * true_vol,
        "{name}: box volume {vol} vs {true_vol}"
    );
}

#[test]
fn nifti_gz_with_sform() {
    let Some((dir, e)) = fixtures() else { return };
    let v = read(dir, "labels.nii.gz");
    assert_eq!(v.frame, WorldFrame::Ras);
    check_labels(&v, e, "labels.nii.gz");
}

#[test]
fn nifti_with_qform_only() {
    let Some((dir, e)) = fixtures() else { return };
    let v = read(dir, "labels_qform.nii");
    assert_eq!(v.frame, WorldFrame::Ras);
    check_labels(&v, e, "labels_qform.nii");
}

#[test]
fn slicer_segmentation_nrrd() {
    let Some((dir, e)) = fixtures() else { return };
    let v = read(dir, "fracture.seg.nrrd");
    assert_eq!(v.frame, WorldFrame::Lps);
    assert_eq!(v.segment_name(1), Some("Humerus shaft"));
    assert_eq!(v.segment_name(2), Some("head fragment"));
    check_labels(&v, e, "fracture.seg.nrrd");
}

#[test]
fn raw_big_endian_nrrd_has_the_same_labels() {
    let Some((dir, e)) = fixtures() else { return };
    let raw = read(dir, "labels_raw.nrrd");
    assert_eq!(raw.frame, WorldFrame::Ras);
    check_labels(&raw, e, "labels_raw.nrrd");
    let nii = read(dir, "labels.nii.gz");
    assert!(
        raw.labels == nii.labels,
        "the same voxels through pynrrd and nibabel"
    );
}

/// A case directory holding only case.json and the volume.
fn case_dir(src: &Path, volume: &str, manifest: Value) -> PathBuf {
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("boneset-volcase-{}-{n}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(src.join(volume), dir.join(volume)).unwrap();
    std::fs::write(dir.join("case.json"), manifest.to_string()).unwrap();
    dir
}

#[test]
fn a_segmentation_alone_is_a_case_named_by_its_segments() {
    let Some((dir, _)) = fixtures() else { return };
    let m = serde_json::json!({"format": "boneset-case/1", "units": "mm", "volume": "fracture.seg.nrrd"});
    let case = case_dir(dir, "fracture.seg.nrrd", m);
    let loaded = load_case_dir(&case, &Limits::default()).unwrap();
    let ids: Vec<&str> = loaded
        .case
        .fragments
        .iter()
        .map(|f| f.id.as_str())
        .collect();
    assert_eq!(ids, ["Humerus_shaft", "head_fragment"]);
    let roles: Vec<Option<Role>> = loaded.case.fragments.iter().map(|f| f.role).collect();
    assert_eq!(roles, [Some(Role::Shaft), Some(Role::Head)]);
    assert!(loaded
        .case
        .fragments
        .iter()
        .all(|f| f.fracture_lines.is_empty() && f.mesh.triangles.len() > 1000));
    let labels: Vec<Option<u16>> = loaded.manifest.fragments.iter().map(|f| f.label).collect();
    assert_eq!(labels, [Some(1), Some(2)]);
    let summary = loaded.volume.as_ref().unwrap();
    assert_eq!(summary.frame, WorldFrame::Lps);
    assert_eq!(summary.dims, [110, 80, 16]);
    // The same bytes uploaded give the same case and the same content id.
    let files = BTreeMap::from([(
        "fracture.seg.nrrd".to_string(),
        std::fs::read(case.join("fracture.seg.nrrd")).unwrap(),
    )]);
    let up = build_case(
        &std::fs::read(case.join("case.json")).unwrap(),
        &files,
        &Limits::default(),
    )
    .unwrap();
    assert_eq!(up.case, loaded.case);
}

#[test]
fn listed_labels_get_the_manifests_ids_and_bad_labels_are_named() {
    let Some((dir, _)) = fixtures() else { return };
    let m = serde_json::json!({
        "format": "boneset-case/1", "units": "mm", "volume": "labels.nii.gz",
        "fragments": [{"label": 2, "id": "tuberosity", "role": "greater_tuberosity"}, {"label": 1}]
    });
    let case = case_dir(dir, "labels.nii.gz", m);
    let loaded = load_case_dir(&case, &Limits::default()).unwrap();
    let ids: Vec<&str> = loaded
        .case
        .fragments
        .iter()
        .map(|f| f.id.as_str())
        .collect();
    assert_eq!(ids, ["tuberosity", "label-1"]);
    assert_eq!(loaded.case.fragments[0].role, Some(Role::GreaterTuberosity));

    // Every label of a NIfTI without a list: the three voxels of label 3 are refused by name.
    let m =
        serde_json::json!({"format": "boneset-case/1", "units": "mm", "volume": "labels.nii.gz"});
    let e = load_case_dir(&case_dir(dir, "labels.nii.gz", m), &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "noise_label", "{e}");
    assert_eq!(e.label(), Some(3));
    assert_eq!(e.fragment(), Some("label-3"));
    assert_eq!(e.part(), Some("labels.nii.gz"));
    assert!(
        e.to_string().contains("label 3") && e.to_string().contains("3 voxels"),
        "{e}"
    );

    let m = serde_json::json!({
        "format": "boneset-case/1", "units": "mm", "volume": "labels.nii.gz",
        "fragments": [{"label": 1, "id": "shaft"}, {"label": 9, "id": "head"}]
    });
    let e = load_case_dir(&case_dir(dir, "labels.nii.gz", m), &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "empty_label", "{e}");
    assert_eq!(e.path(), Some("fragments[1].label"));
    assert_eq!(e.fragment(), Some("head"));
    assert_eq!(e.label(), Some(9));
}

#[test]
fn the_voxel_limit_is_checked_on_the_header() {
    let Some((dir, _)) = fixtures() else { return };
    let limits = Limits {
        max_volume_voxels: 110 * 80 * 16 - 1,
        ..Limits::default()
    };
    for name in [
        "labels.nii.gz",
        "labels_qform.nii",
        "fracture.seg.nrrd",
        "labels_raw.nrrd",
    ] {
        let bytes = std::fs::read(dir.join(name)).unwrap();
        let e = read_volume(name, &bytes, &limits).unwrap_err();
        assert_eq!(e.kind.code(), "limit_exceeded", "{name}: {e}");
        assert!(e.detail.contains("110 x 80 x 16"), "{e}");
    }
}

#[test]
fn volume_manifests_are_checked() {
    let l = Limits::default();
    let parse = |v: Value| boneset_io::parse_manifest(v.to_string().as_bytes(), &l);
    let base = |frags: Value| serde_json::json!({"format": "boneset-case/1", "units": "mm", "volume": "seg.nii.gz", "fragments": frags});
    let m = parse(base(
        serde_json::json!([{"label": 3, "role": "shaft"}, {"label": 4, "id": "head"}]),
    ))
    .unwrap();
    assert_eq!(m.volume.as_deref(), Some("seg.nii.gz"));
    assert_eq!(m.fragments[0].id, "", "named from the volume at assembly");
    assert_eq!(m.fragments[1].label, Some(4));
    assert!(m
        .fragments
        .iter()
        .all(|f| f.mesh.is_none() && f.fracture_lines.is_empty()));

    let fault = |v: Value| {
        let e = parse(v).unwrap_err();
        (e.kind(), e.path().unwrap_or("").to_string())
    };
    assert_eq!(
        fault(base(serde_json::json!([{"label": 3, "mesh": "a.stl"}]))),
        ("bad_value", "fragments[0].mesh".into())
    );
    assert_eq!(
        fault(base(serde_json::json!([{"id": "a"}]))),
        ("missing_field", "fragments[0]".into())
    );
    assert_eq!(
        fault(base(serde_json::json!([{"label": 0}]))),
        ("bad_value", "fragments[0].label".into())
    );
    assert_eq!(
        fault(base(serde_json::json!([{"label": 2.5}]))),
        ("bad_value", "fragments[0].label".into())
    );
    assert_eq!(
        fault(base(serde_json::json!([{"label": 70000}]))),
        ("bad_value", "fragments[0].label".into())
    );
    assert_eq!(
        fault(base(serde_json::json!([{"label": 3}, {"label": 3}]))),
        ("duplicate_label", "fragments[1].label".into())
    );
    let mut v = base(serde_json::json!([{"label": 1}]));
    v["volume"] = "../seg.nii".into();
    assert_eq!(fault(v.clone()), ("bad_volume_name", "volume".into()));
    v["volume"] = "seg.mha".into();
    assert_eq!(fault(v), ("bad_volume_name", "volume".into()));
    // A label in a case of meshes.
    let points = vec![[0.0, 0.0, 0.0]; 10];
    let mesh_case = serde_json::json!({"format": "boneset-case/1", "units": "mm", "fragments": [
        {"id": "a", "mesh": "a.stl", "label": 1, "fracture_lines": [{"points": points}]}]});
    assert_eq!(fault(mesh_case), ("bad_value", "fragments[0].label".into()));
    // A volume that was not uploaded, and a part no one names.
    let bytes = base(serde_json::json!([{"label": 1}])).to_string();
    let e = build_case(bytes.as_bytes(), &BTreeMap::new(), &l).unwrap_err();
    assert_eq!((e.kind(), e.part()), ("missing_volume", Some("seg.nii.gz")));
    let files = BTreeMap::from([
        ("seg.nii.gz".to_string(), vec![0u8; 10]),
        ("x.stl".to_string(), vec![]),
    ]);
    let e = build_case(bytes.as_bytes(), &files, &l).unwrap_err();
    assert_eq!((e.kind(), e.part()), ("extra_part", Some("x.stl")));
    let files = BTreeMap::from([("seg.nii.gz".to_string(), b"not a volume".to_vec())]);
    let e = build_case(bytes.as_bytes(), &files, &l).unwrap_err();
    assert_eq!(e.kind(), "bad_volume");
    assert_eq!(e.volume_error().unwrap().kind.code(), "unknown_format");
}
