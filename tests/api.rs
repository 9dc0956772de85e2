//! The API against the real server: authentication and tenant isolation, idempotent job
//! creation, cancel, queue bounds, SSE for queued and finished jobs, a panicking engine,
//! webhooks, probes and metrics.

mod common;

use common::*;
use serde_json::{json, Value};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

const A: &str = "key-alpha-0123456789abcdef0123456789";
const B: &str = "key-beta-0123456789abcdef01234567890";

fn two_tenants(extra: &[&str]) -> Server {
    let keys = format!("alpha:{},beta:{}", key_hash(A), key_hash(B));
    let mut args = vec!["--mode", "production"];
    args.extend_from_slice(extra);
    Server::start(&args, &[("BONESET_API_KEYS", &keys)])
}

#[test]
fn production_refuses_to_start_without_keys() {
    let out = Command::new(env!("CARGO_BIN_EXE_boneset"))
        .args([
            "serve",
            "--mode",
            "production",
            "--listen",
            "127.0.0.1:0",
            "--data-dir",
        ])
        .arg(tempfile::tempdir().unwrap().path())
        .env_remove("BONESET_API_KEYS")
        .env_remove("BONESET_API_KEYS_FILE")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("API keys"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn development_listens_on_loopback_only() {
    let out = Command::new(env!("CARGO_BIN_EXE_boneset"))
        .args(["serve", "--listen", "0.0.0.0:0", "--data-dir"])
        .arg(tempfile::tempdir().unwrap().path())
        .env_remove("BONESET_MODE")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("loopback"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn plain_keys_are_refused_in_configuration() {
    let out = Command::new(env!("CARGO_BIN_EXE_boneset"))
        .args([
            "serve",
            "--mode",
            "production",
            "--listen",
            "127.0.0.1:0",
            "--data-dir",
        ])
        .arg(tempfile::tempdir().unwrap().path())
        .env("BONESET_API_KEYS", format!("alpha:{A}"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("SHA-256"));
}

#[tokio::test]
async fn tenants_never_see_each_other() {
    let s = two_tenants(&["--concurrent-jobs", "0"]);
    let c = client();
    // No key, a wrong key: 401 with a challenge; probes stay open.
    let r = c.get(s.url("/v1/jobs/x")).send().await.unwrap();
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    problem(r, 401).await;
    problem(
        c.get(s.url("/v1/jobs/x"))
            .bearer_auth("nope")
            .send()
            .await
            .unwrap(),
        401,
    )
    .await;
    problem(upload(&c, &s, None, &tiny_case()).await, 401).await;
    assert_eq!(get_json(&c, &s, None, "/healthz").await.0, 200);

    let case = upload_ok(&c, &s, Some(A), &tiny_case()).await;
    let job = job_ok(&c, &s, Some(A), &case).await;
    let id = job["id"].as_str().unwrap();
    assert_eq!(
        get_json(&c, &s, Some(A), &format!("/v1/cases/{case}"))
            .await
            .0,
        200
    );
    assert_eq!(
        get_json(&c, &s, Some(A), &format!("/v1/jobs/{id}")).await.0,
        200
    );
    for path in [
        format!("/v1/cases/{case}"),
        format!("/v1/jobs/{id}"),
        format!("/v1/jobs/{id}/result"),
        format!("/v1/jobs/{id}/events"),
        format!("/v1/jobs/{id}/solutions/1/scene.glb"),
    ] {
        problem(
            c.get(s.url(&path)).bearer_auth(B).send().await.unwrap(),
            404,
        )
        .await;
    }
    problem(
        c.post(s.url(&format!("/v1/jobs/{id}/cancel")))
            .bearer_auth(B)
            .send()
            .await
            .unwrap(),
        404,
    )
    .await;
    problem(
        c.delete(s.url(&format!("/v1/cases/{case}")))
            .bearer_auth(B)
            .send()
            .await
            .unwrap(),
        404,
    )
    .await;
    let p = problem(
        create_job(&c, &s, Some(B), &json!({"case_id": case}), None).await,
        404,
    )
    .await;
    assert_eq!(p["field"], "case_id");
    // The owner still has everything.
    let (_, j) = get_json(&c, &s, Some(A), &format!("/v1/jobs/{id}")).await;
    assert_eq!(j["status"], "queued");
    assert!(!s.log_text().contains(A), "keys never reach the log");
}

#[tokio::test]
async fn keys_file_configures_tenants() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("keys.json");
    std::fs::write(
        &file,
        json!({"keys": [{"tenant": "alpha", "sha256": key_hash(A)}]}).to_string(),
    )
    .unwrap();
    let s = Server::start(
        &[
            "--mode",
            "production",
            "--api-keys-file",
            file.to_str().unwrap(),
        ],
        &[],
    );
    let c = client();
    upload_ok(&c, &s, Some(A), &tiny_case()).await;
    problem(upload(&c, &s, Some(B), &tiny_case()).await, 401).await;
}

#[tokio::test]
async fn idempotent_retries_replay_the_job() {
    let s = Server::start(&["--concurrent-jobs", "0"], &[]);
    let c = client();
    let case = upload_ok(&c, &s, None, &tiny_case()).await;
    let body = json!({"case_id": case, "parameters": {"b_max": 5}});
    let r1 = create_job(&c, &s, None, &body, Some("retry-1")).await;
    assert_eq!(r1.status(), 202);
    let loc1 = r1.headers()["location"].to_str().unwrap().to_string();
    let j1: Value = r1.json().await.unwrap();
    assert_eq!(loc1, format!("/v1/jobs/{}", j1["id"].as_str().unwrap()));
    // Same key, same body (other key order and spacing): the same job.
    let same = json!({"parameters": {"b_max": 5}, "case_id": case});
    let r2 = create_job(&c, &s, None, &same, Some("retry-1")).await;
    assert_eq!(r2.status(), 202);
    assert_eq!(r2.headers()["location"].to_str().unwrap(), loc1);
    assert_eq!(r2.headers()["idempotent-replayed"], "true");
    let j2: Value = r2.json().await.unwrap();
    assert_eq!(j2["id"], j1["id"]);
    // Same key, another body: 422.
    let p = problem(
        create_job(&c, &s, None, &json!({"case_id": case}), Some("retry-1")).await,
        422,
    )
    .await;
    assert_eq!(p["type"], "urn:boneset:problem:idempotency-key-reused");
    // Another key: another job.
    let j3: Value = create_job(&c, &s, None, &body, Some("retry-2"))
        .await
        .json()
        .await
        .unwrap();
    assert_ne!(j3["id"], j1["id"]);
    let (_, m) = get_json(&c, &s, None, "/metrics").await;
    assert!(
        m.as_str()
            .unwrap()
            .contains("boneset_jobs{status=\"queued\"} 2"),
        "{m}"
    );
}

#[tokio::test]
async fn queued_jobs_cancel_at_once_and_stream_snapshot_then_terminal() {
    let s = Server::start(&["--concurrent-jobs", "0"], &[]);
    let c = client();
    let case = upload_ok(&c, &s, None, &tiny_case()).await;
    let job = job_ok(&c, &s, None, &case).await;
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(job["status"], "queued");
    assert_eq!(job["progress"], 0.0);
    // Poll: Retry-After while not finished.
    let r = c
        .get(s.url(&format!("/v1/jobs/{id}")))
        .send()
        .await
        .unwrap();
    assert!(r.headers().contains_key("retry-after"));
    let p = problem(
        c.get(s.url(&format!("/v1/jobs/{id}/result")))
            .send()
            .await
            .unwrap(),
        409,
    )
    .await;
    assert_eq!(p["type"], "urn:boneset:problem:job-not-finished");

    let (c2, s_url, id2) = (
        c.clone(),
        s.url(&format!("/v1/jobs/{id}/cancel")),
        id.clone(),
    );
    let canceller = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(600)).await;
        let r = c2.post(s_url).send().await.unwrap();
        assert_eq!(r.status(), 202);
        let j: Value = r.json().await.unwrap();
        assert_eq!(
            (j["id"].as_str().unwrap(), j["status"].as_str().unwrap()),
            (id2.as_str(), "canceled")
        );
    });
    let events = read_sse(
        &c,
        &s,
        None,
        &format!("/v1/jobs/{id}/events"),
        None,
        Duration::from_secs(20),
    )
    .await;
    canceller.await.unwrap();
    let kinds: Vec<&str> = events.iter().map(|e| e.event.as_str()).collect();
    assert_eq!(kinds, ["snapshot", "terminal"], "{events:?}");
    assert_eq!(events[0].data["status"], "queued");
    assert_eq!(events[1].data["status"], "canceled");
    let (_, j) = get_json(&c, &s, None, &format!("/v1/jobs/{id}")).await;
    assert_eq!(j["status"], "canceled");
    assert!(j["finished_at"].is_string());
    problem(
        c.post(s.url(&format!("/v1/jobs/{id}/cancel")))
            .send()
            .await
            .unwrap(),
        409,
    )
    .await;
    let p = problem(
        c.get(s.url(&format!("/v1/jobs/{id}/result")))
            .send()
            .await
            .unwrap(),
        409,
    )
    .await;
    assert_eq!(p["type"], "urn:boneset:problem:job-has-no-result");
    // A finished job's stream is its snapshot and its terminal event.
    let again = read_sse(
        &c,
        &s,
        None,
        &format!("/v1/jobs/{id}/events"),
        None,
        Duration::from_secs(5),
    )
    .await;
    assert_eq!(
        again.iter().map(|e| e.event.as_str()).collect::<Vec<_>>(),
        ["snapshot", "terminal"]
    );
    // Finished jobs and then their case can be deleted.
    assert_eq!(
        c.delete(s.url(&format!("/v1/jobs/{id}")))
            .send()
            .await
            .unwrap()
            .status(),
        204
    );
    assert_eq!(
        c.delete(s.url(&format!("/v1/cases/{case}")))
            .send()
            .await
            .unwrap()
            .status(),
        204
    );
    assert_eq!(s.blob_count(), 0);
}

#[tokio::test]
async fn running_jobs_cancel_at_a_checkpoint() {
    let s = Server::start(
        &["--lease-seconds", "2"],
        &[("BONESET_FAILPOINT", "delay_engine=60000")],
    );
    let c = client();
    let case = upload_ok(&c, &s, None, &tiny_case()).await;
    let job = job_ok(&c, &s, None, &case).await;
    let id = job["id"].as_str().unwrap();
    wait_job(&c, &s, None, id, Duration::from_secs(10), |j| {
        j["status"] == "running"
    })
    .await;
    problem(
        c.delete(s.url(&format!("/v1/jobs/{id}")))
            .send()
            .await
            .unwrap(),
        409,
    )
    .await;
    problem(
        c.delete(s.url(&format!("/v1/cases/{case}")))
            .send()
            .await
            .unwrap(),
        409,
    )
    .await;
    let r = c
        .post(s.url(&format!("/v1/jobs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let j: Value = r.json().await.unwrap();
    assert_eq!(j["cancel_requested"], true);
    let j = wait_job(&c, &s, None, id, Duration::from_secs(10), terminal).await;
    assert_eq!(j["status"], "canceled", "{j}");
}

#[tokio::test]
async fn queue_bounds_answer_429_and_503_with_retry_after() {
    let s = two_tenants(&[
        "--concurrent-jobs",
        "0",
        "--max-queued",
        "2",
        "--max-queued-per-tenant",
        "1",
    ]);
    let c = client();
    let ca = upload_ok(&c, &s, Some(A), &tiny_case()).await;
    let cb = upload_ok(&c, &s, Some(B), &tiny_case()).await;
    job_ok(&c, &s, Some(A), &ca).await;
    let r = create_job(&c, &s, Some(A), &json!({"case_id": ca}), None).await;
    assert!(r.headers().contains_key("retry-after"));
    problem(r, 429).await;
    job_ok(&c, &s, Some(B), &cb).await;
    // The queue is full for everyone now; what was accepted is untouched.
    let r = create_job(&c, &s, Some(B), &json!({"case_id": cb}), None).await;
    assert!(r.headers().contains_key("retry-after"));
    let p = problem(r, 503).await;
    assert_eq!(p["type"], "urn:boneset:problem:queue-full");
    let (_, m) = get_json(&c, &s, None, "/metrics").await;
    assert!(m.as_str().unwrap().contains("boneset_queue_depth 2"), "{m}");
}

#[tokio::test]
async fn a_panicking_engine_fails_the_job_not_the_process() {
    let s = Server::start(&[], &[("BONESET_FAILPOINT", "panic_in_engine")]);
    let c = client();
    let case = upload_ok(&c, &s, None, &tiny_case()).await;
    for _ in 0..2 {
        let job = job_ok(&c, &s, None, &case).await;
        let j = wait_job(
            &c,
            &s,
            None,
            job["id"].as_str().unwrap(),
            Duration::from_secs(20),
            terminal,
        )
        .await;
        assert_eq!(j["status"], "failed", "{j}");
        assert_eq!(
            j["error"]["type"], "urn:boneset:problem:engine-failure",
            "{j}"
        );
        assert!(
            !j["error"]["detail"].as_str().unwrap().contains("failpoint"),
            "no internals: {j}"
        );
    }
    assert_eq!(get_json(&c, &s, None, "/healthz").await.0, 200);
}

#[tokio::test]
async fn webhooks_are_signed_and_retried() {
    use axum::{extract::State, http::HeaderMap, routing::post, Router};
    type Seen = Arc<Mutex<Vec<(HeaderMap, Vec<u8>)>>>;
    let seen: Seen = Arc::default();
    async fn hook(
        State(seen): State<Seen>,
        headers: HeaderMap,
        body: axum::body::Bytes,
    ) -> axum::http::StatusCode {
        let mut s = seen.lock().unwrap();
        s.push((headers, body.to_vec()));
        if s.len() == 1 {
            axum::http::StatusCode::INTERNAL_SERVER_ERROR
        } else {
            axum::http::StatusCode::NO_CONTENT
        }
    }
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    let app = Router::new()
        .route("/hook", post(hook))
        .with_state(seen.clone());
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });

    let s = Server::start(
        &[
            "--concurrent-jobs",
            "0",
            "--webhook-allow-private",
            "--webhook-backoff-ms",
            "200",
        ],
        &[],
    );
    let c = client();
    let case = upload_ok(&c, &s, None, &tiny_case()).await;
    let secret = "whsec-0123456789abcdef";
    let body = json!({"case_id": case, "webhook": {"url": format!("http://127.0.0.1:{port}/hook"), "secret": secret}});
    let job: Value = create_job(&c, &s, None, &body, None)
        .await
        .json()
        .await
        .unwrap();
    assert!(
        job["webhook"].get("secret").is_none(),
        "the secret is never returned"
    );
    let id = job["id"].as_str().unwrap();
    c.post(s.url(&format!("/v1/jobs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(15);
    while seen.lock().unwrap().len() < 2 {
        assert!(
            std::time::Instant::now() < deadline,
            "webhook not retried: {} calls",
            seen.lock().unwrap().len()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    tokio::time::sleep(Duration::from_millis(700)).await;
    let seen = seen.lock().unwrap();
    assert_eq!(seen.len(), 2, "delivered once after one retry");
    let (h0, b0) = &seen[0];
    let (h1, b1) = &seen[1];
    assert_eq!(b0, b1, "retries send the same body");
    assert_eq!(h0["boneset-delivery"], h1["boneset-delivery"]);
    use hmac::Mac;
    let mut mac = hmac::Hmac::<sha2::Sha256>::new_from_slice(secret.as_bytes()).unwrap();
    mac.update(b1);
    assert_eq!(
        h1["boneset-signature"].to_str().unwrap(),
        format!("sha256={}", hex::encode(mac.finalize().into_bytes()))
    );
    let v: Value = serde_json::from_slice(b1).unwrap();
    assert_eq!(
        (
            v["event"].as_str(),
            v["job"]["id"].as_str(),
            v["job"]["status"].as_str()
        ),
        (Some("job.finished"), Some(id), Some("canceled"))
    );
}

#[tokio::test]
async fn probes_metrics_and_request_ids() {
    let s = Server::start(&[], &[]);
    let c = client();
    let r = c.get(s.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers().contains_key("x-request-id"));
    let r = c
        .get(s.url("/readyz"))
        .header("x-request-id", "req-42")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["x-request-id"], "req-42");
    c.get(s.url("/v1/jobs/job_nope")).send().await.unwrap();
    let (st, m) = get_json(&c, &s, None, "/metrics").await;
    assert_eq!(st, 200);
    let m = m.as_str().unwrap().to_string();
    for needle in [
        "boneset_jobs{status=\"queued\"}",
        "boneset_queue_depth",
        "boneset_http_request_duration_seconds_bucket",
        "route=\"/v1/jobs/{id}\",status=\"404\"",
    ] {
        assert!(m.contains(needle), "{needle} missing:\n{m}");
    }
    assert!(!m.contains("job_nope"), "raw paths never become labels");
    // What a scraper reads: the text format parses, every family has HELP and TYPE.
    let exp = openmetrics_parser::prometheus::parse_prometheus(&m)
        .unwrap_or_else(|e| panic!("/metrics does not parse: {e:?}\n{m}"));
    for (name, f) in &exp.families {
        assert!(!f.help.trim().is_empty(), "{name} has no HELP:\n{m}");
        assert_ne!(
            f.family_type,
            openmetrics_parser::PrometheusType::Unknown,
            "{name} has no TYPE:\n{m}"
        );
    }
    assert!(exp.families["boneset_http_requests_total"]
        .iter_samples()
        .any(|s| s.get_labelset().unwrap().get_label_value("route") == Some("/v1/jobs/{id}")));
    let (st, spec) = get_json(&c, &s, None, "/openapi.yaml").await;
    assert_eq!(st, 200);
    assert!(spec.as_str().unwrap().starts_with("openapi: 3.1"));
    // Structured JSON logs with request ids.
    let line = s
        .log_text()
        .lines()
        .find(|l| l.contains("req-42"))
        .map(str::to_string)
        .expect("request id logged");
    let v: Value = serde_json::from_str(&line).unwrap();
    assert!(
        v["span"]["request_id"] == "req-42" || line.contains("\"request_id\":\"req-42\""),
        "{line}"
    );
}

#[tokio::test]
async fn concurrent_jobs_bound_what_runs_at_once() {
    let s = Server::start(
        &["--concurrent-jobs", "2", "--lease-seconds", "2"],
        &[("BONESET_FAILPOINT", "delay_engine=60000")],
    );
    let c = client();
    let case = upload_ok(&c, &s, None, &tiny_case()).await;
    let mut ids = Vec::new();
    for _ in 0..3 {
        ids.push(
            job_ok(&c, &s, None, &case).await["id"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    wait_job(&c, &s, None, &ids[1], Duration::from_secs(10), |j| {
        j["status"] == "running"
    })
    .await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut statuses = Vec::new();
    for id in &ids {
        statuses.push(
            get_json(&c, &s, None, &format!("/v1/jobs/{id}")).await.1["status"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    assert_eq!(
        statuses,
        ["running", "running", "queued"],
        "oldest first, two at a time"
    );
    // Freeing a slot starts the next one.
    c.post(s.url(&format!("/v1/jobs/{}/cancel", ids[0])))
        .send()
        .await
        .unwrap();
    wait_job(&c, &s, None, &ids[2], Duration::from_secs(10), |j| {
        j["status"] == "running"
    })
    .await;
    let (_, m) = get_json(&c, &s, None, "/metrics").await;
    assert!(
        m.as_str().unwrap().contains("boneset_jobs_running_here 2"),
        "{m}"
    );
}

#[tokio::test]
async fn cors_is_an_explicit_allow_list_in_production() {
    let keys = format!("alpha:{}", key_hash(A));
    let s = Server::start(
        &[
            "--mode",
            "production",
            "--cors-origins",
            "https://planner.example.org",
        ],
        &[("BONESET_API_KEYS", &keys)],
    );
    let c = client();
    let pre = |origin: &'static str| {
        c.request(reqwest::Method::OPTIONS, s.url("/v1/jobs"))
            .header("Origin", origin)
            .header("Access-Control-Request-Method", "POST")
            .header(
                "Access-Control-Request-Headers",
                "authorization,content-type",
            )
            .send()
    };
    let ok = pre("https://planner.example.org").await.unwrap();
    assert_eq!(
        ok.headers()["access-control-allow-origin"],
        "https://planner.example.org"
    );
    let other = pre("https://evil.example.com").await.unwrap();
    assert!(!other.headers().contains_key("access-control-allow-origin"));
}
