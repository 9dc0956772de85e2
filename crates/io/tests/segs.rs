//! DICOM Segmentation objects written by highdicom over a synthetic CT series made with pydicom
//! (tests/support/make_segs.py) read back: frames placed by their plane positions on an
//! oblique, anisotropic grid, BINARY and FRACTIONAL pixel data, the segments' surfaces where
//! the script put them in patient coordinates, the segment labels as fragment ids and roles,
//! the study context; and the refusals (overlapping segments, a missing frame, noise, limits,
//! truncated files, images that are not a SEG). Without python3, numpy, pydicom or highdicom
//! the tests say SKIPPED, and fail with BONESET_REQUIRE_TOOLS=1.

mod common;

use boneset_engine::{FrameSource, Role};
use boneset_io::{build_case, label_mesh, read_volume, volume_manifest, LabelVolume, Limits};
use boneset_io::{VolumeFormat, WorldFrame};
use common::{assert_closed_oriented, signed_volume, surface_centroid};
use nalgebra::Vector3;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The fixtures' directory and expected.json, made once per test process.
fn fixtures() -> Option<&'static (PathBuf, Value)> {
    static DIR: OnceLock<Option<(PathBuf, Value)>> = OnceLock::new();
    DIR.get_or_init(|| {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/support/make_segs.py");
        let out = std::env::temp_dir().join(format!("boneset-segs-{}", std::process::id()));
        let run = std::process::Command::new("python3")
            .arg(&script)
            .arg(&out)
            .output();
        let why =
            match run {
                Err(e) => format!("python3 cannot be run ({e})"),
                Ok(o) if !o.status.success() => format!(
                "{} failed (are numpy, pydicom and highdicom installed? pip install highdicom): {}",
                script.display(),
                String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("")
            ),
                Ok(_) => {
                    let expected = std::fs::read(out.join("expected.json")).expect("expected.json");
                    return Some((
                        out,
                        serde_json::from_slice(&expected).expect("expected.json"),
                    ));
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

fn read_err(dir: &Path, name: &str) -> boneset_io::VolumeError {
    let bytes = std::fs::read(dir.join(name)).unwrap();
    match read_volume(name, &bytes, &Limits::default()) {
        Ok(_) => panic!("{name} was read"),
        Err(e) => e,
    }
}

/// The segments' voxel counts and surfaces against the script's shapes. `ball_voxels` names
/// the count expected for the ball (exact or thresholded).
fn check_segments(v: &LabelVolume, e: &Value, name: &str, ball_voxels: &str) {
    assert_eq!(v.frame, WorldFrame::Lps, "{name}");
    assert_eq!(v.format, VolumeFormat::DicomSeg, "{name}");
    assert_eq!(v.dims[0], e["cols"].as_u64().unwrap() as usize, "{name}");
    assert_eq!(v.dims[1], e["rows"].as_u64().unwrap() as usize, "{name}");
    let sp = v.spacing();
    for a in 0..3 {
        assert!(
            (sp[a] - e["spacing"][a].as_f64().unwrap()).abs() < 1e-6,
            "{name}: spacing {sp:?}"
        );
    }
    let counts: BTreeMap<u16, usize> = v.present_labels().into_iter().collect();
    assert_eq!(
        counts[&1] as u64,
        e["ball"][ball_voxels].as_u64().unwrap(),
        "{name}"
    );
    assert_eq!(
        counts[&2] as u64,
        e["box"]["voxels"].as_u64().unwrap(),
        "{name}"
    );

    let (ball, _) = label_mesh(v, 1).unwrap();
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
    assert!(off < 0.25, "{name}: ball centroid {off} mm from its centre");
    assert!((mean - r).abs() < 0.3, "{name}: mean radius {mean}");
    // Within the largest voxel's half diagonal (0.7 x 0.8 x 2.5 mm: 1.36 mm) of the sphere.
    assert!(worst < 1.4, "{name}: a vertex {worst} mm off the sphere");
    let vol = signed_volume(&ball);
    let true_vol = 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
    assert!(
        (vol / true_vol - 1.0).abs() < 0.06,
        "{name}: ball volume {vol} vs {true_vol}"
    );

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
        let tol = 0.1 * sp[a];
        assert!(
            (hi[a] - half).abs() < tol && (lo[a] + half).abs() < tol,
            "{name}: box axis {a}: {} .. {} not ±{half}",
            lo[a],
            hi[a]
        );
    }
}

#[test]
fn binary_seg_frames_land_where_the_ct_is() {
    let Some((dir, e)) = fixtures() else { return };
    let v = read(dir, "binary.dcm");
    check_segments(&v, e, "binary.dcm", "voxels");
    assert_eq!(v.segment_name(1), Some("Humerus shaft"));
    assert_eq!(v.segment_name(2), Some("Humeral head fragment"));
    let s = v.study.as_ref().expect("the SEG's study");
    let want = &e["study"];
    assert_eq!(
        s.study_instance_uid.as_deref(),
        want["study_instance_uid"].as_str()
    );
    assert_eq!(
        s.frame_of_reference_uid.as_deref(),
        want["frame_of_reference_uid"].as_str()
    );
    assert_eq!(s.patient_id.as_deref(), want["patient_id"].as_str());
    assert_eq!(s.patient_name.as_deref(), want["patient_name"].as_str());
    assert_eq!(
        s.accession_number.as_deref(),
        want["accession_number"].as_str()
    );
    assert_eq!(s.study_date.as_deref(), want["study_date"].as_str());
}

#[test]
fn fractional_seg_is_thresholded_at_one_half() {
    let Some((dir, e)) = fixtures() else { return };
    let v = read(dir, "fractional.dcm");
    check_segments(&v, e, "fractional.dcm", "fractional_voxels");
}

#[test]
fn the_slice_step_is_inferred_without_spacing_between_slices() {
    let Some((dir, e)) = fixtures() else { return };
    let v = read(dir, "nospacing.dcm");
    check_segments(&v, e, "nospacing.dcm", "voxels");
    let b = read(dir, "binary.dcm");
    assert_eq!(v.dims, b.dims);
    assert!(v.labels == b.labels, "the same voxels either way");
    assert!((v.affine - b.affine).abs().max() < 1e-6);
}

#[test]
fn overlapping_segments_are_refused_naming_both() {
    let Some((dir, _)) = fixtures() else { return };
    let err = read_err(dir, "overlap.dcm");
    assert_eq!(err.kind.code(), "overlapping_segments", "{err}");
    assert_eq!(err.place, "segments 1 and 2");
    assert!(err.detail.contains("voxels belong to both"), "{err}");
}

#[test]
fn a_missing_frame_is_refused_naming_the_segment() {
    let Some((dir, _)) = fixtures() else { return };
    let err = read_err(dir, "missing_frame.dcm");
    assert_eq!(err.kind.code(), "missing_frames", "{err}");
    assert_eq!(err.place, "segment 2");
    assert!(err.detail.contains("a frame is missing"), "{err}");
}

#[test]
fn a_seg_alone_is_a_case_with_ids_roles_and_study_from_the_seg() {
    let Some((dir, e)) = fixtures() else { return };
    let files = BTreeMap::from([(
        "fracture.dcm".to_string(),
        std::fs::read(dir.join("binary.dcm")).unwrap(),
    )]);
    let loaded = build_case(&volume_manifest("fracture.dcm"), &files, &Limits::default()).unwrap();
    let ids: Vec<&str> = loaded
        .case
        .fragments
        .iter()
        .map(|f| f.id.as_str())
        .collect();
    assert_eq!(ids, ["Humerus_shaft", "Humeral_head_fragment"]);
    let roles: Vec<Option<Role>> = loaded.case.fragments.iter().map(|f| f.role).collect();
    assert_eq!(roles, [Some(Role::Shaft), Some(Role::Head)]);
    let study = loaded.manifest.study.as_ref().unwrap();
    assert_eq!(
        study.study_instance_uid.as_deref(),
        e["study"]["study_instance_uid"].as_str()
    );
    let frame = loaded.frame();
    assert_eq!(frame.source, FrameSource::Volume);
    assert_eq!(frame.axes, "LPS");
    assert_eq!(
        frame.frame_of_reference_uid.as_deref(),
        e["study"]["frame_of_reference_uid"].as_str()
    );
    assert_eq!(frame.volume.as_deref(), Some("fracture.dcm"));

    // What case.json states wins, field by field; the rest still comes from the SEG.
    let m = serde_json::json!({"format": "boneset-case/1", "units": "mm", "volume": "fracture.dcm",
        "study": {"patient_id": "OTHER-1"},
        "fragments": [{"label": 2, "id": "head"}, {"label": 1, "id": "shaft", "role": "shaft"}]});
    let loaded = build_case(m.to_string().as_bytes(), &files, &Limits::default()).unwrap();
    let study = loaded.manifest.study.as_ref().unwrap();
    assert_eq!(study.patient_id.as_deref(), Some("OTHER-1"));
    assert_eq!(
        study.accession_number.as_deref(),
        e["study"]["accession_number"].as_str()
    );
    assert_eq!(loaded.case.fragments[0].id, "head");
    assert_eq!(loaded.case.fragments[0].role, Some(Role::Head));
}

#[test]
fn a_noise_segment_is_refused_by_name() {
    let Some((dir, _)) = fixtures() else { return };
    let files = BTreeMap::from([(
        "noise.dcm".to_string(),
        std::fs::read(dir.join("noise.dcm")).unwrap(),
    )]);
    let e = build_case(&volume_manifest("noise.dcm"), &files, &Limits::default()).unwrap_err();
    assert_eq!(e.kind(), "noise_label", "{e}");
    assert_eq!(e.label(), Some(2));
    assert_eq!(e.fragment(), Some("Humeral_head_fragment"));
    assert_eq!(e.part(), Some("noise.dcm"));
}

#[test]
fn limits_truncation_and_other_dicom_objects() {
    let Some((dir, _)) = fixtures() else { return };
    let bytes = std::fs::read(dir.join("binary.dcm")).unwrap();
    let v = read(dir, "binary.dcm");
    let limits = Limits {
        max_volume_voxels: (v.dims.iter().product::<usize>() - 1) as u64,
        ..Limits::default()
    };
    let e = read_volume("binary.dcm", &bytes, &limits).unwrap_err();
    assert_eq!(e.kind.code(), "limit_exceeded", "{e}");
    // Cut anywhere: an error, never a panic or a volume.
    for cut in [
        0,
        10,
        132,
        400,
        2000,
        bytes.len() / 2,
        bytes.len() - 100,
        bytes.len() - 1,
    ] {
        let r = read_volume("binary.dcm", &bytes[..cut], &Limits::default());
        assert!(r.is_err(), "cut at {cut} was read");
    }
    // The CT images themselves are not a segmentation.
    let ct = std::fs::read(dir.join("ct/ct00.dcm")).unwrap();
    let e = read_volume("ct00.dcm", &ct, &Limits::default()).unwrap_err();
    assert_eq!(e.kind.code(), "unsupported", "{e}");
    assert!(e.detail.contains("not Segmentation Storage"), "{e}");
}
