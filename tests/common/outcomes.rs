//! What a fault test's clients were promised, checked once the faults are over
//! (tests/database_faults.rs, tests/kill_trials.rs): a webhook receiver that records every
//! delivery, the "job finished" lines of every process, the DICOM pushes in the archive.
//! Included next to `common` and `orthanc`.
#![allow(dead_code)]

use crate::common::{client, wait_job, Server};
use crate::orthanc::Orthanc;
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Per job id, the delivery ids the receiver was sent, in order.
pub type Hooks = Arc<Mutex<BTreeMap<String, Vec<String>>>>;

/// A webhook receiver on a free port: its URL, and what it has been sent.
pub async fn hook_receiver() -> (String, Hooks) {
    use axum::{extract::State, routing::post, Router};
    let hooks: Hooks = Arc::default();
    async fn hook(State(h): State<Hooks>, body: axum::body::Bytes) -> axum::http::StatusCode {
        let v: Value = serde_json::from_slice(&body).unwrap_or_default();
        let job = v["job"]["id"].as_str().unwrap_or_default().to_string();
        let delivery = v["delivery_id"].as_str().unwrap_or_default().to_string();
        h.lock().unwrap().entry(job).or_default().push(delivery);
        axum::http::StatusCode::NO_CONTENT
    }
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}/hook", listener.local_addr().unwrap());
    let app = Router::new()
        .route("/hook", post(hook))
        .with_state(hooks.clone());
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (url, hooks)
}

/// How many times `logs` (every run of every process) say `job`'s outcome was written.
pub fn outcomes_logged(logs: &[String], job: &str) -> usize {
    logs.iter()
        .map(|l| {
            l.lines()
                .filter(|x| x.contains("\"job finished\"") && x.contains(job))
                .count()
        })
        .sum()
}

/// What the receiver was sent, once every job of `jobs` has a delivery (or `within` has
/// passed), and two seconds more for any repeat still on its way.
pub async fn deliveries(
    hooks: &Hooks,
    jobs: &BTreeSet<String>,
    within: Duration,
) -> BTreeMap<String, Vec<String>> {
    let deadline = Instant::now() + within;
    while Instant::now() < deadline {
        let all = {
            let h = hooks.lock().unwrap();
            jobs.iter().all(|j| h.contains_key(j))
        };
        if all {
            break;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    tokio::time::sleep(Duration::from_secs(2)).await;
    hooks.lock().unwrap().clone()
}

/// Every job's DICOM push ends `delivered`, and `pacs` holds each export's instances once
/// (a push repeated after a fault sends the same SOP Instance UIDs). Returns the instances
/// and how many pushes took more than one try.
pub async fn pushes_stored_once(
    label: &str,
    s: &Server,
    pacs: &Orthanc,
    jobs: &BTreeSet<String>,
) -> (usize, usize) {
    let c = client();
    let (mut instances, mut retried) = (0, 0);
    for job in jobs {
        let j = wait_job(&c, s, None, job, Duration::from_secs(300), |j| {
            j["dicom_delivery"]["state"] != "pending"
        })
        .await;
        let d = &j["dicom_delivery"];
        assert_eq!(d["state"], "delivered", "{label}: job {job}: {d}");
        instances += d["sop_instance_uids"].as_array().unwrap().len();
        retried += usize::from(d["attempts"].as_i64() > Some(1));
    }
    assert_eq!(
        pacs.instance_count(&c).await,
        instances,
        "{label}: the archive holds each export's instances once"
    );
    (instances, retried)
}
