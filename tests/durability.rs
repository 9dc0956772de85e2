//! Jobs survive the process: `kill -9` while queued or running, a crash between the engine
//! and the write of its outcome, and a graceful shutdown that hands a running job back.

mod common;

use common::*;
use serde_json::Value;
use std::time::Duration;

#[tokio::test]
async fn a_queued_job_survives_kill_9_and_runs_after_restart() {
    let mut s = Server::start(&["--concurrent-jobs", "0"], &[]);
    let c = client();
    let case = upload_ok(&c, &s, None, &tiny_case()).await;
    let job = job_ok(&c, &s, None, &case).await;
    let id = job["id"].as_str().unwrap().to_string();
    s.kill9();
    s.spawn(&["--concurrent-jobs", "0"], &[]);
    let (st, j) = get_json(&c, &s, None, &format!("/v1/jobs/{id}")).await;
    assert_eq!((st, j["status"].as_str()), (200, Some("queued")), "{j}");
    s.kill9();
    s.spawn(&[], &[]);
    let j = wait_job(&c, &s, None, &id, Duration::from_secs(60), terminal).await;
    assert_eq!(j["attempt"], 1, "{j}");
    assert!(
        j["started_at"].is_string() && j["finished_at"].is_string(),
        "{j}"
    );
}

#[tokio::test]
async fn a_crash_before_the_outcome_is_written_reruns_the_job() {
    let mut s = Server::start(
        &["--lease-seconds", "1"],
        &[("BONESET_FAILPOINT", "abort_before_finish")],
    );
    let c = client();
    let case = upload_ok(&c, &s, None, &tiny_case()).await;
    let job = job_ok(&c, &s, None, &case).await;
    let id = job["id"].as_str().unwrap().to_string();
    assert!(
        s.wait_exit(Duration::from_secs(60)).is_some(),
        "the failpoint aborts the process"
    );
    s.spawn(&["--lease-seconds", "1"], &[]);
    let j = wait_job(&c, &s, None, &id, Duration::from_secs(60), terminal).await;
    assert_eq!(j["attempt"], 2, "ran again after the crash: {j}");
    // Never succeeded without its result.
    let (st, _) = get_json(&c, &s, None, &format!("/v1/jobs/{id}/result")).await;
    assert_eq!(st == 200, j["status"] == "succeeded", "{j}");
}

#[tokio::test]
async fn graceful_shutdown_hands_a_running_job_back() {
    let args = ["--lease-seconds", "2", "--shutdown-grace-seconds", "1"];
    let mut s = Server::start(&args, &[("BONESET_FAILPOINT", "delay_engine=60000")]);
    let c = client();
    let case = upload_ok(&c, &s, None, &tiny_case()).await;
    let job = job_ok(&c, &s, None, &case).await;
    let id = job["id"].as_str().unwrap().to_string();
    wait_job(&c, &s, None, &id, Duration::from_secs(10), |j| {
        j["status"] == "running"
    })
    .await;
    assert!(
        s.terminate(Duration::from_secs(20)),
        "exits cleanly on SIGTERM:\n{}",
        s.log_text()
    );
    assert!(s.log_text().contains("handed back"), "{}", s.log_text());
    s.spawn(&["--concurrent-jobs", "0"], &[]);
    let (_, j) = get_json(&c, &s, None, &format!("/v1/jobs/{id}")).await;
    assert_eq!(
        j["status"], "queued",
        "back in the queue at once, not after a lease expiry: {j}"
    );
    s.kill9();
    s.spawn(&[], &[]);
    let j = wait_job(&c, &s, None, &id, Duration::from_secs(60), terminal).await;
    assert_eq!(j["attempt"], 2, "{j}");
}

/// The full guarantee on a case the engine can reconstruct: killed while running, the job
/// runs again after the restart and succeeds with its result.
#[tokio::test]
async fn a_running_job_killed_with_kill_9_succeeds_after_restart() {
    let mut s = Server::start(
        &["--lease-seconds", "1"],
        &[("BONESET_FAILPOINT", "delay_engine=60000")],
    );
    let c = client();
    let case = upload_ok(&c, &s, None, &phantom_case(11)).await;
    let job = job_ok(&c, &s, None, &case).await;
    let id = job["id"].as_str().unwrap().to_string();
    wait_job(&c, &s, None, &id, Duration::from_secs(10), |j| {
        j["status"] == "running"
    })
    .await;
    s.kill9();
    s.spawn(&["--lease-seconds", "1"], &[]);
    let j = wait_job(&c, &s, None, &id, Duration::from_secs(600), terminal).await;
    assert_eq!(j["attempt"], 2, "{j}");
    assert_eq!(j["status"], "succeeded", "{j}");
    let (st, r): (u16, Value) = get_json(&c, &s, None, &format!("/v1/jobs/{id}/result")).await;
    assert_eq!(st, 200);
    assert_eq!(r["format"], "boneset-result/1");
}
