//! Bad uploads and bad job requests: each is answered with the right status and a problem
//! document naming the fault (and the fragment and part where there is one), and none
//! leaves anything behind.

mod common;

use boneset_io::MeshFormat;
use common::*;
use serde_json::{json, Value};

struct Bad {
    name: &'static str,
    parts: Parts,
    status: u16,
    fault: Option<&'static str>,
    fragment: Option<&'static str>,
    part: Option<&'static str>,
}

fn with_manifest(parts: &Parts, m: &Value) -> Parts {
    let mut p = parts.clone();
    p[0].1 = serde_json::to_vec(m).unwrap();
    p
}

fn with_part(parts: &Parts, name: &str, bytes: Vec<u8>) -> Parts {
    let mut p: Parts = parts.iter().filter(|(n, _)| n != name).cloned().collect();
    p.push((name.to_string(), bytes));
    p
}

fn base_manifest() -> Value {
    manifest(vec![
        fragment("a", "a.stl", [0.0; 3]),
        fragment("b", "b.ply", [30.0, 0.0, 0.0]),
    ])
}

fn bad_inputs() -> Vec<Bad> {
    let ok = tiny_case();
    let stl = ok[1].1.clone();
    let ascii = String::from_utf8(
        boneset_io::encode_mesh(&box_mesh([0.0; 3], 20.0), MeshFormat::StlAscii).unwrap(),
    )
    .unwrap();
    let mut m = base_manifest();
    let bad = |name, parts, status, fault, fragment, part| Bad {
        name,
        parts,
        status,
        fault,
        fragment,
        part,
    };
    let mut v = vec![
        bad(
            "truncated binary STL",
            with_part(&ok, "a.stl", stl[..stl.len() - 30].to_vec()),
            422,
            Some("bad_mesh"),
            Some("a"),
            Some("a.stl"),
        ),
        bad(
            "binary garbage",
            with_part(
                &ok,
                "a.stl",
                (0..5000u32).map(|i| (i * 7919 % 251) as u8).collect(),
            ),
            422,
            Some("bad_mesh"),
            Some("a"),
            Some("a.stl"),
        ),
        bad(
            "NaN coordinates",
            with_part(
                &ok,
                "a.stl",
                ascii.replacen("vertex 0", "vertex NaN", 1).into_bytes(),
            ),
            422,
            Some("bad_mesh"),
            Some("a"),
            Some("a.stl"),
        ),
        bad(
            "empty mesh",
            with_part(&ok, "a.stl", b"solid a\nendsolid a\n".to_vec()),
            422,
            Some("bad_mesh"),
            Some("a"),
            Some("a.stl"),
        ),
        bad(
            "mesh not uploaded",
            ok.iter().filter(|(n, _)| n != "b.ply").cloned().collect(),
            422,
            Some("missing_mesh"),
            Some("b"),
            Some("b.ply"),
        ),
        bad(
            "part no fragment names",
            with_part(&ok, "c.obj", b"v 0 0 0\n".to_vec()),
            422,
            Some("extra_part"),
            None,
            Some("c.obj"),
        ),
        bad(
            "no manifest part",
            ok[1..].to_vec(),
            422,
            Some("missing_manifest"),
            None,
            Some("manifest"),
        ),
        bad(
            "manifest not JSON",
            with_part(&ok, "manifest", b"{\"format\": ".to_vec()),
            422,
            Some("bad_manifest"),
            None,
            Some("manifest"),
        ),
        bad(
            "path-like mesh name",
            with_part(&ok, "../x.stl", stl.clone()),
            422,
            Some("bad_part_name"),
            None,
            Some("../x.stl"),
        ),
    ];
    m["fragments"][1]["id"] = json!("a");
    v.push(bad(
        "duplicate ids",
        with_manifest(&ok, &m),
        422,
        Some("duplicate_id"),
        Some("a"),
        Some("manifest"),
    ));
    let mut m = base_manifest();
    m["colour"] = json!("red");
    v.push(bad(
        "unknown key",
        with_manifest(&ok, &m),
        422,
        Some("unknown_key"),
        None,
        Some("manifest"),
    ));
    let mut m = base_manifest();
    m["fragments"][0]["fracture_lines"][0]["points"] = json!([[0, 0, 10], [1, 0, 10], [2, 0, 10]]);
    v.push(bad(
        "line of 3 points",
        with_manifest(&ok, &m),
        422,
        Some("too_few_points"),
        Some("a"),
        Some("manifest"),
    ));
    let mut m = base_manifest();
    m["fragments"][0]["mesh"] = json!("../x.stl");
    v.push(bad(
        "path-like name in manifest",
        with_manifest(&with_part(&ok, "a.stl", stl.clone()), &m),
        422,
        Some("bad_mesh_name"),
        Some("a"),
        Some("manifest"),
    ));
    let mut m = base_manifest();
    m["format"] = json!("boneset-case/9");
    v.push(bad(
        "wrong format",
        with_manifest(&ok, &m),
        422,
        Some("bad_format"),
        None,
        Some("manifest"),
    ));
    let mut m = base_manifest();
    m["units"] = json!("inch");
    v.push(bad(
        "wrong units",
        with_manifest(&ok, &m),
        422,
        Some("bad_units"),
        None,
        Some("manifest"),
    ));
    let mut m = base_manifest();
    m["parameters"] = json!({"bmax": 3});
    v.push(bad(
        "unknown parameter",
        with_manifest(&ok, &m),
        422,
        Some("bad_parameters"),
        None,
        Some("manifest"),
    ));
    let mut m = base_manifest();
    m["fragments"][0]["id"] = json!("a b/c");
    v.push(bad(
        "bad id",
        with_manifest(&ok, &m),
        422,
        Some("bad_id"),
        None,
        Some("manifest"),
    ));
    let mut m = base_manifest();
    m["fragments"][0]["fracture_lines"][0]["points"][3] = json!([1e300, 0, 0]);
    v.push(bad(
        "line point far off the mesh",
        with_manifest(&ok, &m),
        422,
        None,
        Some("a"),
        None,
    ));
    let mut m = base_manifest();
    m["fragments"][0]["fracture_lines"] = json!([]);
    v.push(bad(
        "no fracture lines",
        with_manifest(&ok, &m),
        422,
        Some("no_fracture_lines"),
        Some("a"),
        Some("manifest"),
    ));
    // Server limits: 4 fragments, 1000 triangles, 64 line points, 400 kB bodies.
    let frags: Vec<Value> = (0..5)
        .map(|i| fragment(&format!("f{i}"), &format!("f{i}.stl"), [0.0; 3]))
        .collect();
    let mut five: Parts = vec![(
        "manifest".into(),
        serde_json::to_vec(&manifest(frags)).unwrap(),
    )];
    for i in 0..5 {
        five.push((format!("f{i}.stl"), stl.clone()));
    }
    v.push(bad(
        "too many fragments",
        five,
        422,
        Some("limit_exceeded"),
        None,
        None,
    ));
    let mut big = box_mesh([0.0; 3], 20.0);
    let tri = big.triangles.clone();
    for _ in 0..100 {
        big.triangles.extend_from_slice(&tri);
    }
    v.push(bad(
        "too many triangles",
        with_part(
            &ok,
            "a.stl",
            boneset_io::encode_mesh(&big, MeshFormat::StlBinary).unwrap(),
        ),
        422,
        Some("limit_exceeded"),
        Some("a"),
        Some("a.stl"),
    ));
    let mut m = base_manifest();
    m["fragments"][0]["fracture_lines"][0]["points"] = json!(loop_points([0.0; 3], 20.0, 80));
    v.push(bad(
        "too many line points",
        with_manifest(&ok, &m),
        422,
        Some("limit_exceeded"),
        None,
        None,
    ));
    v.push(bad(
        "oversized body",
        with_part(&ok, "a.stl", vec![0u8; 600_000]),
        413,
        None,
        None,
        None,
    ));
    v
}

#[tokio::test]
async fn bad_uploads_are_problems_and_leave_nothing_behind() {
    let s = Server::start(
        &[
            "--max-fragments",
            "4",
            "--max-triangles",
            "1000",
            "--max-line-points",
            "64",
            "--max-body-bytes",
            "400000",
        ],
        &[],
    );
    let c = client();
    let mut failures = Vec::new();
    let cases = bad_inputs();
    assert!(cases.len() >= 15);
    for b in &cases {
        let r = upload(&c, &s, None, &b.parts).await;
        let status = r.status().as_u16();
        let ct = r
            .headers()
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string())
            .unwrap_or_default();
        let body: Value = serde_json::from_str(&r.text().await.unwrap()).unwrap_or(Value::Null);
        let mut why = Vec::new();
        if status != b.status {
            why.push(format!("status {status}, expected {}", b.status));
        }
        if ct != "application/problem+json" {
            why.push(format!("content-type {ct}"));
        }
        if body["detail"].as_str().unwrap_or("").is_empty() || body["status"] != b.status {
            why.push("no detail/status".into());
        }
        for (k, want) in [
            ("fault", b.fault),
            ("fragment", b.fragment),
            ("part", b.part),
        ] {
            if let Some(w) = want {
                if body[k] != w {
                    why.push(format!("{k} = {}, expected {w}", body[k]));
                }
            }
        }
        let (_, metrics) = get_json(&c, &s, None, "/metrics").await;
        if !metrics
            .as_str()
            .unwrap_or("")
            .contains("\nboneset_cases 0\n")
            || s.blob_count() != 0
        {
            why.push("something was stored".into());
        }
        if !why.is_empty() {
            failures.push(format!("{}: {} -- {body}", b.name, why.join("; ")));
        }
    }
    // A good upload still works after all that, and is the only thing stored.
    upload_ok(&c, &s, None, &tiny_case()).await;
    let (_, metrics) = get_json(&c, &s, None, "/metrics").await;
    assert!(metrics.as_str().unwrap().contains("\nboneset_cases 1\n"));
    assert!(
        failures.is_empty(),
        "{} of {} bad inputs mishandled:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
}

#[tokio::test]
async fn upload_that_is_not_multipart_is_415() {
    let s = Server::start(&[], &[]);
    let c = client();
    let r = c
        .post(s.url("/v1/cases"))
        .header("content-type", "text/plain")
        .body("{\"manifest\": {}}")
        .send()
        .await
        .unwrap();
    problem(r, 415).await;
    // JSON is the request to pull a SEG from the archive: anything else in it is refused.
    let r = c
        .post(s.url("/v1/cases"))
        .json(&json!({"manifest": {}}))
        .send()
        .await
        .unwrap();
    let p = problem(r, 422).await;
    assert_eq!(p["field"], "dicomweb", "{p}");
    assert_eq!(s.blob_count(), 0);
}

#[tokio::test]
async fn bad_job_requests_are_problems() {
    let s = Server::start(&[], &[]);
    let c = client();
    let case = upload_ok(&c, &s, None, &tiny_case()).await;
    let post = |body: &'static str, ct: &'static str| {
        let c = c.clone();
        let url = s.url("/v1/jobs");
        async move {
            c.post(url)
                .header("content-type", ct)
                .body(body)
                .send()
                .await
                .unwrap()
        }
    };
    let p = problem(post("{\"case_id\": ", "application/json").await, 400).await;
    assert_eq!(p["type"], "urn:boneset:problem:malformed-request");
    problem(post("{}", "text/plain").await, 415).await;
    // A body must be an object: serde's structs would also take an array of their fields.
    for body in ["[]", "[\"case_nope\"]", "3"] {
        let p = problem(post(body, "application/json").await, 422).await;
        assert!(
            p["detail"].as_str().unwrap().contains("JSON object"),
            "{body}: {p}"
        );
    }
    let p = problem(
        create_job(&c, &s, None, &json!({"case_id": case, "colour": 1}), None).await,
        422,
    )
    .await;
    assert!(p["detail"].as_str().unwrap().contains("colour"), "{p}");
    let p = problem(
        create_job(
            &c,
            &s,
            None,
            &json!({"case_id": case, "parameters": {"bmax": 1}}),
            None,
        )
        .await,
        422,
    )
    .await;
    assert_eq!(p["field"], "parameters");
    assert!(p["detail"].as_str().unwrap().contains("bmax"), "{p}");
    let p = problem(
        create_job(
            &c,
            &s,
            None,
            &json!({"case_id": case, "parameters": {"b_max": 0}}),
            None,
        )
        .await,
        422,
    )
    .await;
    assert!(p["detail"].as_str().unwrap().contains("b_max"), "{p}");
    let p = problem(
        create_job(&c, &s, None, &json!({"case_id": "case_nope"}), None).await,
        422,
    )
    .await;
    assert_eq!(p["field"], "case_id");
    // Well-formed, but no such case: 404, as GET /v1/cases/{id} would say.
    let unknown = json!({"case_id": "case_0123456789abcdef0123456789abcdef"});
    let p = problem(create_job(&c, &s, None, &unknown, None).await, 404).await;
    assert_eq!(p["field"], "case_id");
    assert_eq!(p["type"], "urn:boneset:problem:not-found");
    let hook = json!({"case_id": case, "webhook": {"url": "http://127.0.0.1:9/x", "secret": "0123456789abcdef"}});
    let p = problem(create_job(&c, &s, None, &hook, None).await, 422).await;
    assert_eq!(p["field"], "webhook.url");
    let short =
        json!({"case_id": case, "webhook": {"url": "https://example.org/x", "secret": "short"}});
    problem(create_job(&c, &s, None, &short, None).await, 422).await;
    problem(
        create_job(
            &c,
            &s,
            None,
            &json!({"case_id": case}),
            Some("bad key with spaces"),
        )
        .await,
        400,
    )
    .await;
    // Nothing was queued by any of them.
    let (_, metrics) = get_json(&c, &s, None, "/metrics").await;
    assert!(
        metrics
            .as_str()
            .unwrap()
            .contains("boneset_jobs{status=\"queued\"} 0"),
        "{metrics}"
    );
}

#[tokio::test]
async fn unknown_routes_and_methods_are_problems() {
    let s = Server::start(&[], &[]);
    let c = client();
    let p = problem(c.get(s.url("/v2/nothing")).send().await.unwrap(), 404).await;
    assert_eq!(p["type"], "urn:boneset:problem:not-found");
    problem(c.put(s.url("/v1/jobs")).send().await.unwrap(), 405).await;
    problem(c.get(s.url("/v1/jobs/job_nope")).send().await.unwrap(), 404).await;
    problem(
        c.get(s.url("/v1/jobs/job_nope/result"))
            .send()
            .await
            .unwrap(),
        404,
    )
    .await;
    problem(
        c.get(s.url("/v1/cases/case_nope")).send().await.unwrap(),
        404,
    )
    .await;
}

#[tokio::test]
async fn uploads_over_the_concurrency_bound_are_503_with_retry_after() {
    let s = Server::start(&["--max-concurrent-uploads", "0"], &[]);
    let c = client();
    let r = upload(&c, &s, None, &tiny_case()).await;
    assert!(r.headers().contains_key("retry-after"));
    let p = problem(r, 503).await;
    assert_eq!(p["type"], "urn:boneset:problem:uploads-busy");
    assert_eq!(s.blob_count(), 0);
}
