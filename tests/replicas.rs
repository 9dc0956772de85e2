//! Several `boneset serve` replicas on one PostgreSQL database: jobs posted round-robin run
//! exactly once, any replica serves any job, a replica killed with `kill -9` loses its job to
//! another after the lease, progress streams work from a replica that runs nothing, and a
//! replica keeps nothing on local disk. Each test has its own fresh database; without a
//! PostgreSQL server the tests say SKIPPED and pass (fail with BONESET_REQUIRE_POSTGRES=1).

mod common;

use boneset::store::postgres::scratch::ScratchDatabase;
use common::*;
use serde_json::Value;
use std::time::{Duration, Instant};

/// `boneset serve` flags for a replica on `db`, plus `extra`.
fn pg_args<'a>(db: &'a ScratchDatabase, extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = vec![
        "--database",
        db.url(),
        "--database-max-connections",
        "4",
        // Two cores for everything: one engine thread per replica.
        "--engine-threads",
        "1",
    ];
    a.extend_from_slice(extra);
    a
}

/// How many times each replica's log says it started `job_id`.
fn starts(replicas: &[Server], job_id: &str) -> Vec<usize> {
    replicas
        .iter()
        .map(|r| {
            r.log_text()
                .lines()
                .filter(|l| l.contains("\"job started\"") && l.contains(job_id))
                .count()
        })
        .collect()
}

/// GET a result: (status, ETag, body bytes).
async fn result(c: &reqwest::Client, s: &Server, id: &str) -> (u16, String, Vec<u8>) {
    let r = c
        .get(s.url(&format!("/v1/jobs/{id}/result")))
        .send()
        .await
        .unwrap();
    let st = r.status().as_u16();
    let etag = r
        .headers()
        .get("etag")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    (st, etag, r.bytes().await.unwrap().to_vec())
}

async fn db_count(db: &ScratchDatabase, sql: &str) -> i64 {
    let pool = sqlx::PgPool::connect(db.url()).await.unwrap();
    let n = sqlx::query_scalar(sql).fetch_one(&pool).await.unwrap();
    pool.close().await;
    n
}

#[tokio::test]
async fn thirty_jobs_on_three_replicas_complete_exactly_once() {
    let Some(db) = ScratchDatabase::create("thirty_jobs_on_three_replicas").await else {
        return;
    };
    let replicas: Vec<Server> = (0..3)
        .map(|_| Server::start(&pg_args(&db, &[]), &[]))
        .collect();
    let c = client();
    // One real case uploaded through each replica; every job runs a case uploaded elsewhere.
    let mut cases = Vec::new();
    for (i, r) in replicas.iter().enumerate() {
        cases.push(upload_ok(&c, r, None, &phantom_case(11 + i as u64)).await);
    }
    let started = Instant::now();
    let mut ids = Vec::new();
    for i in 0..30 {
        let j = job_ok(&c, &replicas[i % 3], None, &cases[(i + 1) % 3]).await;
        ids.push(j["id"].as_str().unwrap().to_string());
    }
    for (i, id) in ids.iter().enumerate() {
        let j = wait_job(
            &c,
            &replicas[(i + 2) % 3],
            None,
            id,
            Duration::from_secs(600),
            terminal,
        )
        .await;
        assert_eq!(j["status"], "succeeded", "{j}");
        assert_eq!(j["attempt"], 1, "no job ran twice: {j}");
    }
    let elapsed = started.elapsed();
    // Any replica serves any result, byte for byte the same, with the same strong ETag.
    for id in &ids {
        let first = result(&c, &replicas[0], id).await;
        assert_eq!(first.0, 200, "{}", String::from_utf8_lossy(&first.2));
        assert!(
            first.1.starts_with('"') && first.1.len() == 66,
            "{}",
            first.1
        );
        for r in &replicas[1..] {
            assert_eq!(result(&c, r, id).await, first);
        }
        let doc: Value = serde_json::from_slice(&first.2).unwrap();
        assert_eq!(doc["format"], "boneset-result/1");
    }
    // One result row per job; every job started exactly once over all replicas.
    assert_eq!(db_count(&db, "SELECT COUNT(*) FROM results").await, 30);
    assert_eq!(
        db_count(&db, "SELECT COUNT(DISTINCT job_id) FROM results").await,
        30
    );
    assert_eq!(
        db_count(&db, "SELECT COUNT(*) FROM jobs WHERE status = 'succeeded'").await,
        30
    );
    let mut per_replica = [0usize; 3];
    for id in &ids {
        let s = starts(&replicas, id);
        assert_eq!(s.iter().sum::<usize>(), 1, "job {id} started {s:?} times");
        for (k, n) in s.iter().enumerate() {
            per_replica[k] += n;
        }
    }
    say(&format!(
        "replicas: 30 jobs on 3 replicas: 30 succeeded, 30 results, 0 run twice; jobs run per replica {per_replica:?}; {:.1} s",
        elapsed.as_secs_f64()
    ));
    assert!(
        per_replica.iter().filter(|n| **n > 0).count() >= 2,
        "the work was shared: {per_replica:?}"
    );
}

#[tokio::test]
async fn kill_9_of_the_running_replica_hands_its_job_to_another() {
    let Some(db) = ScratchDatabase::create("kill_9_of_the_running_replica").await else {
        return;
    };
    // Short leases so the take-over is quick; the delay keeps the job running long enough
    // to kill its replica mid-run.
    let args = pg_args(&db, &["--lease-seconds", "2"]);
    let env = [("BONESET_FAILPOINT", "delay_engine=4000")];
    let mut replicas: Vec<Server> = (0..3).map(|_| Server::start(&args, &env)).collect();
    let c = client();
    let case = upload_ok(&c, &replicas[0], None, &phantom_case(11)).await;
    let job = job_ok(&c, &replicas[1], None, &case).await;
    let id = job["id"].as_str().unwrap().to_string();
    wait_job(&c, &replicas[2], None, &id, Duration::from_secs(30), |j| {
        j["status"] == "running"
    })
    .await;
    let deadline = Instant::now() + Duration::from_secs(10);
    let victim = loop {
        if let Some(k) = starts(&replicas, &id).iter().position(|n| *n == 1) {
            break k;
        }
        assert!(Instant::now() < deadline, "no replica logged the start");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    replicas[victim].kill9();
    let killed = Instant::now();
    let survivor = (victim + 1) % 3;
    let j = wait_job(
        &c,
        &replicas[survivor],
        None,
        &id,
        Duration::from_secs(600),
        terminal,
    )
    .await;
    let took = killed.elapsed();
    assert_eq!(j["status"], "succeeded", "{j}");
    assert_eq!(j["attempt"], 2, "ran again after the kill: {j}");
    let s = starts(&replicas, &id);
    assert_eq!(s[victim], 1, "{s:?}");
    assert_eq!(s.iter().sum::<usize>(), 2, "one take-over, no more: {s:?}");
    let others: Vec<usize> = (0..3).filter(|k| *k != victim).collect();
    let a = result(&c, &replicas[others[0]], &id).await;
    let b = result(&c, &replicas[others[1]], &id).await;
    assert_eq!(a.0, 200);
    assert_eq!(a, b, "both survivors serve the same result");
    assert_eq!(db_count(&db, "SELECT COUNT(*) FROM results").await, 1);
    say(&format!(
        "replicas: kill -9 of replica {victim} while running: taken over and succeeded on attempt 2 after {:.1} s (lease 2 s, engine delay 4 s)",
        took.as_secs_f64()
    ));
}

#[tokio::test]
async fn sigterm_hands_the_job_back_and_notify_wakes_another_replica_at_once() {
    let Some(db) = ScratchDatabase::create("sigterm_hands_back").await else {
        return;
    };
    // A long run on the first replica; the second polls only once a minute, so only the
    // NOTIFY of the hand-back can make it claim quickly (the lease is 30 s).
    let mut first = Server::start(
        &pg_args(&db, &["--shutdown-grace-seconds", "1"]),
        &[("BONESET_FAILPOINT", "delay_engine=60000")],
    );
    let c = client();
    let case = upload_ok(&c, &first, None, &phantom_case(11)).await;
    let job = job_ok(&c, &first, None, &case).await;
    let id = job["id"].as_str().unwrap().to_string();
    wait_job(&c, &first, None, &id, Duration::from_secs(30), |j| {
        j["status"] == "running"
    })
    .await;
    let second = Server::start(&pg_args(&db, &["--poll-ms", "60000"]), &[]);
    let t = Instant::now();
    assert!(
        first.terminate(Duration::from_secs(30)),
        "clean exit on SIGTERM:\n{}",
        first.log_text()
    );
    assert!(
        first.log_text().contains("handed back"),
        "{}",
        first.log_text()
    );
    let j = wait_job(&c, &second, None, &id, Duration::from_secs(120), terminal).await;
    let took = t.elapsed();
    assert_eq!(j["status"], "succeeded", "{j}");
    assert_eq!(j["attempt"], 2, "{j}");
    assert_eq!(starts(&[second], &id), vec![1]);
    assert!(
        took < Duration::from_secs(20),
        "claimed on the NOTIFY, not after the lease or a poll: {took:?}"
    );
    say(&format!(
        "replicas: SIGTERM hand-back taken over by the other replica (poll 60 s, lease 30 s) and finished {:.1} s after the signal",
        took.as_secs_f64()
    ));
}

#[tokio::test]
async fn a_replica_that_runs_nothing_streams_a_job_running_elsewhere() {
    let Some(db) = ScratchDatabase::create("stream_from_any_replica").await else {
        return;
    };
    // The worker heartbeats every second (lease 3 s), so its progress reaches the row; the
    // pause after each engine step makes the run last several heartbeats.
    let worker = Server::start(
        &pg_args(&db, &["--lease-seconds", "3"]),
        &[("BONESET_FAILPOINT", "slow_progress=200")],
    );
    let front = Server::start(&pg_args(&db, &["--concurrent-jobs", "0"]), &[]);
    let c = client();
    let case = upload_ok(&c, &front, None, &phantom_case(12)).await;
    let job = job_ok(&c, &front, None, &case).await;
    let id = job["id"].as_str().unwrap().to_string();
    let events = read_sse(
        &c,
        &front,
        None,
        &format!("/v1/jobs/{id}/events"),
        None,
        Duration::from_secs(300),
    )
    .await;
    assert!(events.len() >= 2, "{events:?}");
    assert_eq!(events[0].event, "snapshot", "{events:?}");
    assert_eq!(events[0].data["id"], id.as_str());
    let last = events.last().unwrap();
    assert_eq!(last.event, "terminal", "{events:?}");
    assert_eq!(last.data["status"], "succeeded", "{events:?}");
    assert_eq!(
        events.iter().filter(|e| e.event == "terminal").count(),
        1,
        "{events:?}"
    );
    let progress: Vec<f64> = events
        .iter()
        .filter(|e| e.event == "progress")
        .map(|e| e.data["progress"].as_f64().unwrap())
        .collect();
    assert!(
        progress.windows(2).all(|w| w[0] <= w[1]),
        "progress only grows: {progress:?}"
    );
    assert!(
        progress.len() >= 2 && progress.iter().all(|p| (0.0..=1.0).contains(p)),
        "progress from the other replica reached this stream: {progress:?}"
    );
    say(&format!(
        "replicas: SSE on a replica that runs nothing: snapshot, {} progress events {progress:?}, terminal",
        progress.len()
    ));
    assert_eq!(starts(&[front], &id), vec![0], "the front end ran nothing");
    assert_eq!(starts(&[worker], &id), vec![1]);
}

#[tokio::test]
async fn replicas_keep_nothing_on_local_disk_and_deletion_removes_the_patient_data() {
    let Some(db) = ScratchDatabase::create("replicas_are_stateless").await else {
        return;
    };
    // Configured by environment only, as in a container.
    let env = [
        ("BONESET_DATABASE_URL", db.url()),
        ("BONESET_DATABASE_MAX_CONNECTIONS", "4"),
    ];
    let mut first = Server::start(&["--engine-threads", "1"], &env);
    let c = client();
    let case = upload_ok(&c, &first, None, &phantom_case(13)).await;
    let job = job_ok(&c, &first, None, &case).await;
    let id = job["id"].as_str().unwrap().to_string();
    let j = wait_job(&c, &first, None, &id, Duration::from_secs(600), terminal).await;
    assert_eq!(j["status"], "succeeded", "{j}");
    let before = result(&c, &first, &id).await;
    first.kill9();
    let files: Vec<_> = walk(&first.data);
    assert!(
        files.is_empty(),
        "a replica writes nothing locally: {files:?}"
    );
    // A brand-new replica (empty data directory) serves everything.
    let second = Server::start(&["--engine-threads", "1"], &env);
    assert_eq!(result(&c, &second, &id).await, before);
    let glb = c
        .get(second.url(&format!("/v1/jobs/{id}/solutions/1/scene.glb")))
        .send()
        .await
        .unwrap();
    assert_eq!(glb.status(), 200);
    assert_eq!(glb.headers()["content-type"], "model/gltf-binary");
    assert!(db_count(&db, "SELECT COUNT(*) FROM blobs").await > 0);
    let r = c
        .delete(second.url(&format!("/v1/cases/{case}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    assert_eq!(
        db_count(&db, "SELECT COUNT(*) FROM blobs").await,
        0,
        "meshes, manifest and result are gone with the case"
    );
    let (st, _) = get_json(&c, &second, None, &format!("/v1/jobs/{id}")).await;
    assert_eq!(st, 404);
}

/// Every file under `dir` (none when it does not exist).
fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk(&p));
            } else {
                out.push(p);
            }
        }
    }
    out
}
