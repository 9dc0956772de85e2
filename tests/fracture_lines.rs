//! Cases without fracture lines through the command line and the HTTP API: `boneset lines`
//! prints what the engine finds, `boneset reconstruct` works on such a case, and
//! `GET /v1/cases/{id}/fracture-lines` returns every fragment's lines (given as given, found
//! ones marked with a confidence) in the uploaded coordinates; a job of such a case lists the
//! lines it found; a fragment with no fracture surface (a sphere) is named, never guessed.

mod common;

use boneset_io::MeshFormat;
use common::*;
use serde_json::{json, Value};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

/// A generated 3-fragment phantom case written to `dir`, with the lines of the fragments
/// `strip` removed from its case.json; returns the case directory.
fn case_without_lines(dir: &Path, seed: u64, strip: &[&str]) -> std::path::PathBuf {
    let spec = boneset_synth::SynthSpec {
        fragments: 3,
        seed,
        ..Default::default()
    };
    let case = boneset_synth::generate(&spec).expect("phantom case");
    case.write(dir).unwrap();
    let case_dir = dir.join(&case.truth.case_dir);
    let path = case_dir.join("case.json");
    let mut m: Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    for f in m["fragments"].as_array_mut().unwrap() {
        let id = f["id"].as_str().unwrap().to_string();
        if strip.is_empty() || strip.contains(&id.as_str()) {
            f.as_object_mut().unwrap().remove("fracture_lines");
        }
    }
    std::fs::write(&path, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    case_dir
}

fn check_found(doc: &Value, fragments: usize) {
    let frags = doc["fragments"].as_array().unwrap();
    assert_eq!(frags.len(), fragments, "{doc}");
    for f in frags {
        assert_eq!(f["source"], "extracted", "{f}");
        assert!(f.get("error").is_none(), "{f}");
        let lines = f["lines"].as_array().unwrap();
        assert!(!lines.is_empty(), "{f}");
        for l in lines {
            let c = l["confidence"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&c), "{l}");
            assert!(l["points"].as_array().unwrap().len() >= 10, "{l}");
        }
    }
}

#[test]
fn cli_lines_then_reconstruct_without_lines() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = case_without_lines(tmp.path(), 31, &[]);
    let out = Command::new(env!("CARGO_BIN_EXE_boneset"))
        .arg("lines")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: Value = serde_json::from_slice(&out.stdout).unwrap();
    check_found(&doc, 3);

    let out = Command::new(env!("CARGO_BIN_EXE_boneset"))
        .arg("reconstruct")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["format"], "boneset-result/1");
    let found = r["found_lines"]
        .as_array()
        .expect("the result lists the found lines");
    assert_eq!(found.len(), 3, "{r}");
    // The result's lines are the ones `boneset lines` printed.
    assert_eq!(found[0]["lines"], doc["fragments"][0]["lines"]);
}

#[tokio::test(flavor = "multi_thread")]
async fn api_proposes_lines_and_runs_a_case_without_them() {
    let s = Server::start(&[], &[]);
    let c = client();
    let tmp = tempfile::tempdir().unwrap();
    // Two fragments without lines, one with: the given one comes back as given.
    let spec_dir = case_without_lines(tmp.path(), 32, &["head", "gt"]);
    let parts = case_dir_parts(&spec_dir);
    let m: Value = serde_json::from_slice(&parts[0].1).unwrap();
    let given: Vec<&Value> = m["fragments"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f.get("fracture_lines").is_some())
        .collect();
    assert_eq!(given.len(), 1, "{m}");
    let id = upload_ok(&c, &s, None, &parts).await;

    let r = c
        .get(s.url(&format!("/v1/cases/{id}/fracture-lines")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let etag = r.headers()["etag"].to_str().unwrap().to_string();
    let doc: Value = r.json().await.unwrap();
    assert_eq!(doc["case_id"], id.as_str());
    let frags = doc["fragments"].as_array().unwrap();
    assert_eq!(frags.len(), 3);
    for f in frags {
        if f["id"] == given[0]["id"] {
            assert_eq!(f["source"], "given", "{f}");
            assert_eq!(
                f["lines"][0]["points"],
                given[0]["fracture_lines"][0]["points"]
            );
            assert!(f["lines"][0].get("confidence").is_none(), "{f}");
        } else {
            assert_eq!(f["source"], "extracted", "{f}");
            assert!(!f["lines"].as_array().unwrap().is_empty(), "{f}");
        }
    }
    let r = c
        .get(s.url(&format!("/v1/cases/{id}/fracture-lines")))
        .header("If-None-Match", &etag)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 304);
    let (st, _) = get_json(&c, &s, None, "/v1/cases/nope/fracture-lines").await;
    assert_eq!(st, 404);

    let job = job_ok(&c, &s, None, &id).await;
    let jid = job["id"].as_str().unwrap();
    let j = wait_job(&c, &s, None, jid, Duration::from_secs(240), terminal).await;
    assert_eq!(j["status"], "succeeded", "{j}");
    let (st, result) = get_json(&c, &s, None, &format!("/v1/jobs/{jid}/result")).await;
    assert_eq!(st, 200);
    let found: Vec<&str> = result["found_lines"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["id"].as_str().unwrap())
        .collect();
    assert_eq!(found.len(), 2, "{found:?}");
    assert!(!found.contains(&given[0]["id"].as_str().unwrap()));
}

/// A closed sphere: no fracture surface.
fn sphere(r: f64, centre: [f64; 3]) -> boneset_engine::Mesh {
    let mut mesh = boneset_engine::Mesh::default();
    let (nu, nv) = (48u32, 24u32);
    mesh.vertices
        .push(nalgebra::Point3::new(centre[0], centre[1], centre[2] + r));
    for j in 1..nv {
        let theta = std::f64::consts::PI * j as f64 / nv as f64;
        for i in 0..nu {
            let phi = 2.0 * std::f64::consts::PI * i as f64 / nu as f64;
            mesh.vertices.push(nalgebra::Point3::new(
                centre[0] + r * theta.sin() * phi.cos(),
                centre[1] + r * theta.sin() * phi.sin(),
                centre[2] + r * theta.cos(),
            ));
        }
    }
    mesh.vertices
        .push(nalgebra::Point3::new(centre[0], centre[1], centre[2] - r));
    let ring = |j: u32, i: u32| 1 + (j - 1) * nu + i % nu;
    let south = 1 + (nv - 1) * nu;
    for i in 0..nu {
        mesh.triangles.push([0, ring(1, i), ring(1, i + 1)]);
        mesh.triangles
            .push([south, ring(nv - 1, i + 1), ring(nv - 1, i)]);
    }
    for j in 1..nv - 1 {
        for i in 0..nu {
            let (a, b, c, d) = (
                ring(j, i),
                ring(j, i + 1),
                ring(j + 1, i),
                ring(j + 1, i + 1),
            );
            mesh.triangles.push([a, c, b]);
            mesh.triangles.push([b, c, d]);
        }
    }
    mesh
}

#[tokio::test(flavor = "multi_thread")]
async fn a_fragment_without_a_fracture_surface_is_named() {
    let s = Server::start(&[], &[]);
    let c = client();
    let a = boneset_io::encode_mesh(&box_mesh([0.0; 3], 20.0), MeshFormat::StlBinary).unwrap();
    let ball =
        boneset_io::encode_mesh(&sphere(20.0, [60.0, 0.0, 0.0]), MeshFormat::StlBinary).unwrap();
    let m = manifest(vec![
        fragment("a", "a.stl", [0.0; 3]),
        json!({"id": "ball", "mesh": "ball.stl"}),
    ]);
    let parts = vec![
        ("manifest".to_string(), serde_json::to_vec(&m).unwrap()),
        ("a.stl".to_string(), a),
        ("ball.stl".to_string(), ball),
    ];
    let id = upload_ok(&c, &s, None, &parts).await;
    let (st, doc) = get_json(&c, &s, None, &format!("/v1/cases/{id}/fracture-lines")).await;
    assert_eq!(st, 200, "{doc}");
    let ball = &doc["fragments"][1];
    assert_eq!(ball["id"], "ball");
    assert!(ball["lines"].as_array().unwrap().is_empty(), "{ball}");
    assert!(
        ball["error"]
            .as_str()
            .unwrap()
            .contains("no fracture surface"),
        "{ball}"
    );
    let job = job_ok(&c, &s, None, &id).await;
    let jid = job["id"].as_str().unwrap();
    let j = wait_job(&c, &s, None, jid, Duration::from_secs(60), terminal).await;
    assert_eq!(j["status"], "failed", "{j}");
    let detail = j["error"]["detail"].as_str().unwrap();
    assert!(
        detail.contains("ball") && detail.contains("no fracture surface"),
        "{j}"
    );
}
