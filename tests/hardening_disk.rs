//! A full disk: the data directory on a small tmpfs. Uploads past the space are a `507`
//! problem with `Retry-After`, nothing already stored is harmed, nothing half-written stays,
//! the service recovers when space is freed, and a restart finds everything. Mounting needs
//! root; without it the test says SKIPPED.

mod common;
mod hardening;

use common::*;
use hardening::*;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Unmounts (lazily: the server may still hold files) when dropped.
struct Mount(PathBuf);

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

fn mount_tmpfs(at: &Path, size: &str) -> Option<Mount> {
    let out = match Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
        .arg(at)
        .output()
    {
        Ok(out) => out,
        Err(e) => {
            return boneset_testkit::missing(
                boneset_testkit::Input::Tmpfs,
                format!("cannot run mount ({e}); the full-disk test did not run"),
            )
        }
    };
    if !out.status.success() {
        return boneset_testkit::missing(
            boneset_testkit::Input::Tmpfs,
            format!(
                "cannot mount a tmpfs ({}); the full-disk test did not run",
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        );
    }
    Some(Mount(at.to_path_buf()))
}

/// Fill the file system to the last byte; returns the filler's path.
fn fill(dir: &Path) -> PathBuf {
    use std::io::Write;
    let path = dir.join("filler");
    let mut f = std::fs::File::create(&path).unwrap();
    let block = vec![0xa5u8; 4096];
    while f.write_all(&block).is_ok() {}
    let mut byte = [0u8; 1];
    while f.write_all(&byte).is_ok() {
        byte[0] = byte[0].wrapping_add(1);
    }
    path
}

#[tokio::test]
async fn a_full_disk_is_507_and_loses_nothing_stored() {
    let mut s = Server::start(&["--concurrent-jobs", "0"], &[]);
    s.kill9();
    // The fresh data directory of the server, now on an 8 MB tmpfs.
    let Some(_mount) = mount_tmpfs(&s.data, "8m") else {
        return;
    };
    s.spawn(&["--concurrent-jobs", "0"], &[]);
    let c = client();
    let first = upload_ok(&c, &s, None, &tagged_case("first", 10)).await;
    let job = job_ok(&c, &s, None, &first).await;
    let job_id = job["id"].as_str().unwrap().to_string();
    let mut accepted = vec![first];
    let mut full = None;
    for i in 0..200 {
        let r = upload(&c, &s, None, &tagged_case(&format!("fill-{i}"), 300)).await;
        if r.status() == 201 {
            let v: serde_json::Value = r.json().await.unwrap();
            accepted.push(v["id"].as_str().unwrap().to_string());
            continue;
        }
        let retry = r.headers().get("retry-after").cloned();
        full = Some((problem(r, 507).await, retry));
        break;
    }
    let (p, retry) = full.expect("the 8 MB disk never filled up");
    assert_eq!(p["type"], "urn:boneset:problem:insufficient-storage", "{p}");
    assert!(retry.is_some(), "507 carries Retry-After");
    let report = inspect(&s.data).await;
    println!(
        "full disk: {} uploads accepted, then 507; {} cases stored, {} blobs, {} tmp files",
        accepted.len(),
        report.cases.len(),
        report.blobs,
        report.tmp_files
    );
    assert!(report.problems.is_empty(), "{:#?}", report.problems);
    assert_eq!(report.tmp_files, 0, "the failed write left a partial file");
    let stored: Vec<_> = report.cases.iter().cloned().collect();
    let mut want = accepted.clone();
    want.sort();
    assert_eq!(stored, want, "exactly the accepted cases are stored");
    for id in &accepted {
        assert_eq!(
            get_json(&c, &s, None, &format!("/v1/cases/{id}")).await.0,
            200
        );
    }
    let (st, j) = get_json(&c, &s, None, &format!("/v1/jobs/{job_id}")).await;
    assert_eq!((st, j["status"].as_str()), (200, Some("queued")), "{j}");

    // To the last byte: the database cannot grow either.
    let filler = fill(&s.data);
    problem(
        upload(&c, &s, None, &tagged_case("on-a-full-disk", 2)).await,
        507,
    )
    .await;
    let mut jobs_507 = 0;
    for _ in 0..20 {
        let r = create_job(&c, &s, None, &json!({"case_id": accepted[0]}), None).await;
        match r.status().as_u16() {
            202 => {}
            _ => {
                problem(r, 507).await;
                jobs_507 += 1;
            }
        }
    }
    assert_eq!(get_json(&c, &s, None, "/healthz").await.0, 200);
    for id in &accepted {
        assert_eq!(
            get_json(&c, &s, None, &format!("/v1/cases/{id}")).await.0,
            200
        );
    }
    println!("disk full to the last byte: uploads 507, {jobs_507} of 20 job requests 507, the rest queued");

    // Space freed: the service takes uploads again, without a restart.
    std::fs::remove_file(filler).unwrap();
    accepted.push(upload_ok(&c, &s, None, &tagged_case("after", 2)).await);
    // Acknowledged writes after the full disk are committed, not stuck in a transaction.
    let last = accepted.last().unwrap().clone();
    assert_eq!(
        get_json(&c, &s, None, &format!("/v1/cases/{last}")).await.0,
        200
    );
    let before_restart = inspect(&s.data).await;
    assert_eq!(
        before_restart.jobs.len(),
        1 + 20 - jobs_507,
        "every 202 job is committed"
    );
    s.kill9();
    s.spawn(&["--concurrent-jobs", "0"], &[]);
    let report = inspect(&s.data).await;
    assert!(report.problems.is_empty(), "{:#?}", report.problems);
    for id in &accepted {
        assert!(report.cases.contains(id), "case {id} lost");
    }
    let (st, j) = get_json(&c, &s, None, &format!("/v1/jobs/{job_id}")).await;
    assert_eq!((st, j["status"].as_str()), (200, Some("queued")), "{j}");
    s.kill9();
}
