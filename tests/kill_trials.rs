//! `kill -9` at random moments while clients work: one SQLite server, and three PostgreSQL
//! replicas on one database. Clients upload cases and post jobs (each with a webhook and an
//! Idempotency-Key, retried on another replica when no answer came) without pause; a killer
//! picks a random process at a random moment (uploads, claims, engine runs, result writes and
//! webhook deliveries are all under way) and starts it again on the same data. Afterwards:
//! every acknowledged case and job is there, every job succeeds and its result is readable,
//! no outcome is written twice, and each job has exactly one webhook delivery (a delivery
//! that was sent when its sender was killed is sent again with the same `delivery_id`, which
//! is how a receiver tells a repeat; the repeats are counted and printed). With Orthanc
//! installed every job also pushes its DICOM export to it by STOW-RS: every push ends
//! `delivered`, and the archive holds each export's instances once (a push repeated after a
//! kill sends the same SOP Instance UIDs, which the archive stores once).
//!
//! `BONESET_KILL_TRIALS` kills per backend (default 20, the CI run);
//! `scripts/kill-trials.sh` runs 1000 of each. Without PostgreSQL the replica test says
//! SKIPPED (fails with BONESET_REQUIRE_POSTGRES=1).

mod common;
#[path = "common/orthanc.rs"]
mod orthanc;
#[path = "common/outcomes.rs"]
mod outcomes;

use boneset::store::postgres::scratch::ScratchDatabase;
use common::*;
use orthanc::Orthanc;
use outcomes::{deliveries, hook_receiver, outcomes_logged, pushes_stored_once, Hooks};
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

fn trials() -> usize {
    std::env::var("BONESET_KILL_TRIALS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20)
}

/// Flags of every process: a short lease so a killed process's job runs again soon, and room
/// for many lost leases (each kill of a running job loses one; failing the job for it is the
/// normal setting's protection against a job that kills its worker, not what is tried here).
const COMMON_ARGS: [&str; 9] = [
    "--engine-threads",
    "1",
    "--lease-seconds",
    "2",
    "--max-lost-leases",
    "1000000",
    "--webhook-allow-private",
    "--webhook-backoff-ms",
    "200",
];

/// What the clients were promised: acknowledged cases and jobs.
#[derive(Default)]
struct Promised {
    cases: BTreeSet<String>,
    jobs: BTreeSet<String>,
    /// Requests that got no answer (the process died under them).
    unanswered: usize,
    /// Job requests told to wait (429/503 with Retry-After: the queue was full).
    backpressure: usize,
    /// Answers of 500 or above other than 503 (none expected).
    server_errors: Vec<String>,
}

/// Clients that upload and post jobs without pause until `stop`, to whichever processes are
/// listed in `bases` at the time.
fn clients(
    bases: Arc<RwLock<Vec<String>>>,
    hook_url: String,
    dicom_push: bool,
    promised: Arc<Mutex<Promised>>,
    stop: Arc<AtomicBool>,
) -> Vec<tokio::task::JoinHandle<()>> {
    let parts: Vec<Parts> = (0..3)
        .map(|k| orthanc::with_study(phantom_case(60 + k), "BONESET-KILL-1"))
        .collect();
    let c = reqwest::Client::builder()
        .timeout(Duration::from_secs(20))
        .build()
        .unwrap();
    (0..2usize)
        .map(|u| {
            let (c, bases, hook_url, promised, stop, parts) = (
                c.clone(),
                bases.clone(),
                hook_url.clone(),
                promised.clone(),
                stop.clone(),
                parts.clone(),
            );
            tokio::spawn(async move {
                let mut i = u;
                while !stop.load(Ordering::Relaxed) {
                    let base = |k: usize| {
                        let b = bases.read().unwrap();
                        b[k % b.len()].clone()
                    };
                    let mut form = reqwest::multipart::Form::new().percent_encode_noop();
                    for (name, bytes) in &parts[i % parts.len()] {
                        let part =
                            reqwest::multipart::Part::bytes(bytes.clone()).file_name(name.clone());
                        form = form.part(name.clone(), part);
                    }
                    let r = c
                        .post(format!("{}/v1/cases", base(i)))
                        .multipart(form)
                        .send()
                        .await;
                    let case = match r {
                        Ok(r) if r.status() == 201 => {
                            let v: Value = r.json().await.unwrap_or_default();
                            v["id"].as_str().map(str::to_string)
                        }
                        Ok(r) => {
                            note_status(&promised, "upload", r.status().as_u16());
                            None
                        }
                        Err(_) => {
                            promised.lock().unwrap().unanswered += 1;
                            None
                        }
                    };
                    // The body may have been cut off by a kill after the 201 was sent: then
                    // the case is not counted as acknowledged (the client never learnt it).
                    if let Some(case) = case {
                        promised.lock().unwrap().cases.insert(case.clone());
                        let job = json!({"case_id": case, "dicom_push": dicom_push, "webhook": {"url": hook_url, "secret": "whsec-0123456789abcdef"}});
                        let key = format!("kill-{u}-{i}");
                        // Until acknowledged: the same key on whichever process answers,
                        // waiting as told when the queue is full (429/503 with Retry-After).
                        let since = Instant::now();
                        let mut last = String::new();
                        for attempt in 0usize.. {
                            let r = c
                                .post(format!("{}/v1/jobs", base(i + 1 + attempt)))
                                .header("Idempotency-Key", &key)
                                .json(&job)
                                .send()
                                .await;
                            let mut wait = Duration::from_millis(100);
                            match r {
                                Ok(r) if r.status() == 202 || r.status() == 200 => {
                                    let v: Value = r.json().await.unwrap_or_default();
                                    if let Some(id) = v["id"].as_str() {
                                        promised.lock().unwrap().jobs.insert(id.to_string());
                                        break;
                                    }
                                }
                                Ok(r) => {
                                    let status = r.status().as_u16();
                                    note_status(&promised, "create job", status);
                                    if let Some(secs) = r
                                        .headers()
                                        .get("retry-after")
                                        .and_then(|v| v.to_str().ok()?.parse::<u64>().ok())
                                    {
                                        promised.lock().unwrap().backpressure += 1;
                                        wait = Duration::from_secs(secs.min(10));
                                    }
                                    last = format!("{status} {}", r.text().await.unwrap_or_default());
                                }
                                Err(e) => {
                                    promised.lock().unwrap().unanswered += 1;
                                    last = e.to_string();
                                }
                            }
                            assert!(
                                since.elapsed() < Duration::from_secs(600),
                                "job for {case} not acknowledged in 10 minutes; last answer: {last}"
                            );
                            tokio::time::sleep(wait).await;
                        }
                    }
                    i += 2;
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            })
        })
        .collect()
}

fn note_status(promised: &Mutex<Promised>, what: &str, status: u16) {
    if status >= 500 && status != 503 {
        promised
            .lock()
            .unwrap()
            .server_errors
            .push(format!("{what}: {status}"));
    }
}

/// The figures of one backend's run.
struct Figures {
    trials: usize,
    cases: usize,
    jobs: usize,
    unanswered: usize,
    backpressure: usize,
    resent: usize,
    /// DICOM pushes delivered, instances in the archive, pushes that took more than one try.
    pushes: Option<(usize, usize, usize)>,
    worst_recovery: Duration,
    took: Duration,
}

/// Kill random processes `trials` times while the clients work, then check everything the
/// clients were promised. `spawn(k)` (re)starts process `k` and returns its base URL.
async fn run_trials(
    label: &str,
    processes: &mut [Server],
    args: &[&str],
    pacs: Option<&Orthanc>,
    hook_url: String,
    hooks: Hooks,
) -> Figures {
    let env = pacs.map(Orthanc::push_env).unwrap_or_default();
    let env: Vec<(&str, &str)> = env.iter().map(|(a, b)| (a.as_str(), b.as_str())).collect();
    for p in processes.iter_mut() {
        p.kill9();
        p.spawn(args, &env);
    }
    let started = Instant::now();
    let n = trials();
    let bases = Arc::new(RwLock::new(
        processes.iter().map(|p| p.base.clone()).collect::<Vec<_>>(),
    ));
    let promised: Arc<Mutex<Promised>> = Arc::default();
    let stop = Arc::new(AtomicBool::new(false));
    let tasks = clients(
        bases.clone(),
        hook_url,
        pacs.is_some(),
        promised.clone(),
        stop.clone(),
    );
    let mut rng = rand::rngs::StdRng::seed_from_u64(0x6b11);
    let c = client();
    let mut worst_recovery = Duration::ZERO;
    for t in 0..n {
        // A random moment: from right after a restart to well into a job.
        tokio::time::sleep(Duration::from_millis(rng.random_range(30..700))).await;
        let k = rng.random_range(0..processes.len());
        processes[k].kill9();
        let back = Instant::now();
        processes[k].spawn(args, &env);
        bases.write().unwrap()[k] = processes[k].base.clone();
        // Ready again (for PostgreSQL: its pool and listener connected).
        loop {
            let r = c.get(processes[k].url("/readyz")).send().await;
            if r.is_ok_and(|r| r.status() == 200) {
                break;
            }
            assert!(
                back.elapsed() < Duration::from_secs(60),
                "{label}: process {k} not ready a minute after restart {t}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        worst_recovery = worst_recovery.max(back.elapsed());
        if (t + 1) % 100 == 0 {
            say(&format!("{label}: {} kills", t + 1));
        }
    }
    stop.store(true, Ordering::Relaxed);
    for t in tasks {
        t.await.unwrap();
    }
    let p = std::mem::take(&mut *promised.lock().unwrap());
    assert!(
        p.server_errors.is_empty(),
        "{label}: server errors: {:?}",
        p.server_errors
    );
    let s = &processes[0];
    for case in &p.cases {
        let (st, body) = get_json(&c, s, None, &format!("/v1/cases/{case}")).await;
        assert_eq!(st, 200, "{label}: acknowledged case {case} lost: {body}");
    }
    for job in &p.jobs {
        let j = wait_job(&c, s, None, job, Duration::from_secs(600), terminal).await;
        assert_eq!(j["status"], "succeeded", "{label}: job {job}: {j}");
        let r = c
            .get(s.url(&format!("/v1/jobs/{job}/result")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{label}: job {job}: result lost");
        let result: Value = r.json().await.unwrap();
        assert_eq!(result["format"], "boneset-result/1", "{label}: job {job}");
    }
    // An outcome is written once: at most one "job finished" per job over every run of
    // every process (none when the process died between the commit and the log line).
    let logs: Vec<String> = processes.iter().map(|r| r.log_text()).collect();
    for job in &p.jobs {
        let finished = outcomes_logged(&logs, job);
        assert!(
            finished <= 1,
            "{label}: job {job}: its outcome was written {finished} times"
        );
    }
    // Webhooks: one delivery per job, delivered (repeats of it counted).
    let h = deliveries(&hooks, &p.jobs, Duration::from_secs(120)).await;
    let mut resent = 0;
    for job in &p.jobs {
        let d = h.get(job).cloned().unwrap_or_default();
        let distinct: BTreeSet<&String> = d.iter().collect();
        assert_eq!(
            distinct.len(),
            1,
            "{label}: job {job}: {} webhook deliveries: {d:?}",
            distinct.len()
        );
        resent += d.len() - 1;
    }
    let pushes = match pacs {
        None => None,
        Some(pacs) => {
            let (instances, retried) = pushes_stored_once(label, s, pacs, &p.jobs).await;
            Some((p.jobs.len(), instances, retried))
        }
    };
    Figures {
        pushes,
        trials: n,
        cases: p.cases.len(),
        jobs: p.jobs.len(),
        unanswered: p.unanswered,
        backpressure: p.backpressure,
        resent,
        worst_recovery,
        took: started.elapsed(),
    }
}

fn report(label: &str, f: &Figures) {
    let pushes = match f.pushes {
        Some((n, instances, retried)) => format!(
            "; {n} DICOM pushes delivered, {instances} instances in the archive, each once ({retried} pushes took more than one try)"
        ),
        None => "; DICOM pushes not tried (no Orthanc)".into(),
    };
    say(&format!(
        "{label}: {} kills in {:.0} s: {} cases and {} jobs acknowledged, 0 lost; every job succeeded with its result, none written twice; {} requests unanswered (killed under them, retried), {} job requests told to wait (queue full); one webhook delivery per job, {} of them sent again after a kill (same delivery_id); worst restart-to-ready {:.2} s{pushes}",
        f.trials,
        f.took.as_secs_f64(),
        f.cases,
        f.jobs,
        f.unanswered,
        f.backpressure,
        f.resent,
        f.worst_recovery.as_secs_f64()
    ));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_of_the_sqlite_server_at_random_moments_loses_nothing() {
    let (hook_url, hooks) = hook_receiver().await;
    let pacs = Orthanc::start();
    let mut procs = vec![Server::start(&COMMON_ARGS, &[])];
    let f = run_trials(
        "SQLite",
        &mut procs,
        &COMMON_ARGS,
        pacs.as_ref(),
        hook_url,
        hooks,
    )
    .await;
    report("SQLite, one server", &f);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_of_random_postgres_replicas_at_random_moments_loses_nothing() {
    let Some(db) = ScratchDatabase::create("kill_trials").await else {
        return;
    };
    let (hook_url, hooks) = hook_receiver().await;
    let pacs = Orthanc::start();
    let mut args = vec!["--database", db.url(), "--database-max-connections", "4"];
    args.extend_from_slice(&COMMON_ARGS);
    let mut procs: Vec<Server> = (0..3).map(|_| Server::start(&args, &[])).collect();
    let f = run_trials(
        "PostgreSQL",
        &mut procs,
        &args,
        pacs.as_ref(),
        hook_url,
        hooks,
    )
    .await;
    report("PostgreSQL, three replicas", &f);
}
