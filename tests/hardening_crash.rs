//! Crashes: `kill -9` during uploads, during running jobs and inside the transaction that
//! writes a result, then a restart on the same data directory. No accepted case or job is
//! lost, no half-written result is served, nothing unreferenced is left on disk, and the
//! database passes its integrity check; a damaged database is refused at start-up.

mod common;
mod hardening;

use common::*;
use futures_util::StreamExt;
use hardening::*;
use serde_json::Value;
use std::time::{Duration, Instant};

/// Raw multipart bytes of one part.
fn part(boundary: &str, name: &str, bytes: &[u8]) -> Vec<u8> {
    let mut b = format!(
        "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}\"\r\nContent-Type: application/octet-stream\r\n\r\n"
    )
    .into_bytes();
    b.extend_from_slice(bytes);
    b.extend_from_slice(b"\r\n");
    b
}

#[tokio::test]
async fn kill_9_during_uploads_loses_no_accepted_case_and_leaves_nothing_behind() {
    // Slots for every upload below: with the default 4, the stalled upload was sometimes
    // answered 503 before it started (seen in CI), and a refused burst upload is not
    // one the kill interrupted.
    const ARGS: [&str; 4] = ["--concurrent-jobs", "0", "--max-concurrent-uploads", "32"];
    let mut s = Server::start(&ARGS, &[]);
    let c = client();
    let mut accepted = vec![
        upload_ok(&c, &s, None, &tiny_case()).await,
        upload_ok(&c, &s, None, &tagged_case("before-the-kill", 50)).await,
    ];
    // An upload stalled half-way through its body while the server dies.
    let boundary = "hardening-boundary";
    let parts = tagged_case("stalled", 400);
    let mut head = part(boundary, "manifest", &parts[0].1);
    head.extend(part(boundary, "b.ply", &parts[2].1));
    let half = &parts[1].1[..parts[1].1.len() / 2];
    head.extend(part(boundary, "a.stl", half));
    head.truncate(head.len() - 2);
    let body = futures_util::stream::iter([Ok::<Vec<u8>, std::io::Error>(head)])
        .chain(futures_util::stream::pending());
    let stalled = c
        .post(s.url("/v1/cases"))
        .header(
            "content-type",
            format!("multipart/form-data; boundary={boundary}"),
        )
        .body(reqwest::Body::wrap_stream(body))
        .send();
    let stalled = tokio::spawn(stalled);
    // And a burst of whole uploads, some of them in the middle of being stored.
    let mut burst = tokio::task::JoinSet::new();
    for i in 0..16 {
        let (c, url) = (c.clone(), s.url("/v1/cases"));
        let parts = tagged_case(&format!("burst-{i}"), 300);
        burst.spawn(async move {
            let mut form = reqwest::multipart::Form::new();
            for (name, bytes) in parts {
                form = form.part(
                    name.clone(),
                    reqwest::multipart::Part::bytes(bytes).file_name(name),
                );
            }
            let r = c.post(url).multipart(form).send().await.ok()?;
            (r.status() == 201).then_some(())?;
            let v: Value = r.json().await.ok()?;
            Some(v["id"].as_str()?.to_string())
        });
    }
    // Kill as soon as the first of the burst is acknowledged: the rest are mid-flight.
    let mut interrupted = 0;
    while let Some(r) = burst.join_next().await {
        if let Some(id) = r.unwrap() {
            accepted.push(id);
            break;
        }
        interrupted += 1;
    }
    s.kill9();
    while let Some(r) = burst.join_next().await {
        match r.unwrap() {
            Some(id) => accepted.push(id),
            None => interrupted += 1,
        }
    }
    assert!(
        stalled.await.unwrap().is_err(),
        "the stalled upload was cut off"
    );
    // What a kill between an upload's blob writes and its commit leaves (timing makes the
    // burst catch that moment only sometimes): a blob no row names, a partial temporary file.
    let orphan = tagged_stl("orphan", 3);
    let sha = {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(&orphan))
    };
    let orphan_path = s.data.join("blobs").join(&sha[..2]).join(&sha);
    std::fs::create_dir_all(orphan_path.parent().unwrap()).unwrap();
    std::fs::write(&orphan_path, &orphan).unwrap();
    std::fs::write(s.data.join("tmp").join("blob_partial"), &orphan[..100]).unwrap();
    let blobs_at_kill = s.blob_count();
    s.spawn(&ARGS, &[]);
    let report = inspect(&s.data).await;
    println!(
        "kill -9 during uploads: {} accepted, {interrupted} interrupted (+1 stalled), {} cases stored, {blobs_at_kill} blobs at the kill, {} after the restart, {} tmp files",
        accepted.len(),
        report.cases.len(),
        report.blobs,
        report.tmp_files
    );
    assert!(
        interrupted > 0,
        "the kill interrupted no upload; the test proves nothing"
    );
    assert!(report.problems.is_empty(), "{:#?}", report.problems);
    assert_eq!(
        report.tmp_files, 0,
        "partial writes are cleaned at start-up"
    );
    assert!(
        !orphan_path.exists(),
        "an unreferenced blob outlived the restart"
    );
    for id in &accepted {
        assert!(report.cases.contains(id), "accepted case {id} was lost");
        let (st, _) = get_json(&c, &s, None, &format!("/v1/cases/{id}")).await;
        assert_eq!(st, 200, "accepted case {id} is not served");
    }
    // The store still takes uploads and jobs after the crash.
    let case = upload_ok(&c, &s, None, &tagged_case("after-the-kill", 10)).await;
    job_ok(&c, &s, None, &case).await;
}

#[tokio::test]
async fn kill_9_during_running_jobs_loses_no_job() {
    let mut s = Server::start(
        &["--lease-seconds", "1"],
        &[("BONESET_FAILPOINT", "delay_engine=3000")],
    );
    let c = client();
    let phantom = upload_ok(&c, &s, None, &phantom_case(21)).await;
    let tiny = upload_ok(&c, &s, None, &tiny_case()).await;
    let mut ids = Vec::new();
    for case in [&phantom, &tiny, &phantom, &tiny] {
        ids.push(
            job_ok(&c, &s, None, case).await["id"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    let running = wait_job(&c, &s, None, &ids[0], Duration::from_secs(20), |j| {
        j["status"] == "running"
    })
    .await;
    assert_eq!(running["attempt"], 1);
    s.kill9();
    let before = inspect(&s.data).await;
    assert!(before.problems.is_empty(), "{:#?}", before.problems);
    assert_eq!(before.jobs.len(), 4, "every accepted job is in the store");
    s.spawn(&["--lease-seconds", "1", "--concurrent-jobs", "2"], &[]);
    let mut done = Vec::new();
    for id in &ids {
        done.push(wait_job(&c, &s, None, id, Duration::from_secs(300), terminal).await);
    }
    println!(
        "kill -9 during a running job: jobs {:?}",
        done.iter()
            .map(|j| format!("{}/attempt {}", j["status"], j["attempt"]))
            .collect::<Vec<_>>()
    );
    assert_eq!(
        done[0]["attempt"], 2,
        "the killed run ran again: {}",
        done[0]
    );
    for j in [&done[0], &done[2]] {
        assert_eq!(j["status"], "succeeded", "{j}");
        let id = j["id"].as_str().unwrap();
        let (st, r) = get_json(&c, &s, None, &format!("/v1/jobs/{id}/result")).await;
        assert_eq!((st, r["format"].as_str()), (200, Some("boneset-result/1")));
    }
    for j in [&done[1], &done[3]] {
        assert!(j["status"] != "canceled", "{j}");
    }
    let after = inspect(&s.data).await;
    assert!(after.problems.is_empty(), "{:#?}", after.problems);
}

#[tokio::test]
async fn kill_9_inside_the_result_write_never_serves_half_a_result() {
    let mut s = Server::start(
        &["--lease-seconds", "1"],
        &[("BONESET_STORE_FAILPOINT", "abort_in_result_write")],
    );
    let c = client();
    let case = upload_ok(&c, &s, None, &phantom_case(23)).await;
    let id = job_ok(&c, &s, None, &case).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let exit = s.wait_exit(Duration::from_secs(120));
    assert!(
        exit.is_some_and(|e| !e.success()),
        "the failpoint kills the process while the result is written: {exit:?}"
    );
    let crashed = inspect(&s.data).await;
    assert!(crashed.problems.is_empty(), "{:#?}", crashed.problems);
    assert_eq!(
        crashed.jobs,
        [(id.clone(), "running".to_string())],
        "the interrupted transaction left neither a status nor a result"
    );
    s.spawn(&["--lease-seconds", "1"], &[]);
    // Until the job ran again there is no result, not half of one.
    let r = c
        .get(s.url(&format!("/v1/jobs/{id}/result")))
        .send()
        .await
        .unwrap();
    if r.status() != 200 {
        problem(r, 409).await;
    }
    let j = wait_job(&c, &s, None, &id, Duration::from_secs(300), terminal).await;
    assert_eq!(
        (j["status"].as_str(), j["attempt"].as_i64()),
        (Some("succeeded"), Some(2)),
        "{j}"
    );
    let r = c
        .get(s.url(&format!("/v1/jobs/{id}/result")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let etag = r.headers()["etag"].to_str().unwrap().to_string();
    let body = r.bytes().await.unwrap();
    let doc: Value = serde_json::from_slice(&body).expect("the whole result document");
    assert_eq!(doc["format"], "boneset-result/1");
    use sha2::Digest;
    assert_eq!(
        etag,
        format!("\"{}\"", hex::encode(sha2::Sha256::digest(&body)))
    );
    let after = inspect(&s.data).await;
    assert!(after.problems.is_empty(), "{:#?}", after.problems);
    println!("kill -9 inside the result write: job re-ran (attempt 2), result whole ({} bytes), integrity ok", body.len());
}

#[tokio::test]
async fn a_damaged_database_is_refused_at_start_up() {
    let mut s = Server::start(&["--concurrent-jobs", "0"], &[]);
    let c = client();
    for i in 0..20 {
        let case = upload_ok(&c, &s, None, &tagged_case(&format!("fill-{i}"), 2)).await;
        job_ok(&c, &s, None, &case).await;
    }
    assert!(
        s.terminate(Duration::from_secs(20)),
        "clean stop checkpoints the WAL"
    );
    let db = s.data.join("boneset.sqlite3");
    let mut bytes = std::fs::read(&db).unwrap();
    assert!(bytes.len() >= 3 * 4096, "{} bytes", bytes.len());
    // Keep the header (page 1) so it is still a SQLite file; scramble the b-tree pages.
    for (i, b) in bytes[4096..].iter_mut().enumerate() {
        if i % 7 == 0 {
            *b = (i % 251) as u8;
        }
    }
    std::fs::write(&db, &bytes).unwrap();
    let log = s.data.with_file_name("refused.log");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_boneset"))
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(&s.data)
        .env_remove("BONESET_MODE")
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break Some(st);
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let err = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        status.is_some_and(|st| !st.success()),
        "started on a damaged database:\n{err}"
    );
    assert!(err.contains("integrity check failed"), "{err}");
}
