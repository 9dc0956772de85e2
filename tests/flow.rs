//! The whole flow on a synthetic case: upload, job, every SSE event in order, the result,
//! and a glTF scene per solution that the Khronos validator accepts.

mod common;

use common::*;
use serde_json::Value;
use std::time::Duration;

async fn full_flow(parts: Parts) {
    let s = Server::start(&[], &[]);
    let c = client();
    let case = upload_ok(&c, &s, None, &parts).await;
    let r = create_job(&c, &s, None, &serde_json::json!({"case_id": case}), None).await;
    assert_eq!(r.status(), 202);
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    let job: Value = r.json().await.unwrap();
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(loc, format!("/v1/jobs/{id}"));

    let events = read_sse(
        &c,
        &s,
        None,
        &format!("/v1/jobs/{id}/events"),
        None,
        Duration::from_secs(900),
    )
    .await;
    assert!(events.len() >= 2, "{events:?}");
    assert_eq!(events[0].event, "snapshot");
    let last = events.last().unwrap();
    assert_eq!(last.event, "terminal");
    assert_eq!(last.data["status"], "succeeded", "{}", last.data);
    let progress: Vec<_> = events[1..events.len() - 1].iter().collect();
    assert!(
        progress.iter().all(|e| e.event == "progress"),
        "only progress between snapshot and terminal"
    );
    assert!(!progress.is_empty(), "the engine reported progress");
    let ids: Vec<u64> = progress
        .iter()
        .map(|e| e.id.as_deref().unwrap().parse().unwrap())
        .collect();
    assert!(
        ids.windows(2).all(|w| w[1] == w[0] + 1),
        "every step, in order, none collapsed: {ids:?}"
    );
    let p: Vec<f64> = progress
        .iter()
        .map(|e| e.data["progress"].as_f64().unwrap())
        .collect();
    assert!(p.iter().all(|x| (0.0..=1.0).contains(x)));

    // Reconnecting with Last-Event-ID after the end: snapshot and terminal.
    let again = read_sse(
        &c,
        &s,
        None,
        &format!("/v1/jobs/{id}/events"),
        Some(&ids[0].to_string()),
        Duration::from_secs(10),
    )
    .await;
    assert_eq!(again.first().unwrap().event, "snapshot");
    assert_eq!(again.last().unwrap().event, "terminal");

    let j = wait_job(&c, &s, None, &id, Duration::from_secs(5), terminal).await;
    assert_eq!(
        (j["status"].as_str(), j["progress"].as_f64()),
        (Some("succeeded"), Some(1.0))
    );
    let r = c
        .get(s.url(&format!("/v1/jobs/{id}/result")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let etag = r.headers()["etag"].to_str().unwrap().to_string();
    assert!(etag.starts_with('"'), "strong ETag");
    let result: Value = r.json().await.unwrap();
    assert_eq!(result["format"], "boneset-result/1");
    assert_eq!(result["case_id"], case);
    let r304 = c
        .get(s.url(&format!("/v1/jobs/{id}/result")))
        .header("if-none-match", &etag)
        .send()
        .await
        .unwrap();
    assert_eq!(r304.status(), 304);

    let solutions = result["solutions"].as_array().unwrap();
    assert!(!solutions.is_empty());
    for sol in solutions {
        let rank = sol["rank"].as_u64().unwrap();
        let r = c
            .get(s.url(&format!("/v1/jobs/{id}/solutions/{rank}/scene.glb")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(r.headers()["content-type"], "model/gltf-binary");
        let glb = r.bytes().await.unwrap();
        assert_eq!(&glb[..4], b"glTF");
        if let Some(report) = validate_glb(&glb) {
            assert_eq!(report["numErrors"], 0, "rank {rank}: {report}");
        }
    }
    let n = solutions.len() as u64;
    problem(
        c.get(s.url(&format!("/v1/jobs/{id}/solutions/{}/scene.glb", n + 1)))
            .send()
            .await
            .unwrap(),
        404,
    )
    .await;
}

#[tokio::test]
async fn full_flow_on_a_synthetic_phantom_case() {
    full_flow(phantom_case(3)).await;
}

#[tokio::test]
async fn full_flow_on_the_shared_k3_example() {
    let Some(dir) = shared_example("k3-shell") else {
        return;
    };
    full_flow(case_dir_parts(&dir)).await;
}

#[tokio::test]
async fn sse_reconnect_with_last_event_id_replays_the_missed_steps() {
    let s = Server::start(&[], &[("BONESET_FAILPOINT", "slow_progress=150")]);
    let c = client();
    let case = upload_ok(&c, &s, None, &phantom_case(3)).await;
    let job = job_ok(&c, &s, None, &case).await;
    let path = format!("/v1/jobs/{}/events", job["id"].as_str().unwrap());
    let seen_id = |e: &Sse| e.id.as_deref().and_then(|i| i.parse::<u64>().ok());
    let first = read_sse_until(&c, &s, None, &path, None, Duration::from_secs(120), |e| {
        e.event == "progress" && seen_id(e) >= Some(3)
    })
    .await;
    assert_eq!(first.last().unwrap().event, "progress", "{first:?}");
    // Steps go on while disconnected; the reconnect gets them all, after a snapshot.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let again = read_sse(&c, &s, None, &path, Some("3"), Duration::from_secs(300)).await;
    assert_eq!(again[0].event, "snapshot");
    assert_eq!(again[0].data["status"], "running", "{:?}", again[0]);
    let steps: Vec<u64> = again
        .iter()
        .filter(|e| e.event == "progress")
        .map(|e| seen_id(e).unwrap())
        .collect();
    assert!(steps.len() >= 3, "{again:?}");
    assert_eq!(steps[0], 4, "resumes right after Last-Event-ID: {steps:?}");
    assert!(steps.windows(2).all(|w| w[1] == w[0] + 1), "{steps:?}");
    assert_eq!(again.last().unwrap().event, "terminal");
}
