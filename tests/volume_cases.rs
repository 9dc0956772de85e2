//! Labelled volumes as cases over HTTP, against the real `boneset serve`: a 3D Slicer
//! `.seg.nrrd` with case.json, a DICOM SEG alone (no manifest), the extracted surfaces
//! downloaded from `GET /v1/cases/{id}/fragments/{fragment}/mesh.stl` where the fixture
//! scripts put the shapes in world coordinates, and the refusals (a noise label, overlapping
//! segments, the voxel limit) as problem documents naming the label and the part. Also the
//! result's `frame` for a case of meshes. Fixtures: tests/support/make_volumes.py (nibabel,
//! pynrrd) and make_segs.py (pydicom, highdicom); without them SKIPPED, a failure with
//! BONESET_REQUIRE_TOOLS=1.

mod common;

use common::*;
use nalgebra::Vector3;
use serde_json::{json, Value};
use std::path::Path;
use std::time::Duration;

fn file(dir: &Path, name: &str) -> Vec<u8> {
    std::fs::read(dir.join(name)).unwrap()
}

fn vec3(v: &Value) -> Vector3<f64> {
    Vector3::new(
        v[0].as_f64().unwrap(),
        v[1].as_f64().unwrap(),
        v[2].as_f64().unwrap(),
    )
}

/// GET a fragment's mesh.stl; (status, headers, body).
async fn mesh_stl(
    c: &reqwest::Client,
    s: &Server,
    case: &str,
    fragment: &str,
    etag: Option<&str>,
) -> (u16, reqwest::header::HeaderMap, Vec<u8>) {
    let mut req = c.get(s.url(&format!("/v1/cases/{case}/fragments/{fragment}/mesh.stl")));
    if let Some(t) = etag {
        req = req.header("If-None-Match", t);
    }
    let r = req.send().await.unwrap();
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    (status, headers, r.bytes().await.unwrap().to_vec())
}

/// The downloaded ball: every corner's distance from the true centre, and its centroid
/// (corner mean; the surface is fine enough for that to be close to the area centroid).
fn ball_figures(stl: &[u8], centre: Vector3<f64>) -> (f64, f64, f64) {
    let tris = binary_stl_triangles(stl);
    assert!(tris.len() > 1000, "{} triangles", tris.len());
    let pts: Vec<Vector3<f64>> = tris
        .iter()
        .flatten()
        .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    let mean_pt = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
    let d: Vec<f64> = pts.iter().map(|p| (p - centre).norm()).collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let worst = d.iter().cloned().fold(0.0, f64::max);
    ((mean_pt - centre).norm(), mean, worst)
}

#[tokio::test]
async fn slicer_segmentation_uploaded_and_its_surfaces_downloaded() {
    let Some((dir, e)) = python_fixtures("make_volumes.py") else {
        return;
    };
    let s = Server::start(&[], &[]);
    let c = client();
    let m = json!({"format": "boneset-case/1", "units": "mm", "volume": "fracture.seg.nrrd",
        "fragments": [{"label": 1}, {"label": 2, "id": "head", "role": "head"}]});
    let parts: Parts = vec![
        ("manifest".into(), serde_json::to_vec(&m).unwrap()),
        ("fracture.seg.nrrd".into(), file(&dir, "fracture.seg.nrrd")),
    ];
    let started = std::time::Instant::now();
    let case = upload_ok(&c, &s, None, &parts).await;
    eprintln!(
        "upload of a {} byte .seg.nrrd to surfaces: {} ms",
        parts[1].1.len(),
        started.elapsed().as_millis()
    );
    let (st, doc) = get_json(&c, &s, None, &format!("/v1/cases/{case}")).await;
    assert_eq!(st, 200);
    assert_eq!(doc["fragments"], json!(["Humerus_shaft", "head"]), "{doc}");

    let (st, h, stl) = mesh_stl(&c, &s, &case, "Humerus_shaft", None).await;
    assert_eq!(st, 200);
    assert_eq!(h["content-type"], "model/stl");
    assert_eq!(h["content-length"].to_str().unwrap(), stl.len().to_string());
    assert!(h["content-disposition"]
        .to_str()
        .unwrap()
        .contains(&format!("{case}-Humerus_shaft.stl")));
    // The ball in the volume's world frame (LPS for this Slicer file), as the script put it.
    let centre = vec3(&e["ball"]["centre"]);
    let r = e["ball"]["radius"].as_f64().unwrap();
    let (off, mean, worst) = ball_figures(&stl, centre);
    eprintln!("downloaded ball: corner centroid off {off:.3} mm, mean radius {mean:.3} mm, farthest {worst:.3} mm (true {r})");
    assert!(off < 0.3, "the ball's centre moved {off} mm");
    assert!((mean - r).abs() < 0.3, "mean radius {mean}");
    assert!(worst < r + 1.35, "a corner {worst} mm from the centre");

    // Cached by ETag; a second fragment; unknown fragments and cases are 404.
    let etag = h["etag"].to_str().unwrap().to_string();
    let (st, _, body) = mesh_stl(&c, &s, &case, "Humerus_shaft", Some(&etag)).await;
    assert_eq!((st, body.len()), (304, 0));
    let (st, h2, head) = mesh_stl(&c, &s, &case, "head", None).await;
    assert_eq!(st, 200);
    assert_ne!(h2["etag"], h["etag"]);
    let box_centre = vec3(&e["box"]["centre"]);
    let tris = binary_stl_triangles(&head);
    let mean_pt = tris
        .iter()
        .flatten()
        .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .sum::<Vector3<f64>>()
        / (tris.len() * 3) as f64;
    assert!(
        (mean_pt - box_centre).norm() < 1.0,
        "box corners centred {} mm off",
        (mean_pt - box_centre).norm()
    );
    let r = c
        .get(s.url(&format!("/v1/cases/{case}/fragments/nope/mesh.stl")))
        .send()
        .await
        .unwrap();
    let p = problem(r, 404).await;
    assert!(p["detail"].as_str().unwrap().contains("`head`"), "{p}");
    let r = c
        .get(s.url("/v1/cases/case_missing/fragments/head/mesh.stl"))
        .send()
        .await
        .unwrap();
    problem(r, 404).await;

    // A case of meshes serves its uploaded meshes the same way, as read.
    let tiny = tiny_case();
    let mesh_case = upload_ok(&c, &s, None, &tiny).await;
    let (st, _, a) = mesh_stl(&c, &s, &mesh_case, "a", None).await;
    assert_eq!(st, 200);
    assert_eq!(binary_stl_triangles(&a).len(), 12);
}

#[tokio::test]
async fn a_dicom_seg_alone_is_a_case() {
    let Some((dir, e)) = python_fixtures("make_segs.py") else {
        return;
    };
    let s = Server::start(&[], &[]);
    let c = client();
    let parts: Parts = vec![("fracture.dcm".into(), file(&dir, "binary.dcm"))];
    let case = upload_ok(&c, &s, None, &parts).await;
    let (_, doc) = get_json(&c, &s, None, &format!("/v1/cases/{case}")).await;
    assert_eq!(
        doc["fragments"],
        json!(["Humerus_shaft", "Humeral_head_fragment"]),
        "{doc}"
    );
    // The manifest written for it is stored like an uploaded one.
    let names: Vec<&str> = doc["files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["fracture.dcm"]);
    let (st, _, stl) = mesh_stl(&c, &s, &case, "Humerus_shaft", None).await;
    assert_eq!(st, 200);
    // DICOM patient coordinates, where highdicom's frames put the ball.
    let centre = vec3(&e["ball"]["centre"]);
    let (off, mean, _) = ball_figures(&stl, centre);
    eprintln!("SEG ball over HTTP: centroid off {off:.3} mm, mean radius {mean:.3} mm");
    assert!(off < 0.35 && (mean - 9.0).abs() < 0.3, "{off} {mean}");

    // Two parts without a manifest is still a missing manifest.
    let two: Parts = vec![
        ("a.dcm".into(), file(&dir, "binary.dcm")),
        ("b.dcm".into(), file(&dir, "binary.dcm")),
    ];
    let p = problem(upload(&c, &s, None, &two).await, 422).await;
    assert_eq!(p["fault"], "missing_manifest", "{p}");
}

#[tokio::test]
async fn bad_volumes_are_refused_naming_label_and_part() {
    let (Some((vol, _)), Some((seg, _))) = (
        python_fixtures("make_volumes.py"),
        python_fixtures("make_segs.py"),
    ) else {
        return;
    };
    // 110 x 80 x 16 voxels in labels.nii.gz: one less is allowed.
    let s = Server::start(&[], &[("BONESET_MAX_VOLUME_VOXELS", "140799")]);
    let c = client();

    let noise: Parts = vec![("labels.nii.gz".into(), file(&vol, "labels.nii.gz"))];
    let p = problem(upload(&c, &s, None, &noise).await, 422).await;
    assert_eq!(p["fault"], "limit_exceeded", "{p}");
    assert_eq!(p["limit"]["name"], "max_volume_voxels", "{p}");
    assert_eq!(p["part"], "labels.nii.gz", "{p}");

    let s = Server::start(&[], &[]);
    let p = problem(upload(&c, &s, None, &noise).await, 422).await;
    assert_eq!(p["fault"], "noise_label", "{p}");
    assert_eq!(p["label"], 3, "{p}");
    assert_eq!(p["fragment"], "label-3", "{p}");
    assert_eq!(p["part"], "labels.nii.gz", "{p}");

    let overlap: Parts = vec![("overlap.dcm".into(), file(&seg, "overlap.dcm"))];
    let p = problem(upload(&c, &s, None, &overlap).await, 422).await;
    assert_eq!(
        (&p["fault"], &p["volume_fault"]),
        (&json!("bad_volume"), &json!("overlapping_segments")),
        "{p}"
    );
    assert_eq!(p["part"], "overlap.dcm", "{p}");
    let missing: Parts = vec![("m.dcm".into(), file(&seg, "missing_frame.dcm"))];
    let p = problem(upload(&c, &s, None, &missing).await, 422).await;
    assert_eq!(p["volume_fault"], "missing_frames", "{p}");
    // Nothing of the refused uploads was kept.
    let (_, list) = get_json(&c, &s, None, "/v1/cases").await;
    assert_eq!(list["items"], json!([]), "{list}");
}

/// The result says which frame the transforms are in: for uploaded meshes their own
/// coordinates, with the study's Frame of Reference UID when case.json gives one.
#[tokio::test]
async fn the_result_states_the_frame_of_its_transforms() {
    let s = Server::start(&[], &[]);
    let c = client();
    let mut parts = phantom_case(3);
    let mut m: Value = serde_json::from_slice(&parts[0].1).unwrap();
    m["study"] = json!({"frame_of_reference_uid": "1.2.826.0.1.3680043.10.1066.77.2"});
    parts[0].1 = serde_json::to_vec(&m).unwrap();
    let case = upload_ok(&c, &s, None, &parts).await;
    let j = job_ok(&c, &s, None, &case).await;
    let id = j["id"].as_str().unwrap();
    let done = wait_job(&c, &s, None, id, Duration::from_secs(600), terminal).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let (_, r) = get_json(&c, &s, None, &format!("/v1/jobs/{id}/result")).await;
    assert_eq!(
        r["frame"],
        json!({"source": "meshes", "axes": "unspecified", "units": "mm",
               "frame_of_reference_uid": "1.2.826.0.1.3680043.10.1066.77.2"}),
        "{}",
        r["frame"]
    );
}
