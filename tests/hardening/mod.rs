//! Helpers of the hardening tests (crash, disk, load, security): looking into a data
//! directory from outside the server, as an operator would after a crash.
#![allow(dead_code)]

use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{ConnectOptions, Connection, Row};
use std::collections::BTreeSet;
use std::path::Path;

/// What a data directory holds, and everything wrong with it.
#[derive(Debug, Default)]
pub struct StoreReport {
    /// Case ids.
    pub cases: BTreeSet<String>,
    /// Job ids with their status.
    pub jobs: Vec<(String, String)>,
    /// Blob files on disk.
    pub blobs: usize,
    /// Files left in `tmp/`.
    pub tmp_files: usize,
    /// Integrity problems; empty when the store is sound.
    pub problems: Vec<String>,
}

fn sha256_hex(b: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(b))
}

/// Open the SQLite database read-only and check it: `PRAGMA integrity_check`, foreign keys,
/// every referenced blob present with its hash, every succeeded job with a whole result
/// (JSON, hash matching) and no result without a succeeded job, no unreferenced blob.
pub async fn inspect(data: &Path) -> StoreReport {
    let mut r = StoreReport::default();
    let mut db = SqliteConnectOptions::new()
        .filename(data.join("boneset.sqlite3"))
        .read_only(true)
        .connect()
        .await
        .expect("open the database read-only");
    let check: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_all(&mut db)
        .await
        .unwrap();
    if check != ["ok"] {
        r.problems.push(format!("integrity_check: {check:?}"));
    }
    let fk = sqlx::query("PRAGMA foreign_key_check")
        .fetch_all(&mut db)
        .await
        .unwrap();
    if !fk.is_empty() {
        r.problems
            .push(format!("foreign_key_check: {} orphan rows", fk.len()));
    }
    r.cases = sqlx::query_scalar("SELECT id FROM cases")
        .fetch_all(&mut db)
        .await
        .unwrap()
        .into_iter()
        .collect();
    r.jobs = sqlx::query_as("SELECT id, status FROM jobs ORDER BY seq")
        .fetch_all(&mut db)
        .await
        .unwrap();
    let shas: BTreeSet<String> =
        sqlx::query_scalar("SELECT manifest_sha256 FROM cases UNION SELECT sha256 FROM case_files")
            .fetch_all(&mut db)
            .await
            .unwrap()
            .into_iter()
            .collect();
    for sha in &shas {
        match std::fs::read(data.join("blobs").join(&sha[..2]).join(sha)) {
            Ok(b) if sha256_hex(&b) == *sha => {}
            Ok(_) => r
                .problems
                .push(format!("blob {sha} does not match its hash")),
            Err(e) => r.problems.push(format!("blob {sha} is missing: {e}")),
        }
    }
    for dir in std::fs::read_dir(data.join("blobs"))
        .into_iter()
        .flatten()
        .flatten()
    {
        for f in std::fs::read_dir(dir.path())
            .into_iter()
            .flatten()
            .flatten()
        {
            r.blobs += 1;
            let name = f.file_name().to_string_lossy().to_string();
            if !shas.contains(&name) {
                r.problems
                    .push(format!("blob {name} is referenced by no case"));
            }
        }
    }
    r.tmp_files = std::fs::read_dir(data.join("tmp"))
        .map(|d| d.count())
        .unwrap_or(0);
    let rows = sqlx::query(
        "SELECT j.id, j.status, r.body, r.sha256 FROM jobs j LEFT JOIN results r ON r.job_id = j.id",
    )
    .fetch_all(&mut db)
    .await
    .unwrap();
    for row in rows {
        let id: String = row.get(0);
        let status: String = row.get(1);
        let body: Option<String> = row.get(2);
        let sha: Option<String> = row.get(3);
        match (status.as_str(), body) {
            ("succeeded", Some(b)) => {
                if Some(sha256_hex(b.as_bytes())) != sha {
                    r.problems.push(format!("job {id}: result hash mismatch"));
                }
                if serde_json::from_str::<serde_json::Value>(&b).is_err() {
                    r.problems
                        .push(format!("job {id}: result is not whole JSON"));
                }
            }
            ("succeeded", None) => r
                .problems
                .push(format!("job {id}: succeeded without a result")),
            (s, Some(_)) => r.problems.push(format!("job {id}: {s} but has a result")),
            _ => {}
        }
    }
    let _ = db.close().await;
    r
}

/// A binary STL of a box whose 80-byte header carries `tag` (distinct bytes per upload, so
/// content-addressed blobs are not shared) and `copies` repetitions of its 12 triangles
/// (about 600 bytes per copy).
pub fn tagged_stl(tag: &str, copies: usize) -> Vec<u8> {
    let mesh = crate::common::box_mesh([0.0; 3], 20.0);
    let mut big = mesh.clone();
    for _ in 1..copies {
        big.triangles.extend_from_slice(&mesh.triangles);
    }
    let mut b = boneset_io::encode_mesh(&big, boneset_io::MeshFormat::StlBinary).unwrap();
    let t = tag.as_bytes();
    b[..t.len().min(80)].copy_from_slice(&t[..t.len().min(80)]);
    b
}

/// The tiny two-fragment case with a distinct, `copies`-sized first mesh.
pub fn tagged_case(tag: &str, copies: usize) -> crate::common::Parts {
    let mut parts = crate::common::tiny_case();
    parts[1].1 = tagged_stl(tag, copies);
    parts
}

/// A multipart form of parts with their names sent raw (as curl does).
pub fn multipart(parts: &crate::common::Parts) -> reqwest::multipart::Form {
    let mut form = reqwest::multipart::Form::new().percent_encode_noop();
    for (name, bytes) in parts {
        form = form.part(
            name.clone(),
            reqwest::multipart::Part::bytes(bytes.clone()).file_name(name.clone()),
        );
    }
    form
}

/// p-th percentile (0-100) of sorted samples.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}
