//! PostgreSQL going away under three replicas at work (uploads, jobs with webhooks, polls,
//! SSE streams), on a server of the test's own (tests/common/pg_cluster.rs): stopped for 30 s
//! and started again, restarted, its sessions terminated mid-transaction. While it is away
//! every request is answered with a problem document, 503 with `Retry-After`, within a few
//! seconds (never a 500, never a wait on a dead pool); `/healthz` stays 200 and `/readyz` says
//! 503. After it is back: every acknowledged case and job is there, every job succeeds, its
//! outcome is written once, and its webhook is delivered once; with Orthanc installed every
//! job also pushes its DICOM export, each delivered and stored once; no replica is restarted.
//! Without the PostgreSQL server binaries the tests say SKIPPED (fail with
//! BONESET_REQUIRE_POSTGRES=1).

mod common;
#[path = "common/orthanc.rs"]
mod orthanc;
#[path = "common/outcomes.rs"]
mod outcomes;
#[path = "common/pg_cluster.rs"]
mod pg_cluster;

use common::*;
use orthanc::Orthanc;
use outcomes::{deliveries, hook_receiver, outcomes_logged, pushes_stored_once, Hooks};
use pg_cluster::PgCluster;
use serde_json::{json, Value};
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The replicas' connection timeout (`--database-timeout-ms`).
const DB_TIMEOUT_MS: u64 = 1000;
/// The longest a request may take while the database is away: the connection timeout plus
/// two seconds of slack for a loaded machine (the bound is 3 s).
const OUTAGE_ANSWER_WITHIN: Duration = Duration::from_millis(DB_TIMEOUT_MS + 2000);

fn replica_args(url: &str) -> Vec<String> {
    [
        "--database",
        url,
        "--database-max-connections",
        "4",
        "--database-timeout-ms",
        &DB_TIMEOUT_MS.to_string(),
        "--engine-threads",
        "1",
        "--lease-seconds",
        "10",
        "--webhook-allow-private",
        "--webhook-backoff-ms",
        "300",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

/// One answered (or failed) request.
#[derive(Debug, Clone)]
struct Answer {
    what: &'static str,
    /// Seconds since the harness started, when the request was sent.
    sent: f64,
    took: Duration,
    /// HTTP status, or 0 when no answer came (connection error or client timeout).
    status: u16,
    retry_after: bool,
    problem: bool,
}

/// Everything the clients saw and were promised.
#[derive(Default, Clone)]
struct Log {
    answers: Vec<Answer>,
    cases: BTreeSet<String>,
    jobs: BTreeSet<String>,
    /// SSE streams read to their end, and those whose last events say `succeeded`.
    streams: usize,
    streams_ended_terminal: usize,
}

/// Clients at work on all replicas until `stop`: uploads followed by jobs (with a webhook),
/// polls of jobs, cases and listings, and an SSE stream per new job.
struct Load {
    log: Arc<Mutex<Log>>,
    stop: Arc<AtomicBool>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    t0: Instant,
}

fn record(log: &Mutex<Log>, a: Answer) {
    log.lock().unwrap().answers.push(a);
}

async fn send(
    what: &'static str,
    t0: Instant,
    req: reqwest::RequestBuilder,
) -> (Answer, Option<Value>) {
    let start = Instant::now();
    let sent = (start - t0).as_secs_f64();
    match req.send().await {
        Ok(r) => {
            let status = r.status().as_u16();
            let retry_after = r.headers().contains_key("retry-after");
            let problem = r
                .headers()
                .get("content-type")
                .and_then(|v| v.to_str().ok())
                .is_some_and(|v| v.starts_with("application/problem+json"));
            let body = r.json::<Value>().await.ok();
            let a = Answer {
                what,
                sent,
                took: start.elapsed(),
                status,
                retry_after,
                problem,
            };
            (a, body)
        }
        Err(_) => (
            Answer {
                what,
                sent,
                took: start.elapsed(),
                status: 0,
                retry_after: false,
                problem: false,
            },
            None,
        ),
    }
}

impl Load {
    fn start(bases: Vec<String>, parts: Vec<Parts>, hook_url: String, dicom_push: bool) -> Load {
        let log: Arc<Mutex<Log>> = Arc::default();
        let stop = Arc::new(AtomicBool::new(false));
        let t0 = Instant::now();
        let c = reqwest::Client::builder()
            .timeout(Duration::from_secs(30))
            .build()
            .unwrap();
        let streams = reqwest::Client::new();
        let mut tasks = Vec::new();
        // Two uploaders, each case followed by a job on another replica.
        for u in 0..2usize {
            let (c, sc, log, stop, bases, parts, hook_url) = (
                c.clone(),
                streams.clone(),
                log.clone(),
                stop.clone(),
                bases.clone(),
                parts.clone(),
                hook_url.clone(),
            );
            tasks.push(tokio::spawn(async move {
                let mut i = u;
                while !stop.load(Ordering::Relaxed) {
                    let b = &bases[i % bases.len()];
                    let mut form = reqwest::multipart::Form::new().percent_encode_noop();
                    for (name, bytes) in &parts[i % parts.len()] {
                        let part =
                            reqwest::multipart::Part::bytes(bytes.clone()).file_name(name.clone());
                        form = form.part(name.clone(), part);
                    }
                    let (a, body) =
                        send("upload", t0, c.post(format!("{b}/v1/cases")).multipart(form)).await;
                    let ok = a.status == 201;
                    record(&log, a);
                    if ok {
                        let case = body.unwrap()["id"].as_str().unwrap().to_string();
                        log.lock().unwrap().cases.insert(case.clone());
                        let b2 = &bases[(i + 1) % bases.len()];
                        let job = json!({"case_id": case, "dicom_push": dicom_push, "webhook": {"url": hook_url, "secret": "whsec-0123456789abcdef"}});
                        // One idempotency key per job: a retried POST never makes a second.
                        let key = format!("faults-{u}-{i}");
                        loop {
                            let (a, body) = send(
                                "create job",
                                t0,
                                c.post(format!("{b2}/v1/jobs"))
                                    .header("Idempotency-Key", &key)
                                    .json(&job),
                            )
                            .await;
                            let st = a.status;
                            record(&log, a);
                            if st == 202 || st == 200 {
                                let id = body.unwrap()["id"].as_str().unwrap().to_string();
                                log.lock().unwrap().jobs.insert(id.clone());
                                // Follow it on a third replica.
                                let b3 = bases[(i + 2) % bases.len()].clone();
                                let (c, log) = (sc.clone(), log.clone());
                                tokio::spawn(async move {
                                    let start = Instant::now();
                                    let r = c.get(format!("{b3}/v1/jobs/{id}/events")).send().await;
                                    let status = r.as_ref().map(|r| r.status().as_u16()).unwrap_or(0);
                                    let retry_after = r.as_ref().is_ok_and(|r| r.headers().contains_key("retry-after"));
                                    // Read the stream to its end (the job's last event).
                                    let mut end = String::new();
                                    if let Ok(r) = r {
                                        if let Ok(Ok(b)) = tokio::time::timeout(Duration::from_secs(300), r.bytes()).await {
                                            end = String::from_utf8_lossy(&b).chars().rev().take(400).collect::<String>().chars().rev().collect();
                                        }
                                    }
                                    let mut l = log.lock().unwrap();
                                    l.answers.push(Answer {
                                        what: "sse open",
                                        sent: (start - t0).as_secs_f64(),
                                        took: start.elapsed(),
                                        status,
                                        retry_after,
                                        problem: false,
                                    });
                                    l.streams_ended_terminal += usize::from(end.contains("succeeded"));
                                    l.streams += 1;
                                });
                                break;
                            }
                            if stop.load(Ordering::Relaxed) {
                                break;
                            }
                            tokio::time::sleep(Duration::from_millis(500)).await;
                        }
                    }
                    i += 2;
                    tokio::time::sleep(Duration::from_millis(400)).await;
                }
            }));
        }
        // A poller: jobs, cases, listings, round robin over replicas.
        {
            let (c, log, stop, bases) = (c.clone(), log.clone(), stop.clone(), bases.clone());
            tasks.push(tokio::spawn(async move {
                let mut i = 0usize;
                while !stop.load(Ordering::Relaxed) {
                    let b = &bases[i % bases.len()];
                    let (job, case) = {
                        let l = log.lock().unwrap();
                        (
                            l.jobs.iter().nth(i % l.jobs.len().max(1)).cloned(),
                            l.cases.iter().nth(i % l.cases.len().max(1)).cloned(),
                        )
                    };
                    if let Some(j) = job {
                        let (a, _) = send("get job", t0, c.get(format!("{b}/v1/jobs/{j}"))).await;
                        record(&log, a);
                    }
                    if let Some(k) = case {
                        let (a, _) = send("get case", t0, c.get(format!("{b}/v1/cases/{k}"))).await;
                        record(&log, a);
                    }
                    let (a, _) = send("list jobs", t0, c.get(format!("{b}/v1/jobs"))).await;
                    record(&log, a);
                    i += 1;
                    tokio::time::sleep(Duration::from_millis(150)).await;
                }
            }));
        }
        // The probes of each replica.
        for b in bases {
            let (c, log, stop) = (c.clone(), log.clone(), stop.clone());
            tasks.push(tokio::spawn(async move {
                while !stop.load(Ordering::Relaxed) {
                    let (a, _) = send("healthz", t0, c.get(format!("{b}/healthz"))).await;
                    record(&log, a);
                    let (a, _) = send("readyz", t0, c.get(format!("{b}/readyz"))).await;
                    record(&log, a);
                    tokio::time::sleep(Duration::from_millis(500)).await;
                }
            }));
        }
        Load {
            log,
            stop,
            tasks,
            t0,
        }
    }

    fn now(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    /// Stop the clients: what they saw so far, and the log that the SSE readers still
    /// running go on writing to.
    async fn finish(self) -> (Log, Arc<Mutex<Log>>) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.tasks {
            let _ = tokio::time::timeout(Duration::from_secs(60), t).await;
        }
        let snapshot = self.log.lock().unwrap().clone();
        (snapshot, self.log)
    }
}

/// The answers sent within `[from, to]` seconds: none a 500 or unanswered, each 503 a
/// problem with `Retry-After`, none slower than `within`. Returns (answers, 503s, slowest).
fn check_window(log: &Log, from: f64, to: f64, within: Duration) -> (usize, usize, Duration) {
    let mut n = 0;
    let mut unavailable = 0;
    let mut slowest = Duration::ZERO;
    for a in log
        .answers
        .iter()
        .filter(|a| a.sent >= from && a.sent <= to)
    {
        if a.what == "sse open" {
            continue;
        }
        n += 1;
        assert!(
            a.status != 0 && a.status < 500 || a.status == 503,
            "{a:?}: while the database was away a request was not answered with a 503"
        );
        if a.status == 503 {
            unavailable += 1;
            assert!(a.retry_after, "{a:?}: a 503 without Retry-After");
            assert!(
                a.problem || a.what == "readyz",
                "{a:?}: a 503 that is not a problem document"
            );
        }
        if a.what == "healthz" {
            assert_eq!(a.status, 200, "{a:?}: /healthz must stay alive");
        }
        slowest = slowest.max(a.took);
        assert!(
            a.took <= within,
            "{a:?}: answered after {:?} (more than {within:?}) while the database was away",
            a.took
        );
    }
    (n, unavailable, slowest)
}

/// After the load: every acknowledged case and job is there, every job succeeds, its
/// outcome is written once (one "job finished" across the replicas' logs) and its webhook
/// delivered once. Returns the seconds the last job took to finish after `since`.
async fn check_after(
    replicas: &[Server],
    log: &Log,
    hooks: &Hooks,
    pacs: Option<&Orthanc>,
    since: Instant,
) -> (f64, String) {
    let c = client();
    let s = &replicas[0];
    for case in &log.cases {
        let (st, body) = get_json(&c, s, None, &format!("/v1/cases/{case}")).await;
        assert_eq!(st, 200, "acknowledged case {case} lost: {body}");
    }
    for job in &log.jobs {
        let j = wait_job(&c, s, None, job, Duration::from_secs(300), terminal).await;
        assert_eq!(j["status"], "succeeded", "job {job}: {j}");
    }
    let last = since.elapsed().as_secs_f64();
    let logs: Vec<String> = replicas.iter().map(|r| r.log_text()).collect();
    for job in &log.jobs {
        let finished = outcomes_logged(&logs, job);
        assert_eq!(
            finished, 1,
            "job {job}: its outcome was written {finished} times"
        );
    }
    // Deliveries: exactly one per job.
    let h = deliveries(hooks, &log.jobs, Duration::from_secs(60)).await;
    for job in &log.jobs {
        let d = h.get(job).cloned().unwrap_or_default();
        assert_eq!(
            d.len(),
            1,
            "job {job}: webhook delivered {} times: {d:?}",
            d.len()
        );
    }
    let pushes = match pacs {
        None => "DICOM pushes not tried (no Orthanc)".to_string(),
        Some(pacs) => {
            let (instances, _) = pushes_stored_once("database faults", s, pacs, &log.jobs).await;
            format!(
                "{} DICOM pushes delivered, {instances} instances stored once",
                log.jobs.len()
            )
        }
    };
    (last, pushes)
}

/// How the SSE readers (some still reading when the load stopped) ended.
fn report_streams(live: &Mutex<Log>) {
    let l = live.lock().unwrap();
    say(&format!(
        "SSE: {} streams read to their end, {} ended with the job succeeded",
        l.streams, l.streams_ended_terminal
    ));
}

/// Three replicas on `pg` (pushing to an Orthanc where there is one) with the clients at work
/// on them: the replicas, the archive, the webhooks received, the load.
async fn replicas_at_work(pg: &PgCluster) -> (Vec<Server>, Option<Orthanc>, Hooks, Load) {
    let args = replica_args(&pg.url());
    let args: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    let pacs = Orthanc::start();
    let env = pacs.as_ref().map(Orthanc::push_env).unwrap_or_default();
    let env: Vec<(&str, &str)> = env.iter().map(|(a, b)| (a.as_str(), b.as_str())).collect();
    let replicas: Vec<Server> = (0..3).map(|_| Server::start(&args, &env)).collect();
    let (hook_url, hooks) = hook_receiver().await;
    let load = Load::start(
        replicas.iter().map(|r| r.base.clone()).collect(),
        phantom_parts(),
        hook_url,
        pacs.is_some(),
    );
    (replicas, pacs, hooks, load)
}

fn phantom_parts() -> Vec<Parts> {
    (0..3)
        .map(|k| orthanc::with_study(phantom_case(40 + k), "BONESET-FAULTS-1"))
        .collect()
}

#[tokio::test]
async fn postgres_stopped_for_30_s_under_load_then_everything_completes_once() {
    let Some(pg) = PgCluster::start() else {
        return;
    };
    let (replicas, pacs, hooks, load) = replicas_at_work(&pg).await;
    // Work before the outage: some jobs done, some running, some queued.
    tokio::time::sleep(Duration::from_secs(8)).await;
    let down_at = load.now();
    pg.stop();
    let stopped_at = load.now();
    tokio::time::sleep(Duration::from_secs(30)).await;
    let up_at = load.now();
    pg.start_again();
    let back = Instant::now();
    // Recovery: every replica ready and taking uploads again, without a restart.
    let c = client();
    let parts = phantom_case(50);
    let mut ready = vec![false; replicas.len()];
    while ready.iter().any(|r| !r) {
        for (k, r) in replicas.iter().enumerate() {
            if !ready[k] {
                ready[k] = get_json(&c, r, None, "/readyz").await.0 == 200
                    && upload(&c, r, None, &parts).await.status() == 201;
            }
        }
        assert!(
            back.elapsed() < Duration::from_secs(60),
            "replicas not ready 60 s after the database returned: {ready:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let recovered = back.elapsed().as_secs_f64();
    // Keep the load on a little after the return.
    tokio::time::sleep(Duration::from_secs(5)).await;
    let (log, live) = load.finish().await;
    // A request sent before the stop completed may still succeed; judge those sent after it.
    let (n, unavailable, slowest) = check_window(&log, stopped_at, up_at, OUTAGE_ANSWER_WITHIN);
    let readyz_down = log
        .answers
        .iter()
        .filter(|a| a.what == "readyz" && a.sent >= stopped_at && a.sent <= up_at)
        .all(|a| a.status == 503);
    assert!(
        readyz_down,
        "/readyz said ready while the database was away"
    );
    assert!(
        unavailable * 10 >= n * 6,
        "only {unavailable} of {n} requests during the outage were 503s"
    );
    let (finished_after, pushes) = check_after(&replicas, &log, &hooks, pacs.as_ref(), back).await;
    let any_500 = log
        .answers
        .iter()
        .filter(|a| a.status >= 500 && a.status != 503)
        .count();
    assert_eq!(any_500, 0, "5xx other than 503 during the run");
    report_streams(&live);
    say(&format!(
        "database stopped at {down_at:.1} s for 30 s: {n} requests answered while away ({unavailable} 503 with Retry-After, slowest {:.2} s); replicas ready and taking uploads {recovered:.1} s after it returned, last job finished {finished_after:.1} s after; {} cases and {} jobs acknowledged, 0 lost, each job's outcome and webhook once; {pushes}",
        slowest.as_secs_f64(),
        log.cases.len(),
        log.jobs.len()
    ));
}

#[tokio::test]
async fn postgres_restarts_and_terminated_sessions_lose_nothing() {
    let Some(pg) = PgCluster::start() else {
        return;
    };
    let (replicas, pacs, hooks, load) = replicas_at_work(&pg).await;
    tokio::time::sleep(Duration::from_secs(6)).await;
    // Every session of the service ended by the server, mid-transaction, twenty times.
    let admin = sqlx::PgPool::connect(&pg.url()).await.unwrap();
    let mut terminated = 0i64;
    for _ in 0..20 {
        let n: i64 = sqlx::query_scalar(
            "SELECT count(*) FROM (SELECT pg_terminate_backend(pid) FROM pg_stat_activity \
             WHERE application_name = 'boneset' AND pid <> pg_backend_pid()) t",
        )
        .fetch_one(&admin)
        .await
        .unwrap();
        terminated += n;
        tokio::time::sleep(Duration::from_millis(400)).await;
    }
    admin.close().await;
    // Two restarts.
    for _ in 0..2 {
        tokio::time::sleep(Duration::from_secs(4)).await;
        pg.restart();
    }
    let back = Instant::now();
    tokio::time::sleep(Duration::from_secs(6)).await;
    let (log, live) = load.finish().await;
    let any_500 = log
        .answers
        .iter()
        .filter(|a| a.status >= 500 && a.status != 503 || a.status == 0)
        .map(|a| format!("{a:?}"))
        .collect::<Vec<_>>();
    assert!(
        any_500.is_empty(),
        "answers other than 503 among the failures: {any_500:?}"
    );
    let unavailable = log.answers.iter().filter(|a| a.status == 503).count();
    for a in log
        .answers
        .iter()
        .filter(|a| a.status == 503 && a.what != "sse open")
    {
        assert!(a.retry_after, "{a:?}: a 503 without Retry-After");
    }
    let (finished_after, pushes) = check_after(&replicas, &log, &hooks, pacs.as_ref(), back).await;
    report_streams(&live);
    say(&format!(
        "{terminated} sessions terminated and 2 restarts: {} requests, {unavailable} 503 with Retry-After, no other 5xx; last job finished {finished_after:.1} s after the last restart; {} cases and {} jobs acknowledged, 0 lost, each job's outcome and webhook once; {pushes}",
        log.answers.len(),
        log.cases.len(),
        log.jobs.len()
    ));
}
