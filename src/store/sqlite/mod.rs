//! The embedded store: SQLite in WAL mode for rows, content-addressed files for blobs.
//!
//! One process owns a data directory. Writes go through a single-connection pool, so write
//! transactions never race each other for SQLite's lock (no `SQLITE_BUSY` on upgrade);
//! reads use a separate pool and run concurrently thanks to WAL.
//!
//! By concern: `migrations` (schema, integrity checks), `blobs` (the files), `cases`,
//! `jobs` (queue, leases, results), `deliveries` (webhooks), `dicom` (DICOMweb pushes),
//! `listing` (listings and labels); here opening, the errors, housekeeping (ping, purge,
//! stats, close) and the `JobStore` implementation that calls them.

mod blobs;
mod cases;
mod deliveries;
mod dicom;
mod jobs;
mod listing;
mod migrations;

use super::rows::*;
use super::*;
use crate::lifecycle::{self, Event, JobState};
use crate::util::{new_id, now_ms, sha256_hex};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::SqlitePool;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// SQLite rows plus blob files under one data directory.
pub struct SqliteStore {
    reader: SqlitePool,
    writer: SqlitePool,
    blobs: PathBuf,
    tmp: PathBuf,
    /// Serialises blob writes against blob garbage collection (single process).
    blob_lock: tokio::sync::Mutex<()>,
    /// Tests only: die inside the transaction that writes a result (see [`STORE_FAILPOINT`]).
    #[cfg(any(test, feature = "test-support"))]
    abort_in_result_write: bool,
}

/// Hidden test setting: `abort_in_result_write` kills the process (as `kill -9` would) after
/// a result row is inserted and before its transaction commits, to prove that a half-written
/// result is never served. Test builds only (like `jobs::failpoint`): the service binary
/// never reads it.
#[cfg(any(test, feature = "test-support"))]
pub const STORE_FAILPOINT: &str = "BONESET_STORE_FAILPOINT";

fn db_err(e: sqlx::Error) -> StoreError {
    match &e {
        sqlx::Error::PoolTimedOut => StoreError::Busy,
        sqlx::Error::Database(d) if matches!(d.code().as_deref(), Some("5") | Some("6")) => {
            StoreError::Busy
        }
        // SQLITE_FULL: the disk holding the database or its WAL is full.
        sqlx::Error::Database(d) if d.code().as_deref() == Some("13") => {
            StoreError::Full(d.message().to_string())
        }
        _ => StoreError::Db(e.to_string()),
    }
}

/// Opening reads the schema, so a damaged schema page fails here, before the integrity check
/// (SQLITE_CORRUPT 11, SQLITE_NOTADB 26): refuse with the same advice.
fn connect_err(e: sqlx::Error) -> StoreError {
    match &e {
        sqlx::Error::Database(d) if matches!(d.code().as_deref(), Some("11") | Some("26")) => {
            StoreError::Corrupt(format!(
                "integrity check failed: {}; restore the data directory from a backup",
                d.message()
            ))
        }
        _ => db_err(e),
    }
}

fn io_err(e: std::io::Error) -> StoreError {
    match e.kind() {
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded => {
            StoreError::Full(e.to_string())
        }
        _ => StoreError::Io(e.to_string()),
    }
}

impl SqliteStore {
    /// Open (creating if needed) the store in `dir` and bring its schema up to date.
    pub async fn open(dir: &Path) -> StoreResult<SqliteStore> {
        let blobs = dir.join("blobs");
        let tmp = dir.join("tmp");
        for d in [dir, &blobs, &tmp] {
            tokio::fs::create_dir_all(d).await.map_err(io_err)?;
        }
        // Leftovers of writes interrupted by a crash; never referenced by a row.
        if let Ok(mut rd) = tokio::fs::read_dir(&tmp).await {
            while let Ok(Some(e)) = rd.next_entry().await {
                let _ = tokio::fs::remove_file(e.path()).await;
            }
        }
        let opts = SqliteConnectOptions::from_str("sqlite:")
            .map_err(db_err)?
            .filename(dir.join("boneset.sqlite3"))
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: a job acknowledged with 202 survives power loss, not only kill -9.
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(std::time::Duration::from_secs(5));
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .acquire_timeout(std::time::Duration::from_secs(10))
            // A COMMIT that fails with SQLITE_FULL is rolled back by SQLite itself; sqlx's
            // rollback then fails and leaves its depth at 1, so every later "transaction" is
            // a savepoint inside one that never commits: acknowledged writes, lost at the
            // next restart. Never reuse a connection that comes back still in a transaction.
            .after_release(|conn, _| {
                Box::pin(async move {
                    // Ordered after the rollback a dropped transaction queued.
                    sqlx::query("SELECT 1").execute(&mut *conn).await?;
                    Ok(!sqlx::Connection::is_in_transaction(conn))
                })
            })
            .connect_with(opts.clone())
            .await
            .map_err(connect_err)?;
        let reader = SqlitePoolOptions::new()
            .max_connections(4)
            .acquire_timeout(std::time::Duration::from_secs(10))
            .connect_with(opts.read_only(true))
            .await
            .map_err(connect_err)?;
        let store = SqliteStore {
            reader,
            writer,
            blobs,
            tmp,
            blob_lock: Default::default(),
            #[cfg(any(test, feature = "test-support"))]
            abort_in_result_write: std::env::var(STORE_FAILPOINT).as_deref()
                == Ok("abort_in_result_write"),
        };
        #[cfg(any(test, feature = "test-support"))]
        if store.abort_in_result_write {
            tracing::warn!("store failpoint abort_in_result_write is on (tests only)");
        }
        store.check_integrity().await?;
        store.migrate().await?;
        let swept = store.sweep_orphan_blobs().await?;
        if swept > 0 {
            tracing::info!(
                blobs = swept,
                "removed blobs of uploads interrupted by a crash"
            );
        }
        Ok(store)
    }
}

async fn ping(s: &SqliteStore) -> StoreResult<()> {
    sqlx::query("SELECT 1")
        .execute(&s.reader)
        .await
        .map_err(db_err)?;
    Ok(())
}

async fn purge(s: &SqliteStore, cutoff_ms: i64) -> StoreResult<(u64, u64)> {
    let _guard = s.blob_lock.lock().await;
    let mut tx = s.writer.begin().await.map_err(db_err)?;
    let jobs = sqlx::query(&format!(
        "DELETE FROM jobs WHERE status IN ({}) AND finished_at < ?",
        sql::statuses(true)
    ))
    .bind(cutoff_ms)
    .execute(&mut *tx)
    .await
    .map_err(db_err)?
    .rows_affected();
    let cases: Vec<String> = sqlx::query_scalar(
        "SELECT id FROM cases c WHERE created_at < ? AND NOT EXISTS (SELECT 1 FROM jobs j WHERE j.case_id = c.id)",
    )
    .bind(cutoff_ms)
    .fetch_all(&mut *tx)
    .await
    .map_err(db_err)?;
    let mut shas = Vec::new();
    for id in &cases {
        shas.extend(SqliteStore::case_shas(&mut tx, id).await?);
        sqlx::query("DELETE FROM cases WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
    }
    tx.commit().await.map_err(db_err)?;
    s.gc_blobs(&shas).await?;
    Ok((jobs, cases.len() as u64))
}

async fn stats(s: &SqliteStore) -> StoreResult<StoreStats> {
    let per_status: Vec<(String, i64)> =
        sqlx::query_as("SELECT status, COUNT(*) FROM jobs GROUP BY status")
            .fetch_all(&s.reader)
            .await
            .map_err(db_err)?;
    let cases: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM cases")
        .fetch_one(&s.reader)
        .await
        .map_err(db_err)?;
    let pending: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM deliveries WHERE state = 'pending'")
            .fetch_one(&s.reader)
            .await
            .map_err(db_err)?;
    Ok(StoreStats::from_counts(per_status, cases, pending))
}

impl_job_store!(
    SqliteStore,
    async fn close(&self) {
        // Everything into the database file itself before the pools go: a stopped service's
        // data directory is then one file to back up, whether or not closing the last
        // connection would have checkpointed (it did not always under load).
        if let Err(e) = sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
            .execute(&self.writer)
            .await
        {
            tracing::warn!(error = %e, "checkpoint at shutdown failed; the WAL file stays beside the database");
        }
        self.reader.close().await;
        self.writer.close().await;
    }
);

#[cfg(test)]
mod tests {
    use super::*;

    /// The contract suite, each check on a fresh store in a temporary directory.
    mod meets_the_contract {
        use super::*;

        async fn fresh(_test: &str) -> Option<(tempfile::TempDir, SqliteStore)> {
            let dir = tempfile::tempdir().unwrap();
            let store = SqliteStore::open(dir.path()).await.unwrap();
            Some((dir, store))
        }

        crate::store::contract::contract_tests!(fresh);
    }

    #[tokio::test]
    async fn failed_case_insert_leaves_no_blob() {
        let root = tempfile::tempdir().unwrap();
        let s = SqliteStore::open(root.path()).await.unwrap();
        let bytes = CaseBytes {
            manifest: b"{}".to_vec(),
            files: [("a.stl".to_string(), b"mesh".to_vec())].into(),
        };
        let file = |name: &str, b: &[u8]| CaseFile {
            name: name.into(),
            sha256: sha256_hex(b),
            size: b.len() as u64,
        };
        let rec = CaseRecord {
            id: "c1".into(),
            tenant: "t".into(),
            created_at: 0,
            fragments: vec![],
            parameters: serde_json::json!({}),
            manifest: file("manifest", b"{}"),
            // The same part twice violates the primary key after the blobs were written.
            files: vec![file("a.stl", b"mesh"), file("a.stl", b"mesh")],
            labels: Labels::new(),
        };
        assert!(s.put_case(rec, bytes).await.is_err());
        let mut left = 0;
        for e in std::fs::read_dir(root.path().join("blobs")).unwrap() {
            left += std::fs::read_dir(e.unwrap().path()).unwrap().count();
        }
        assert_eq!(left, 0);
    }
}
