//! Load: 50 concurrent clients on loopback upload, create jobs, poll, stream and download
//! while reconstructions keep both cores busy. No 5xx, no transport error, no lost job, and
//! enough polls answered; the latency of `GET /v1/jobs/{id}` (p50, p99, max) is printed, not
//! asserted (`-- --nocapture`), as a duration bound fails on a busy machine (the engine runs
//! on its own lower-priority pool, never on the async runtime). `BONESET_LOAD_SECS` sets the
//! duration (default 20 s; 120 s for latency figures worth printing); every loop is bounded
//! by it and the test stops by itself.

mod common;
mod hardening;

use common::*;
use hardening::*;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const CLIENTS: usize = 50;
/// Jobs kept waiting so both engine slots never idle, without filling the queue.
const BACKLOG: usize = 10;

#[derive(Default)]
struct Tally {
    /// Responses by status.
    statuses: BTreeMap<u16, usize>,
    /// Requests that got no answer at all.
    transport_errors: Vec<String>,
    /// 5xx answers, with the request.
    server_errors: Vec<String>,
    /// Latency of `GET /v1/jobs/{id}`, ms.
    poll_ms: Vec<f64>,
    sse_streams: usize,
    sse_events: usize,
    downloads: usize,
    not_modified: usize,
}

struct Shared {
    base: String,
    c: reqwest::Client,
    cases: Vec<String>,
    jobs: Mutex<Vec<String>>,
    succeeded: Mutex<Vec<(String, Option<String>)>>,
    unfinished: AtomicUsize,
    uploads: AtomicUsize,
    stop: AtomicBool,
    tally: Mutex<Tally>,
}

impl Shared {
    fn record(&self, what: &str, r: &Result<reqwest::Response, reqwest::Error>) -> Option<u16> {
        let mut t = self.tally.lock().unwrap();
        match r {
            Ok(r) => {
                let s = r.status().as_u16();
                *t.statuses.entry(s).or_default() += 1;
                if s >= 500 {
                    t.server_errors.push(format!("{what}: {s}"));
                }
                Some(s)
            }
            Err(e) => {
                t.transport_errors.push(format!("{what}: {e}"));
                None
            }
        }
    }

    fn pick<T: Clone>(v: &Mutex<Vec<T>>, n: usize) -> Option<T> {
        let v = v.lock().unwrap();
        (!v.is_empty()).then(|| v[n % v.len()].clone())
    }
}

async fn submitter(sh: Arc<Shared>, me: usize) {
    let mut n = me;
    while !sh.stop.load(Ordering::Relaxed) {
        if sh.unfinished.load(Ordering::Relaxed) >= BACKLOG {
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        }
        n += 1;
        let case = &sh.cases[n % sh.cases.len()];
        let r =
            sh.c.post(format!("{}/v1/jobs", sh.base))
                .json(&json!({"case_id": case}))
                .send()
                .await;
        if sh.record("POST /v1/jobs", &r) == Some(202) {
            let j: Value = r.unwrap().json().await.unwrap();
            sh.unfinished.fetch_add(1, Ordering::Relaxed);
            sh.jobs
                .lock()
                .unwrap()
                .push(j["id"].as_str().unwrap().to_string());
        }
    }
}

async fn uploader(sh: Arc<Shared>, me: usize) {
    let mut n = 0;
    while !sh.stop.load(Ordering::Relaxed) {
        n += 1;
        let k = sh.uploads.fetch_add(1, Ordering::Relaxed);
        let parts = tagged_case(&format!("load-{me}-{n}-{k}"), 20);
        let r =
            sh.c.post(format!("{}/v1/cases", sh.base))
                .multipart(multipart(&parts))
                .send()
                .await;
        sh.record("POST /v1/cases", &r);
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn poller(sh: Arc<Shared>, me: usize) {
    let mut n = me;
    while !sh.stop.load(Ordering::Relaxed) {
        n += 7;
        let Some(id) = Shared::pick(&sh.jobs, n) else {
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        let t0 = Instant::now();
        let r = sh.c.get(format!("{}/v1/jobs/{id}", sh.base)).send().await;
        let status = sh.record("GET /v1/jobs/{id}", &r);
        if status == Some(200) {
            let j: Value = r.unwrap().json().await.unwrap();
            let ms = t0.elapsed().as_secs_f64() * 1000.0;
            sh.tally.lock().unwrap().poll_ms.push(ms);
            if j["status"] == "succeeded" {
                let mut s = sh.succeeded.lock().unwrap();
                if !s.iter().any(|(i, _)| i == &id) {
                    s.push((id.clone(), None));
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn streamer(sh: Arc<Shared>, me: usize) {
    let mut n = me;
    while !sh.stop.load(Ordering::Relaxed) {
        n += 3;
        let Some(id) = Shared::pick(&sh.jobs, n) else {
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        let r =
            sh.c.get(format!("{}/v1/jobs/{id}/events", sh.base))
                .send()
                .await;
        if sh.record("GET /v1/jobs/{id}/events", &r) != Some(200) {
            continue;
        }
        let mut r = r.unwrap();
        let mut events = 0;
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match tokio::time::timeout(left, r.chunk()).await {
                Ok(Ok(Some(chunk))) => {
                    events += String::from_utf8_lossy(&chunk).matches("event:").count()
                }
                Ok(Ok(None)) => break,
                Ok(Err(e)) => {
                    sh.tally
                        .lock()
                        .unwrap()
                        .transport_errors
                        .push(format!("SSE {id}: {e}"));
                    break;
                }
                Err(_) => break, // still running after 10 s: fine, hang up
            }
        }
        let mut t = sh.tally.lock().unwrap();
        t.sse_streams += 1;
        t.sse_events += events;
    }
}

async fn downloader(sh: Arc<Shared>, me: usize) {
    let mut n = me;
    while !sh.stop.load(Ordering::Relaxed) {
        n += 1;
        let Some((id, etag)) = Shared::pick(&sh.succeeded, n) else {
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        let mut req = sh.c.get(format!("{}/v1/jobs/{id}/result", sh.base));
        if let Some(e) = &etag {
            req = req.header("if-none-match", e);
        }
        let r = req.send().await;
        match sh.record("GET /v1/jobs/{id}/result", &r) {
            Some(200) => {
                let r = r.unwrap();
                let tag = r.headers()["etag"].to_str().unwrap().to_string();
                let body = r.bytes().await.unwrap();
                assert!(
                    serde_json::from_slice::<Value>(&body).is_ok(),
                    "whole result"
                );
                let mut s = sh.succeeded.lock().unwrap();
                if let Some(e) = s.iter_mut().find(|(i, _)| i == &id) {
                    e.1 = Some(tag);
                }
                sh.tally.lock().unwrap().downloads += 1;
            }
            Some(304) => sh.tally.lock().unwrap().not_modified += 1,
            _ => {}
        }
        if n.is_multiple_of(4) {
            let r =
                sh.c.get(format!("{}/v1/jobs/{id}/solutions/1/scene.glb", sh.base))
                    .send()
                    .await;
            if sh.record("GET scene.glb", &r) == Some(200) {
                let glb = r.unwrap().bytes().await.unwrap();
                assert_eq!(&glb[..4], b"glTF");
                sh.tally.lock().unwrap().downloads += 1;
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// CPU seconds (user + system) of the process serving `port`, from /proc.
fn server_cpu_seconds(port: &str) -> Option<f64> {
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let cmd = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if cmd.contains(" serve ") && cmd.contains(&format!("127.0.0.1:{port} ")) {
            let stat = std::fs::read_to_string(e.path().join("stat")).ok()?;
            let f: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
            let ticks: f64 = f[11].parse::<f64>().ok()? + f[12].parse::<f64>().ok()?;
            return Some(ticks / 100.0);
        }
    }
    None
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn fifty_clients_while_reconstructions_saturate_the_cores() {
    let secs: u64 = std::env::var("BONESET_LOAD_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20)
        .clamp(1, 600);
    let s = Server::start(
        &[
            "--concurrent-jobs",
            "2",
            "--max-queued-per-tenant",
            "1000",
            // Above the 6 uploading clients: this test is about load, not the upload bound.
            "--max-concurrent-uploads",
            "8",
        ],
        &[],
    );
    let c = reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .pool_max_idle_per_host(CLIENTS)
        .build()
        .unwrap();
    let mut cases = Vec::new();
    for seed in [31, 32, 33] {
        cases.push(upload_ok(&c, &s, None, &phantom_case(seed)).await);
    }
    let sh = Arc::new(Shared {
        base: s.base.clone(),
        c,
        cases,
        jobs: Mutex::new(Vec::new()),
        succeeded: Mutex::new(Vec::new()),
        unfinished: AtomicUsize::new(0),
        uploads: AtomicUsize::new(0),
        stop: AtomicBool::new(false),
        tally: Mutex::new(Tally::default()),
    });
    let port = s.base.rsplit(':').next().unwrap().to_string();
    let cpu0 = server_cpu_seconds(&port);
    let started = Instant::now();
    let mut set = tokio::task::JoinSet::new();
    for i in 0..CLIENTS {
        let sh = sh.clone();
        match i {
            0..=3 => set.spawn(submitter(sh, i)),
            4..=9 => set.spawn(uploader(sh, i)),
            10..=39 => set.spawn(poller(sh, i)),
            40..=44 => set.spawn(streamer(sh, i)),
            _ => set.spawn(downloader(sh, i)),
        };
    }
    // Finished jobs free backlog slots: count them from the polls' point of view.
    let counter = {
        let sh = sh.clone();
        tokio::spawn(async move {
            let mut finished = std::collections::HashSet::new();
            while !sh.stop.load(Ordering::Relaxed) {
                let ids = sh.jobs.lock().unwrap().clone();
                let pending: Vec<String> =
                    ids.into_iter().filter(|i| !finished.contains(i)).collect();
                for id in &pending {
                    if let Ok(r) = sh.c.get(format!("{}/v1/jobs/{id}", sh.base)).send().await {
                        if let Ok(j) = r.json::<Value>().await {
                            if terminal(&j) {
                                finished.insert(id.clone());
                                sh.unfinished.fetch_sub(1, Ordering::Relaxed);
                            }
                        }
                    }
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        })
    };
    tokio::time::sleep(Duration::from_secs(secs)).await;
    sh.stop.store(true, Ordering::Relaxed);
    let wall = started.elapsed().as_secs_f64();
    let cpu = cpu0
        .zip(server_cpu_seconds(&port))
        .map(|(a, b)| (b - a) / wall);
    while let Some(r) = set.join_next().await {
        r.expect("a client task panicked");
    }
    counter.await.unwrap();

    // Every accepted job is there and finishes; the backlog drains quickly.
    let c = client();
    let ids = sh.jobs.lock().unwrap().clone();
    let mut by_status = BTreeMap::<String, usize>::new();
    for id in &ids {
        let j = wait_job(&c, &s, None, id, Duration::from_secs(300), terminal).await;
        *by_status
            .entry(j["status"].as_str().unwrap().to_string())
            .or_default() += 1;
    }
    let report = inspect(&s.data).await;
    let t = sh.tally.lock().unwrap();
    let mut lat = t.poll_ms.clone();
    lat.sort_by(f64::total_cmp);
    let (p50, p99, max) = (
        percentile(&lat, 50.0),
        percentile(&lat, 99.0),
        lat.last().copied().unwrap_or(f64::NAN),
    );
    let requests: usize = t.statuses.values().sum();
    println!(
        "load: {CLIENTS} clients for {wall:.0} s: {requests} requests ({:.0}/s), statuses {:?}, {} transport errors, {} 5xx",
        requests as f64 / wall,
        t.statuses,
        t.transport_errors.len(),
        t.server_errors.len()
    );
    println!(
        "load: GET /v1/jobs/{{id}} n={} p50 {p50:.1} ms, p99 {p99:.1} ms, max {max:.1} ms; server CPU {} cores",
        lat.len(),
        cpu.map(|c| format!("{c:.2}")).unwrap_or_else(|| "?".into())
    );
    println!(
        "load: {} jobs {by_status:?}, {} uploads, {} SSE streams ({} events), {} downloads, {} not modified",
        ids.len(),
        sh.uploads.load(Ordering::Relaxed),
        t.sse_streams,
        t.sse_events,
        t.downloads,
        t.not_modified
    );
    assert!(
        t.server_errors.is_empty(),
        "5xx: {:?}",
        &t.server_errors[..t.server_errors.len().min(20)]
    );
    assert!(
        t.transport_errors.is_empty(),
        "no answer: {:?}",
        &t.transport_errors[..t.transport_errors.len().min(20)]
    );
    assert!(report.problems.is_empty(), "{:#?}", report.problems);
    for id in &ids {
        assert!(report.jobs.iter().any(|(j, _)| j == id), "job {id} lost");
    }
    assert!(
        by_status.get("succeeded").copied().unwrap_or(0) >= 2 * secs as usize / 5,
        "the engine hardly ran: {by_status:?}"
    );
    assert!(
        lat.len() > 100 * secs as usize,
        "too few polls: {}",
        lat.len()
    );
    // The poll latency is reported above, not asserted: a duration bound fails on a busy
    // machine. A starved runtime shows seconds there (and too few polls, asserted above).
}
