//! The endpoints for web front ends against the real server (production mode, two tenants):
//! reduced models (STL, PLY, per fragment and whole), clinical measures, the interactive
//! adjustment (discarded and saved as a new solution), and tenant isolation of all of them.

mod common;

use boneset_engine::geometry::from_rows;
use boneset_engine::Mesh;
use common::*;
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::time::Duration;

const A: &str = "key-alpha-0123456789abcdef0123456789";
const B: &str = "key-beta-0123456789abcdef01234567890";

fn two_tenants() -> Server {
    let keys = format!("alpha:{},beta:{}", key_hash(A), key_hash(B));
    Server::start(&["--mode", "production"], &[("BONESET_API_KEYS", &keys)])
}

fn bounds(m: &Mesh) -> (Point3<f64>, Point3<f64>) {
    m.vertices.iter().fold(
        (
            Point3::from([f64::INFINITY; 3]),
            Point3::from([f64::NEG_INFINITY; 3]),
        ),
        |(lo, hi), p| (lo.inf(p), hi.sup(p)),
    )
}

async fn get(c: &reqwest::Client, s: &Server, key: &str, path: &str) -> reqwest::Response {
    c.get(s.url(path)).bearer_auth(key).send().await.unwrap()
}

async fn post(
    c: &reqwest::Client,
    s: &Server,
    key: &str,
    path: &str,
    body: &Value,
) -> reqwest::Response {
    c.post(s.url(path))
        .bearer_auth(key)
        .json(body)
        .send()
        .await
        .unwrap()
}

#[tokio::test]
async fn reduced_models_measures_and_adjustments() {
    let s = two_tenants();
    let c = client();
    let parts = phantom_case(5);
    let case_id = upload_ok(&c, &s, Some(A), &parts).await;
    let job = job_ok(&c, &s, Some(A), &case_id).await;
    let id = job["id"].as_str().unwrap().to_string();
    let done = wait_job(&c, &s, Some(A), &id, Duration::from_secs(120), terminal).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let (_, result) = get_json(&c, &s, Some(A), &format!("/v1/jobs/{id}/result")).await;
    let solutions = result["solutions"].as_array().unwrap().len();
    let reference = result["reference_fragment"].as_str().unwrap().to_string();
    let transforms: BTreeMap<String, [[f64; 4]; 4]> =
        serde_json::from_value(result["solutions"][0]["transforms"].clone()).unwrap();

    // The uploaded meshes, to check the downloads against.
    let manifest = parts.iter().find(|p| p.0 == "manifest").unwrap().1.clone();
    let files: BTreeMap<String, Vec<u8>> = parts
        .iter()
        .filter(|p| p.0 != "manifest")
        .cloned()
        .collect();
    let case = boneset_io::build_case(&manifest, &files, &Default::default())
        .unwrap()
        .case;
    let limits = boneset_io::Limits::default();

    // The whole model as binary STL: exact length, a filename, every fragment's triangles.
    let r = get(&c, &s, A, &format!("/v1/jobs/{id}/solutions/1/model.stl")).await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "model/stl");
    assert_eq!(
        r.headers()["content-disposition"],
        format!("attachment; filename=\"{id}-solution-1-model.stl\"").as_str()
    );
    let etag = r.headers()["etag"].to_str().unwrap().to_string();
    let length: u64 = r.headers()["content-length"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    let bytes = r.bytes().await.unwrap();
    assert_eq!(bytes.len() as u64, length);
    let triangles: usize = case
        .fragments
        .iter()
        .filter(|f| transforms.contains_key(&f.id))
        .map(|f| f.mesh.triangles.len())
        .sum();
    assert_eq!(length, 84 + 50 * triangles as u64);
    let model = boneset_io::read_mesh("model.stl", &bytes, &limits).unwrap();
    assert_eq!(model.triangles.len(), triangles);
    // Revalidation costs nothing and answers 304.
    let r = c
        .get(s.url(&format!("/v1/jobs/{id}/solutions/1/model.stl")))
        .bearer_auth(A)
        .header("If-None-Match", &etag)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 304);

    // Each fragment, STL and PLY: its uploaded mesh moved by the solution's transform.
    for f in case
        .fragments
        .iter()
        .filter(|f| transforms.contains_key(&f.id))
    {
        let t = from_rows(&transforms[&f.id]);
        let expected = Mesh {
            vertices: f.mesh.vertices.iter().map(|p| t * p).collect(),
            triangles: f.mesh.triangles.clone(),
        };
        let (lo, hi) = bounds(&expected);
        for ext in ["stl", "ply"] {
            let path = format!("/v1/jobs/{id}/solutions/1/fragments/{}/mesh.{ext}", f.id);
            let r = get(&c, &s, A, &path).await;
            assert_eq!(r.status(), 200, "{path}");
            assert_eq!(
                r.headers()["content-disposition"],
                format!("attachment; filename=\"{id}-solution-1-{}.{ext}\"", f.id).as_str()
            );
            let bytes = r.bytes().await.unwrap();
            let got = boneset_io::read_mesh(&format!("x.{ext}"), &bytes, &limits).unwrap();
            assert_eq!(got.triangles.len(), expected.triangles.len(), "{path}");
            let (glo, ghi) = bounds(&got);
            assert!(
                (glo - lo).norm() < 1e-3 && (ghi - hi).norm() < 1e-3,
                "{path}: bounds {glo:?}..{ghi:?}, expected {lo:?}..{hi:?}"
            );
        }
    }
    let r = get(&c, &s, A, &format!("/v1/jobs/{id}/solutions/1/model.ply")).await;
    assert_eq!(r.status(), 200);
    let ply = boneset_io::read_mesh("m.ply", &r.bytes().await.unwrap(), &limits).unwrap();
    assert_eq!(ply.triangles.len(), triangles);
    let p = problem(
        get(
            &c,
            &s,
            A,
            &format!("/v1/jobs/{id}/solutions/1/fragments/nope/mesh.stl"),
        )
        .await,
        404,
    )
    .await;
    assert!(p["detail"].as_str().unwrap().contains(&reference), "{p}");
    problem(
        get(&c, &s, A, &format!("/v1/jobs/{id}/solutions/99/model.stl")).await,
        404,
    )
    .await;

    // Clinical measures: the phantom has a head and a shaft that stops short of the elbow
    // (no retroversion, and the answer says why); the tuberosity height needs a fragment
    // named `greater_tuberosity`.
    let (st, m) = get_json(
        &c,
        &s,
        Some(A),
        &format!("/v1/jobs/{id}/solutions/1/measures"),
    )
    .await;
    assert_eq!(st, 200, "{m}");
    let nsa = m["head_shaft_angle_deg"]["value"]
        .as_f64()
        .expect("defined");
    assert!((90.0..180.0).contains(&nsa), "{m}");
    assert!(m["head_retroversion_deg"]["value"].is_null());
    assert!(m["head_retroversion_deg"]["undefined_reason"]
        .as_str()
        .unwrap()
        .contains("elbow"));
    let named_gt = m["roles"]
        .as_object()
        .unwrap()
        .values()
        .any(|r| r == "greater_tuberosity");
    let height = &m["head_height_above_greater_tuberosity_mm"];
    assert_eq!(height["value"].is_number(), named_gt, "{m}");
    assert_eq!(m["roles"][&reference], "shaft");
    for f in transforms.keys() {
        assert!(
            m["displacement"][f]["translation_mm"].as_f64().is_some(),
            "{m}"
        );
    }

    // Adjust: nudge one fragment 2 mm; discarded, nothing changes.
    let moved = transforms
        .keys()
        .find(|k| **k != reference)
        .unwrap()
        .clone();
    let nudge = Translation3::new(2.0, 0.0, 0.0)
        * UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.02));
    let edited = boneset_engine::geometry::to_rows(&(nudge * from_rows(&transforms[&moved])));
    let body = json!({"transforms": {moved.clone(): edited}});
    let path = format!("/v1/jobs/{id}/solutions/1/adjust");
    let r = post(&c, &s, A, &path, &body).await;
    assert_eq!(r.status(), 200);
    let a: Value = r.json().await.unwrap();
    assert_eq!(a["saved"], false);
    assert_eq!(a["solution"]["origin"]["from_rank"], 1);
    assert!(a["solution"]["frem"].as_f64().unwrap() < 2.0, "{a}");
    assert!(!a["contacts"].as_array().unwrap().is_empty(), "{a}");
    assert_eq!(a["uncertainty"][&reference]["locked"], true);
    assert!(a["measures"]["head_shaft_angle_deg"]["value"].is_number());
    let back =
        from_rows(&serde_json::from_value(a["solution"]["transforms"][&moved].clone()).unwrap());
    let orig = from_rows(&transforms[&moved]);
    assert!(
        (back.inverse() * orig).translation.vector.norm() < 1.0,
        "snapped back near the solution"
    );
    let r = get(&c, &s, A, &format!("/v1/jobs/{id}/result")).await;
    let (_, again) = (
        r.headers()["etag"].clone(),
        r.json::<Value>().await.unwrap(),
    );
    assert_eq!(again["solutions"].as_array().unwrap().len(), solutions);

    // Saved: a new solution ranked last, with its origin, served like the others.
    let body =
        json!({"transforms": {moved.clone(): edited}, "locked": [moved.clone()], "save": true});
    let r = post(&c, &s, A, &path, &body).await;
    assert_eq!(r.status(), 200);
    let a: Value = r.json().await.unwrap();
    assert_eq!(a["saved"], true);
    let rank = a["solution"]["rank"].as_u64().unwrap() as usize;
    assert_eq!(rank, solutions + 1);
    assert_eq!(a["uncertainty"][&moved]["locked"], true);
    let r = get(&c, &s, A, &format!("/v1/jobs/{id}/result")).await;
    assert_eq!(r.headers()["cache-control"], "private, no-cache");
    let doc: Value = r.json().await.unwrap();
    let saved = &doc["solutions"][solutions];
    assert_eq!(saved["rank"], rank);
    assert_eq!(saved["origin"]["kind"], "adjustment");
    assert_eq!(saved["origin"]["edited"], json!([moved.clone()]));
    let kept: [[f64; 4]; 4] = serde_json::from_value(saved["transforms"][&moved].clone()).unwrap();
    assert!(
        (from_rows(&kept).inverse() * from_rows(&edited))
            .translation
            .vector
            .norm()
            < 1e-9
    );
    for tail in ["scene.glb", "model.stl", "measures"] {
        let r = get(&c, &s, A, &format!("/v1/jobs/{id}/solutions/{rank}/{tail}")).await;
        assert_eq!(r.status(), 200, "{tail}");
    }

    // Refusals name the fragment.
    let p = problem(
        post(
            &c,
            &s,
            A,
            &path,
            &json!({"transforms": {reference.clone(): edited}}),
        )
        .await,
        422,
    )
    .await;
    assert_eq!(p["fragment"], reference.as_str());
    problem(
        post(&c, &s, A, &path, &json!({"locked": ["nope"]})).await,
        422,
    )
    .await;
    problem(post(&c, &s, A, &path, &json!({"rotate": 1})).await, 422).await;

    // The other tenant sees none of it, and cannot save into it.
    for tail in [
        "model.stl",
        "model.ply",
        "measures",
        &format!("fragments/{moved}/mesh.stl"),
        &format!("fragments/{moved}/mesh.ply"),
    ] {
        problem(
            get(&c, &s, B, &format!("/v1/jobs/{id}/solutions/1/{tail}")).await,
            404,
        )
        .await;
    }
    problem(post(&c, &s, B, &path, &json!({"save": true})).await, 404).await;
    let (_, after) = get_json(&c, &s, Some(A), &format!("/v1/jobs/{id}/result")).await;
    assert_eq!(after["solutions"].as_array().unwrap().len(), solutions + 1);
}
