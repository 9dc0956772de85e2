//! Hostile requests against a production server with two tenants: no key, a wrong key,
//! another tenant's key and ids, path traversal in part and mesh names, huge and malformed
//! numbers, deeply nested JSON, a million-point fracture line, a billion-triangle STL header
//! and more. Each must be a 4xx problem document; no panic; nothing stored.

mod common;
mod hardening;

use common::*;
use hardening::*;
use serde_json::{json, Value};
use std::io::{Read, Write};

const A: &str = "key-alpha-hardening-0123456789abcdef";
const B: &str = "key-beta-hardening-0123456789abcdef0";

/// One hostile request and the status it must get.
struct Case {
    name: String,
    want: u16,
    req: reqwest::RequestBuilder,
}

fn with_part(parts: &Parts, name: &str, bytes: Vec<u8>) -> Parts {
    let mut p: Parts = parts.iter().filter(|(n, _)| n != name).cloned().collect();
    p.push((name.to_string(), bytes));
    p
}

/// The tiny case with its manifest edited.
fn edited(edit: impl Fn(&mut Value)) -> Parts {
    let mut parts = tiny_case();
    let mut m: Value = serde_json::from_slice(&parts[0].1).unwrap();
    edit(&mut m);
    parts[0].1 = serde_json::to_vec(&m).unwrap();
    parts
}

/// The tiny case with the manifest text replaced (for JSON serde_json would not write).
fn raw_manifest(text: String) -> Parts {
    let mut parts = tiny_case();
    parts[0].1 = text.into_bytes();
    parts
}

fn nested(depth: usize) -> String {
    "[".repeat(depth) + &"]".repeat(depth)
}

/// A raw HTTP/1.1 exchange: the status line and the content type of the answer.
fn raw_http(base: &str, request: &str) -> (u16, String, String) {
    let addr = base.trim_start_matches("http://");
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(10)))
        .unwrap();
    s.write_all(request.as_bytes()).unwrap();
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out).to_string();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let ct = text
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-type:")
                .map(|v| v.trim().to_string())
        })
        .unwrap_or_default();
    (status, ct, text)
}

#[tokio::test]
async fn hostile_requests_are_4xx_problems_and_store_nothing() {
    let keys = format!("alpha:{},beta:{}", key_hash(A), key_hash(B));
    let s = Server::start(
        &["--mode", "production", "--concurrent-jobs", "0"],
        &[("BONESET_API_KEYS", &keys)],
    );
    let c = client();
    let case = upload_ok(&c, &s, Some(A), &tiny_case()).await;
    let job = job_ok(&c, &s, Some(A), &case).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let before = inspect(&s.data).await;
    let url = |p: &str| s.url(p);
    let mut cases: Vec<Case> = Vec::new();
    let mut add = |name: &str, want: u16, req: reqwest::RequestBuilder| {
        cases.push(Case {
            name: name.to_string(),
            want,
            req,
        })
    };

    // Authentication: every endpoint of the API, without a key and with bad ones.
    type Make<'a> = Box<dyn Fn() -> reqwest::RequestBuilder + 'a>;
    let endpoints: Vec<Make> = vec![
        Box::new(|| c.get(url(&format!("/v1/cases/{case}")))),
        Box::new(|| c.delete(url(&format!("/v1/cases/{case}")))),
        Box::new(|| c.post(url("/v1/cases")).multipart(multipart(&tiny_case()))),
        Box::new(|| c.post(url("/v1/jobs")).json(&json!({"case_id": case}))),
        Box::new(|| c.get(url(&format!("/v1/jobs/{job}")))),
        Box::new(|| c.delete(url(&format!("/v1/jobs/{job}")))),
        Box::new(|| c.post(url(&format!("/v1/jobs/{job}/cancel")))),
        Box::new(|| c.get(url(&format!("/v1/jobs/{job}/events")))),
        Box::new(|| c.get(url(&format!("/v1/jobs/{job}/result")))),
        Box::new(|| c.get(url(&format!("/v1/jobs/{job}/solutions/1/scene.glb")))),
    ];
    for (i, e) in endpoints.iter().enumerate() {
        add(&format!("no key #{i}"), 401, e());
        add(
            &format!("wrong key #{i}"),
            401,
            e().bearer_auth("not-a-key"),
        );
        add(
            &format!("key with a suffix #{i}"),
            401,
            e().bearer_auth(format!("{A}x")),
        );
        add(
            &format!("Basic instead of Bearer #{i}"),
            401,
            e().header("authorization", format!("Basic {A}")),
        );
        add(
            &format!("empty bearer #{i}"),
            401,
            e().header("authorization", "Bearer "),
        );
    }
    add(
        "16 kB key",
        401,
        c.get(url(&format!("/v1/jobs/{job}")))
            .bearer_auth("k".repeat(16 * 1024)),
    );
    // Another tenant's key on alpha's case and job: 404, as if they did not exist.
    for (name, req) in [
        (
            "other tenant: case",
            c.get(url(&format!("/v1/cases/{case}"))),
        ),
        (
            "other tenant: delete case",
            c.delete(url(&format!("/v1/cases/{case}"))),
        ),
        ("other tenant: job", c.get(url(&format!("/v1/jobs/{job}")))),
        (
            "other tenant: delete job",
            c.delete(url(&format!("/v1/jobs/{job}"))),
        ),
        (
            "other tenant: cancel",
            c.post(url(&format!("/v1/jobs/{job}/cancel"))),
        ),
        (
            "other tenant: events",
            c.get(url(&format!("/v1/jobs/{job}/events"))),
        ),
        (
            "other tenant: result",
            c.get(url(&format!("/v1/jobs/{job}/result"))),
        ),
        (
            "other tenant: scene",
            c.get(url(&format!("/v1/jobs/{job}/solutions/1/scene.glb"))),
        ),
    ] {
        add(name, 404, req.bearer_auth(B));
    }
    add(
        "other tenant's case in a job",
        404,
        c.post(url("/v1/jobs"))
            .bearer_auth(B)
            .json(&json!({"case_id": case})),
    );
    // Guessed and hostile ids.
    for (i, (id, want)) in [
        ("job_00000000000000000000000000000000", 404),
        ("..%2F..%2Fboneset.sqlite3", 404),
        ("%2e%2e%2f%2e%2e%2fetc%2fpasswd", 404),
        ("x'%20OR%20'1'%3D'1", 404),
        ("%00", 404),
        // Not UTF-8 once decoded: malformed, before any lookup.
        ("%C3%28", 400),
    ]
    .into_iter()
    .enumerate()
    {
        add(
            &format!("hostile job id #{i}"),
            want,
            c.get(url(&format!("/v1/jobs/{id}"))).bearer_auth(A),
        );
        add(
            &format!("hostile case id #{i}"),
            want,
            c.get(url(&format!("/v1/cases/{id}"))).bearer_auth(A),
        );
    }
    add(
        "10 000-character id",
        404,
        c.get(url(&format!("/v1/jobs/{}", "j".repeat(10_000))))
            .bearer_auth(A),
    );
    add(
        "huge solution rank",
        409,
        c.get(url(&format!(
            "/v1/jobs/{job}/solutions/99999999999999999999999999/scene.glb"
        )))
        .bearer_auth(A),
    );

    // Uploads: path traversal in part and mesh names.
    let ok = tiny_case();
    let stl = ok[1].1.clone();
    for name in [
        "../a.stl",
        "..\\a.stl",
        "/etc/a.stl",
        "sub/../../a.stl",
        "C:a.stl",
        ".hidden.stl",
        "a.stl\u{0}.ply",
        "a.stl\r\nx: y",
        "a.exe",
        &"n".repeat(300),
    ] {
        // Control characters break the part's header itself: malformed multipart.
        let want = if name.chars().any(char::is_control) {
            400
        } else {
            422
        };
        add(
            &format!("part name {:?}", name.escape_debug().to_string()),
            want,
            c.post(url("/v1/cases"))
                .bearer_auth(A)
                .multipart(multipart(&with_part(&ok, name, stl.clone()))),
        );
        let owned = name.to_string();
        let parts = edited(move |m| m["fragments"][0]["mesh"] = json!(owned.clone()));
        add(
            &format!("manifest mesh name {:?}", name.escape_debug().to_string()),
            422,
            c.post(url("/v1/cases"))
                .bearer_auth(A)
                .multipart(multipart(&parts)),
        );
    }
    // Huge and malformed numbers.
    let point = |v: &str| {
        let m = String::from_utf8(tiny_case()[0].1.clone()).unwrap();
        // The first coordinate of the first line point, textually replaced.
        let at = m.find("\"points\":[[").unwrap() + "\"points\":[[".len();
        let end = at + m[at..].find(',').unwrap();
        raw_manifest(format!("{}{v}{}", &m[..at], &m[end..]))
    };
    for v in [
        "1e400",
        "-1e400",
        "1e308",
        "NaN",
        "Infinity",
        "0x10",
        "1.0e",
        "+1",
        "--1",
        "1e99999999999999999999",
        "123456789012345678901234567890123456789012345678901234567890",
        "\"1\"",
        "null",
    ] {
        add(
            &format!("line coordinate {v}"),
            422,
            c.post(url("/v1/cases"))
                .bearer_auth(A)
                .multipart(multipart(&point(v))),
        );
    }
    for v in [
        json!(-1),
        json!(1.5),
        json!(1e300),
        json!(u64::MAX),
        json!("20"),
        json!(null),
        json!([20]),
    ] {
        let v2 = v.clone();
        add(
            &format!("manifest b_max {v}"),
            422,
            c.post(url("/v1/cases"))
                .bearer_auth(A)
                .multipart(multipart(&edited(move |m| {
                    m["parameters"] = json!({ "b_max": v2.clone() })
                }))),
        );
        add(
            &format!("job b_max {v}"),
            422,
            c.post(url("/v1/jobs"))
                .bearer_auth(A)
                .json(&json!({"case_id": case, "parameters": {"b_max": v}})),
        );
    }
    for body in [
        format!("{{\"case_id\": \"{case}\", \"parameters\": {{\"b_max\": 1e400}}}}"),
        format!("{{\"case_id\": \"{case}\", \"parameters\": {{\"r_fl\": 18446744073709551616}}}}"),
        format!("{{\"case_id\": \"{case}\", \"parameters\": {{\"scales\": [1e999]}}}}"),
    ] {
        let want = if body.contains("1e400") || body.contains("1e999") {
            400
        } else {
            422
        };
        add(
            &format!("job body {}", &body[body.len() - 30..]),
            want,
            c.post(url("/v1/jobs"))
                .bearer_auth(A)
                .header("content-type", "application/json")
                .body(body),
        );
    }
    // Deeply nested JSON, in the job body and in the manifest.
    for depth in [200, 100_000] {
        add(
            &format!("job body nested {depth} deep"),
            400,
            c.post(url("/v1/jobs"))
                .bearer_auth(A)
                .header("content-type", "application/json")
                .body(nested(depth)),
        );
        add(
            &format!("job parameters nested {depth} deep"),
            400,
            c.post(url("/v1/jobs"))
                .bearer_auth(A)
                .header("content-type", "application/json")
                .body(format!(
                    "{{\"case_id\": \"{case}\", \"parameters\": {{\"x\": {}}}}}",
                    nested(depth)
                )),
        );
        let m = String::from_utf8(tiny_case()[0].1.clone()).unwrap();
        add(
            &format!("manifest nested {depth} deep"),
            422,
            c.post(url("/v1/cases"))
                .bearer_auth(A)
                .multipart(multipart(&raw_manifest(m.replacen(
                    "{",
                    &format!("{{\"deep\": {}, ", nested(depth)),
                    1,
                )))),
        );
    }
    // A million-point fracture line (15 MB of JSON).
    let million: Vec<[f64; 3]> = (0..1_000_000)
        .map(|i| [(i % 20) as f64, ((i / 20) % 20) as f64, 10.0])
        .collect();
    let parts = edited(move |m| m["fragments"][0]["fracture_lines"][0]["points"] = json!(million));
    add(
        "a million-point fracture line",
        422,
        c.post(url("/v1/cases"))
            .bearer_auth(A)
            .multipart(multipart(&parts)),
    );
    // Mesh headers that promise far more than they hold.
    let mut billion = vec![0u8; 80];
    billion.extend_from_slice(&1_000_000_000u32.to_le_bytes());
    billion.extend_from_slice(&stl[84..84 + 50]);
    let mut max = billion.clone();
    max[80..84].copy_from_slice(&u32::MAX.to_le_bytes());
    let ply_huge = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\nproperty float z\nelement face 999999999999999999999\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
    let ply_list = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uint int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n4294967295 0 1 2\n".to_vec();
    let obj_index = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n".to_vec();
    let obj_neg = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -9223372036854775808\n".to_vec();
    for (name, part, bytes) in [
        ("a billion-triangle STL header", "a.stl", billion),
        ("a u32::MAX-triangle STL header", "a.stl", max),
        ("a PLY header of 4e9 vertices", "b.ply", ply_huge),
        ("a PLY face list of 4e9 indices", "b.ply", ply_list),
        ("an OBJ index past u64", "a.stl", obj_index.clone()),
        ("an OBJ index of i64::MIN", "a.stl", obj_neg.clone()),
    ] {
        let mut parts = with_part(&ok, part, bytes);
        if name.contains("OBJ") {
            parts = edited(|m| m["fragments"][0]["mesh"] = json!("a.obj"));
            parts.retain(|(n, _)| n != "a.stl");
            parts.push((
                "a.obj".into(),
                if name.contains("MIN") {
                    obj_neg.clone()
                } else {
                    obj_index.clone()
                },
            ));
        }
        add(
            name,
            422,
            c.post(url("/v1/cases"))
                .bearer_auth(A)
                .multipart(multipart(&parts)),
        );
    }
    // Multipart oddities.
    let mut many = tiny_case();
    for i in 0..5000 {
        many.push((format!("extra{i}.stl"), b"x".to_vec()));
    }
    add(
        "5000 extra parts",
        422,
        c.post(url("/v1/cases"))
            .bearer_auth(A)
            .multipart(multipart(&many)),
    );
    add(
        "multipart without a boundary",
        415,
        c.post(url("/v1/cases"))
            .bearer_auth(A)
            .header("content-type", "multipart/form-data")
            .body("--x\r\n\r\n"),
    );
    add(
        "multipart that never closes",
        400,
        c.post(url("/v1/cases"))
            .bearer_auth(A)
            .header("content-type", "multipart/form-data; boundary=x")
            .body("--x\r\nContent-Disposition: form-data; name=\"manifest\"\r\n\r\n{"),
    );
    add(
        "a 10 kB idempotency key",
        400,
        c.post(url("/v1/jobs"))
            .bearer_auth(A)
            .header("idempotency-key", "k".repeat(10_000))
            .json(&json!({"case_id": case})),
    );
    for hook in [
        "http://169.254.169.254/latest/meta-data/",
        "http://[::1]:8080/",
        "http://127.1/",
        "http://0x7f000001/",
        "file:///etc/passwd",
        "http://user:pw@example.org/",
    ] {
        add(
            &format!("webhook {hook}"),
            422,
            c.post(url("/v1/jobs")).bearer_auth(A).json(
                &json!({"case_id": case, "webhook": {"url": hook, "secret": "0123456789abcdef"}}),
            ),
        );
    }

    let total = cases.len();
    let mut failures = Vec::new();
    let mut by_status = std::collections::BTreeMap::<u16, usize>::new();
    for case in cases {
        let r = case.req.send().await;
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                failures.push(format!("{}: no answer ({e})", case.name));
                continue;
            }
        };
        let status = r.status().as_u16();
        let ct = r
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        let body: Value =
            serde_json::from_slice(&r.bytes().await.unwrap_or_default()).unwrap_or(Value::Null);
        *by_status.entry(status).or_default() += 1;
        let doc_ok = ct == "application/problem+json"
            && body["status"] == status
            && body["type"]
                .as_str()
                .is_some_and(|t| t.starts_with("urn:boneset:problem:"))
            && body["detail"].as_str().is_some_and(|d| !d.is_empty());
        if status != case.want || !doc_ok {
            failures.push(format!(
                "{}: {status} {ct}, expected {} problem -- {body}",
                case.name, case.want
            ));
        }
    }
    // Below axum: hyper refuses what is not HTTP; the answer must still be a 4xx.
    let host = s.base.trim_start_matches("http://").to_string();
    let mut raw_4xx = 0;
    for (name, req) in [
        (
            "Content-Length past u64",
            format!("POST /v1/cases HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {A}\r\nContent-Length: 99999999999999999999\r\n\r\n"),
        ),
        (
            "Content-Length of a terabyte",
            format!("POST /v1/cases HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {A}\r\nContent-Type: multipart/form-data; boundary=x\r\nContent-Length: 1000000000000\r\nConnection: close\r\n\r\n--x"),
        ),
        (
            "two Content-Lengths",
            format!("POST /v1/jobs HTTP/1.1\r\nHost: {host}\r\nContent-Length: 2\r\nContent-Length: 3\r\n\r\n{{}}"),
        ),
    ] {
        let (status, ct, text) = raw_http(&s.base, &req);
        if !(400..500).contains(&status) {
            failures.push(format!("{name}: {status}: {text}"));
        } else {
            raw_4xx += 1;
            println!("{name}: {status} {}", if ct.is_empty() { "(hyper, no body)" } else { &ct });
        }
    }
    assert_eq!(
        get_json(&c, &s, None, "/healthz").await.0,
        200,
        "still alive"
    );
    let after = inspect(&s.data).await;
    println!(
        "hostile requests: {total} through the API + {raw_4xx} raw, by status {by_status:?}; {} mishandled",
        failures.len()
    );
    assert!(after.problems.is_empty(), "{:#?}", after.problems);
    assert_eq!(after.cases, before.cases, "an upload was stored");
    assert_eq!(after.jobs, before.jobs, "a job was stored or changed");
    assert_eq!(after.blobs, before.blobs, "a blob was stored");
    assert!(!s.log_text().contains("panicked"), "a panic in the log");
    assert!(
        !s.log_text().contains(A) && !s.log_text().contains(B),
        "a key in the log"
    );
    assert!(
        failures.is_empty(),
        "{} of {total} hostile requests mishandled:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// A refused multipart body may be unread: the answer closes the connection, so a client
/// reusing it does not lose its next request to the server's close (it did, now and then).
#[tokio::test]
async fn a_refused_upload_closes_its_connection() {
    let s = Server::start(&["--concurrent-jobs", "0"], &[]);
    let c = client();
    let bad =
        "--x\r\nContent-Disposition: form-data; name=\"a\u{1}.stl\"\r\n\r\nsolid\r\n--x--\r\n";
    for _ in 0..20 {
        let r = c
            .post(s.url("/v1/cases"))
            .header("content-type", "multipart/form-data; boundary=x")
            .body(format!("{bad}{}", "y".repeat(256 * 1024)))
            .send()
            .await
            .unwrap();
        assert_eq!(
            r.headers().get("connection").map(|v| v.as_bytes()),
            Some(&b"close"[..])
        );
        problem(r, 400).await;
        assert_eq!(get_json(&c, &s, None, "/healthz").await.0, 200);
    }
}
