//! The embedded store: SQLite in WAL mode for rows, content-addressed files for blobs.
//!
//! One process owns a data directory. Writes go through a single-connection pool, so write
//! transactions never race each other for SQLite's lock (no `SQLITE_BUSY` on upgrade);
//! reads use a separate pool and run concurrently thanks to WAL.

mod dicom;
mod listing;

use super::*;
use crate::jobs::lifecycle::{self, Event, JobState};
use crate::util::{new_id, now_ms, sha256_hex};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteRow, SqliteSynchronous,
};
use sqlx::{Row, SqlitePool};
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Versioned schema migrations, applied in order inside one transaction each. Hand-rolled
/// (a `schema_migrations` table) rather than sqlx's `migrate!`, which needs the macros feature
/// and a compile-time view of the files.
const MIGRATIONS: &[(i64, &str)] = &[
    (
        1,
        r#"
CREATE TABLE cases (
  id TEXT PRIMARY KEY,
  tenant TEXT NOT NULL,
  created_at INTEGER NOT NULL,
  fragments TEXT NOT NULL,
  parameters TEXT NOT NULL,
  manifest_sha256 TEXT NOT NULL,
  manifest_size INTEGER NOT NULL
);
CREATE INDEX cases_tenant ON cases(tenant, id);
CREATE TABLE case_files (
  case_id TEXT NOT NULL REFERENCES cases(id) ON DELETE CASCADE,
  name TEXT NOT NULL,
  sha256 TEXT NOT NULL,
  size INTEGER NOT NULL,
  PRIMARY KEY (case_id, name)
);
CREATE INDEX case_files_sha ON case_files(sha256);
CREATE TABLE jobs (
  seq INTEGER PRIMARY KEY AUTOINCREMENT,
  id TEXT NOT NULL UNIQUE,
  tenant TEXT NOT NULL,
  case_id TEXT NOT NULL REFERENCES cases(id),
  status TEXT NOT NULL,
  progress REAL NOT NULL DEFAULT 0,
  stage TEXT,
  parameters TEXT NOT NULL,
  attempt INTEGER NOT NULL DEFAULT 0,
  lost_leases INTEGER NOT NULL DEFAULT 0,
  lease_owner TEXT,
  lease_until INTEGER,
  cancel_requested INTEGER NOT NULL DEFAULT 0,
  created_at INTEGER NOT NULL,
  started_at INTEGER,
  finished_at INTEGER,
  error TEXT,
  webhook_url TEXT,
  webhook_secret TEXT
);
CREATE INDEX jobs_queue ON jobs(status, seq);
CREATE INDEX jobs_tenant ON jobs(tenant, id);
CREATE INDEX jobs_case ON jobs(case_id);
CREATE TABLE results (
  job_id TEXT PRIMARY KEY REFERENCES jobs(id) ON DELETE CASCADE,
  body TEXT NOT NULL,
  sha256 TEXT NOT NULL
);
CREATE TABLE idempotency_keys (
  tenant TEXT NOT NULL,
  key TEXT NOT NULL,
  request_sha256 TEXT NOT NULL,
  job_id TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
  created_at INTEGER NOT NULL,
  PRIMARY KEY (tenant, key)
);
CREATE TABLE deliveries (
  id TEXT PRIMARY KEY,
  job_id TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
  state TEXT NOT NULL,
  attempts INTEGER NOT NULL DEFAULT 0,
  next_at INTEGER NOT NULL
);
CREATE INDEX deliveries_due ON deliveries(state, next_at);
"#,
    ),
    (2, dicom::MIGRATION),
    (3, listing::MIGRATION),
];

const JOB_COLS: &str = "id, tenant, case_id, status, progress, stage, parameters, attempt, \
     cancel_requested, created_at, started_at, finished_at, error, webhook_url, webhook_secret, labels";

/// SQLite rows plus blob files under one data directory.
pub struct SqliteStore {
    reader: SqlitePool,
    writer: SqlitePool,
    blobs: PathBuf,
    tmp: PathBuf,
    /// Serialises blob writes against blob garbage collection (single process).
    blob_lock: tokio::sync::Mutex<()>,
    /// Tests only: die inside the transaction that writes a result (see [`STORE_FAILPOINT`]).
    abort_in_result_write: bool,
}

/// Hidden test setting: `abort_in_result_write` kills the process (as `kill -9` would) after
/// a result row is inserted and before its transaction commits, to prove that a half-written
/// result is never served.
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

fn json_col(row: &SqliteRow, col: &str) -> StoreResult<Value> {
    let s: String = row.try_get(col).map_err(db_err)?;
    serde_json::from_str(&s).map_err(|e| StoreError::Corrupt(format!("{col}: {e}")))
}

fn job_from_row(row: &SqliteRow) -> StoreResult<JobRecord> {
    let status: String = row.try_get("status").map_err(db_err)?;
    let error: Option<String> = row.try_get("error").map_err(db_err)?;
    let url: Option<String> = row.try_get("webhook_url").map_err(db_err)?;
    let secret: Option<String> = row.try_get("webhook_secret").map_err(db_err)?;
    Ok(JobRecord {
        id: row.try_get("id").map_err(db_err)?,
        tenant: row.try_get("tenant").map_err(db_err)?,
        case_id: row.try_get("case_id").map_err(db_err)?,
        status: JobStatus::parse(&status)
            .ok_or_else(|| StoreError::Corrupt(format!("status {status}")))?,
        progress: row.try_get("progress").map_err(db_err)?,
        stage: row.try_get("stage").map_err(db_err)?,
        parameters: json_col(row, "parameters")?,
        attempt: row.try_get("attempt").map_err(db_err)?,
        cancel_requested: row.try_get::<i64, _>("cancel_requested").map_err(db_err)? != 0,
        created_at: row.try_get("created_at").map_err(db_err)?,
        started_at: row.try_get("started_at").map_err(db_err)?,
        finished_at: row.try_get("finished_at").map_err(db_err)?,
        error: match error {
            Some(e) => {
                Some(serde_json::from_str(&e).map_err(|e| StoreError::Corrupt(e.to_string()))?)
            }
            None => None,
        },
        webhook: match (url, secret) {
            (Some(url), Some(secret)) => Some(WebhookSpec { url, secret }),
            _ => None,
        },
        labels: listing::labels_col(row)?,
    })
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
            abort_in_result_write: std::env::var(STORE_FAILPOINT).as_deref()
                == Ok("abort_in_result_write"),
        };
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

    /// Blobs of an upload that died before its rows were committed (a crash, `kill -9`) are
    /// referenced by no row, so retention would never delete them: patient data must not
    /// linger. Run at start-up, before any upload can race it.
    async fn sweep_orphan_blobs(&self) -> StoreResult<usize> {
        let used: std::collections::HashSet<String> = sqlx::query_scalar(
            "SELECT manifest_sha256 FROM cases UNION SELECT sha256 FROM case_files",
        )
        .fetch_all(&self.writer)
        .await
        .map_err(db_err)?
        .into_iter()
        .collect();
        let mut removed = 0;
        let mut dirs = tokio::fs::read_dir(&self.blobs).await.map_err(io_err)?;
        while let Some(d) = dirs.next_entry().await.map_err(io_err)? {
            let Ok(mut files) = tokio::fs::read_dir(d.path()).await else {
                continue;
            };
            while let Some(f) = files.next_entry().await.map_err(io_err)? {
                if !used.contains(f.file_name().to_string_lossy().as_ref()) {
                    tokio::fs::remove_file(f.path()).await.map_err(io_err)?;
                    removed += 1;
                }
            }
        }
        Ok(removed)
    }

    /// Refuse to start on a damaged database (a disk fault, a copy taken mid-write): serving
    /// from it could lose or mix up patients' cases. A crash or `kill -9` never causes this.
    async fn check_integrity(&self) -> StoreResult<()> {
        let problems: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_all(&self.writer)
            .await
            .map_err(|e| match db_err(e) {
                // SQLITE_CORRUPT / SQLITE_NOTADB surface as errors before any row.
                StoreError::Db(m) => StoreError::Corrupt(format!("integrity check failed: {m}")),
                other => other,
            })?;
        if problems.len() != 1 || problems[0] != "ok" {
            let head = problems
                .iter()
                .take(5)
                .cloned()
                .collect::<Vec<_>>()
                .join("; ");
            return Err(StoreError::Corrupt(format!(
                "integrity check failed ({} problems): {head}; restore the data directory from a backup",
                problems.len()
            )));
        }
        let orphans: Vec<(String, i64, String, i64)> = sqlx::query_as("PRAGMA foreign_key_check")
            .fetch_all(&self.writer)
            .await
            .map_err(db_err)?;
        if !orphans.is_empty() {
            return Err(StoreError::Corrupt(format!(
                "foreign key check failed: {} rows reference missing rows (first in `{}`)",
                orphans.len(),
                orphans[0].0
            )));
        }
        Ok(())
    }

    async fn migrate(&self) -> StoreResult<()> {
        sqlx::raw_sql(
            "CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, applied_at INTEGER NOT NULL)",
        )
        .execute(&self.writer)
        .await
        .map_err(db_err)?;
        for (version, sql) in MIGRATIONS {
            let mut tx = self.writer.begin().await.map_err(db_err)?;
            let done: Option<i64> =
                sqlx::query_scalar("SELECT version FROM schema_migrations WHERE version = ?")
                    .bind(version)
                    .fetch_optional(&mut *tx)
                    .await
                    .map_err(db_err)?;
            if done.is_none() {
                sqlx::raw_sql(sql).execute(&mut *tx).await.map_err(db_err)?;
                sqlx::query("INSERT INTO schema_migrations (version, applied_at) VALUES (?, ?)")
                    .bind(version)
                    .bind(now_ms())
                    .execute(&mut *tx)
                    .await
                    .map_err(db_err)?;
            }
            tx.commit().await.map_err(db_err)?;
        }
        Ok(())
    }

    fn blob_path(&self, sha: &str) -> PathBuf {
        self.blobs.join(&sha[..2]).join(sha)
    }

    /// Write a blob unless present; true when this call created it.
    async fn put_blob(&self, sha: &str, bytes: &[u8]) -> StoreResult<bool> {
        let path = self.blob_path(sha);
        if tokio::fs::try_exists(&path).await.map_err(io_err)? {
            return Ok(false);
        }
        tokio::fs::create_dir_all(path.parent().expect("blob path has a parent"))
            .await
            .map_err(io_err)?;
        let tmp = self.tmp.join(new_id("blob"));
        let written = async {
            let mut f = tokio::fs::File::create(&tmp).await?;
            use tokio::io::AsyncWriteExt;
            f.write_all(bytes).await?;
            f.sync_all().await?;
            drop(f);
            tokio::fs::rename(&tmp, &path).await
        }
        .await;
        if let Err(e) = written {
            // A partial file on a full disk would keep it full until the next start.
            let _ = tokio::fs::remove_file(&tmp).await;
            return Err(io_err(e));
        }
        Ok(true)
    }

    async fn read_blob(&self, sha: &str) -> StoreResult<Vec<u8>> {
        let bytes = tokio::fs::read(self.blob_path(sha)).await.map_err(io_err)?;
        if sha256_hex(&bytes) != sha {
            return Err(StoreError::Corrupt(format!(
                "blob {sha} does not match its hash"
            )));
        }
        Ok(bytes)
    }

    /// Remove the blobs among `shas` that no row references any more. Caller holds blob_lock.
    async fn gc_blobs(&self, shas: &[String]) -> StoreResult<()> {
        for sha in shas {
            let used: Option<i64> = sqlx::query_scalar(
                "SELECT 1 FROM case_files WHERE sha256 = ?1 UNION ALL SELECT 1 FROM cases WHERE manifest_sha256 = ?1 LIMIT 1",
            )
            .bind(sha)
            .fetch_optional(&self.writer)
            .await
            .map_err(db_err)?;
            if used.is_none() {
                match tokio::fs::remove_file(self.blob_path(sha)).await {
                    Ok(()) => {}
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => return Err(io_err(e)),
                }
            }
        }
        Ok(())
    }

    async fn case_files(&self, case_id: &str) -> StoreResult<Vec<CaseFile>> {
        let rows = sqlx::query(
            "SELECT name, sha256, size FROM case_files WHERE case_id = ? ORDER BY name",
        )
        .bind(case_id)
        .fetch_all(&self.reader)
        .await
        .map_err(db_err)?;
        rows.iter()
            .map(|r| {
                Ok(CaseFile {
                    name: r.try_get("name").map_err(db_err)?,
                    sha256: r.try_get("sha256").map_err(db_err)?,
                    size: r.try_get::<i64, _>("size").map_err(db_err)? as u64,
                })
            })
            .collect()
    }

    /// Blob hashes of one case (manifest and meshes), read inside a transaction.
    async fn case_shas(tx: &mut sqlx::SqliteConnection, case_id: &str) -> StoreResult<Vec<String>> {
        sqlx::query_scalar(
            "SELECT manifest_sha256 FROM cases WHERE id = ?1 UNION SELECT sha256 FROM case_files WHERE case_id = ?1",
        )
        .bind(case_id)
        .fetch_all(tx)
        .await
        .map_err(db_err)
    }

    /// What the lifecycle needs of a job that `attempt` still runs; `None` when it lost the
    /// lease (fenced out) or the job is gone.
    async fn lease_holder_state(
        tx: &mut sqlx::SqliteConnection,
        job_id: &str,
        attempt: i64,
    ) -> StoreResult<Option<JobState>> {
        let row: Option<(i64, i64)> = sqlx::query_as(
            "SELECT cancel_requested, lost_leases FROM jobs WHERE id = ? AND attempt = ? AND status = ?",
        )
        .bind(job_id)
        .bind(attempt)
        .bind(JobStatus::Running.as_str())
        .fetch_optional(&mut *tx)
        .await
        .map_err(db_err)?;
        Ok(row.map(|(cancel, lost)| JobState {
            status: JobStatus::Running,
            cancel_requested: cancel != 0,
            lost_leases: lost,
        }))
    }

    async fn insert_delivery_if_webhook(
        tx: &mut sqlx::SqliteConnection,
        job_id: &str,
    ) -> StoreResult<()> {
        sqlx::query(
            "INSERT INTO deliveries (id, job_id, state, attempts, next_at) SELECT ?1, id, 'pending', 0, ?2 FROM jobs WHERE id = ?3 AND webhook_url IS NOT NULL",
        )
        .bind(new_id("dlv"))
        .bind(now_ms())
        .bind(job_id)
        .execute(tx)
        .await
        .map_err(db_err)?;
        Ok(())
    }
}

fn lease_ms(d: Duration) -> i64 {
    d.as_millis().min(i64::MAX as u128) as i64
}

#[async_trait]
impl JobStore for SqliteStore {
    async fn ping(&self) -> StoreResult<()> {
        sqlx::query("SELECT 1")
            .execute(&self.reader)
            .await
            .map_err(db_err)?;
        Ok(())
    }

    async fn put_case(&self, case: CaseRecord, bytes: CaseBytes) -> StoreResult<()> {
        let _guard = self.blob_lock.lock().await;
        let mut created = Vec::new();
        let result: StoreResult<()> = async {
            if self.put_blob(&case.manifest.sha256, &bytes.manifest).await? {
                created.push(case.manifest.sha256.clone());
            }
            for f in &case.files {
                let data = bytes
                    .files
                    .get(&f.name)
                    .ok_or_else(|| StoreError::Corrupt(format!("no bytes for part {}", f.name)))?;
                if self.put_blob(&f.sha256, data).await? {
                    created.push(f.sha256.clone());
                }
            }
            let mut tx = self.writer.begin().await.map_err(db_err)?;
            sqlx::query(
                "INSERT INTO cases (id, tenant, created_at, fragments, parameters, manifest_sha256, manifest_size, labels) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            )
            .bind(&case.id)
            .bind(&case.tenant)
            .bind(case.created_at)
            .bind(serde_json::to_string(&case.fragments).expect("strings serialise"))
            .bind(case.parameters.to_string())
            .bind(&case.manifest.sha256)
            .bind(case.manifest.size as i64)
            .bind(listing::labels_json(&case.labels))
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
            listing::insert_labels(&mut tx, "case_labels", "case_id", &case.id, &case.labels)
                .await?;
            for f in &case.files {
                sqlx::query("INSERT INTO case_files (case_id, name, sha256, size) VALUES (?, ?, ?, ?)")
                    .bind(&case.id)
                    .bind(&f.name)
                    .bind(&f.sha256)
                    .bind(f.size as i64)
                    .execute(&mut *tx)
                    .await
                    .map_err(db_err)?;
            }
            tx.commit().await.map_err(db_err)
        }
        .await;
        if result.is_err() {
            // Nothing of a failed upload stays on disk.
            let _ = self.gc_blobs(&created).await;
        }
        result
    }

    async fn get_case(&self, tenant: &str, id: &str) -> StoreResult<Option<CaseRecord>> {
        let Some(row) = sqlx::query(
            "SELECT id, tenant, created_at, fragments, parameters, manifest_sha256, manifest_size, labels FROM cases WHERE tenant = ? AND id = ?",
        )
        .bind(tenant)
        .bind(id)
        .fetch_optional(&self.reader)
        .await
        .map_err(db_err)?
        else {
            return Ok(None);
        };
        let fragments: Vec<String> = serde_json::from_value(json_col(&row, "fragments")?)
            .map_err(|e| StoreError::Corrupt(e.to_string()))?;
        Ok(Some(CaseRecord {
            id: row.try_get("id").map_err(db_err)?,
            tenant: row.try_get("tenant").map_err(db_err)?,
            created_at: row.try_get("created_at").map_err(db_err)?,
            fragments,
            parameters: json_col(&row, "parameters")?,
            manifest: CaseFile {
                name: "manifest".into(),
                sha256: row.try_get("manifest_sha256").map_err(db_err)?,
                size: row.try_get::<i64, _>("manifest_size").map_err(db_err)? as u64,
            },
            files: self.case_files(id).await?,
            labels: listing::labels_col(&row)?,
        }))
    }

    async fn read_case(&self, case: &CaseRecord) -> StoreResult<CaseBytes> {
        let manifest = self.read_blob(&case.manifest.sha256).await?;
        let mut files = BTreeMap::new();
        for f in &case.files {
            files.insert(f.name.clone(), self.read_blob(&f.sha256).await?);
        }
        Ok(CaseBytes { manifest, files })
    }

    async fn delete_case(&self, tenant: &str, id: &str) -> StoreResult<Deleted> {
        let _guard = self.blob_lock.lock().await;
        let mut tx = self.writer.begin().await.map_err(db_err)?;
        let exists: Option<i64> =
            sqlx::query_scalar("SELECT 1 FROM cases WHERE tenant = ? AND id = ?")
                .bind(tenant)
                .bind(id)
                .fetch_optional(&mut *tx)
                .await
                .map_err(db_err)?;
        if exists.is_none() {
            return Ok(Deleted::NotFound);
        }
        let busy: Option<i64> = sqlx::query_scalar(
            "SELECT 1 FROM jobs WHERE case_id = ? AND status IN ('queued', 'running') LIMIT 1",
        )
        .bind(id)
        .fetch_optional(&mut *tx)
        .await
        .map_err(db_err)?;
        if busy.is_some() {
            return Ok(Deleted::InUse);
        }
        let shas = Self::case_shas(&mut tx, id).await?;
        sqlx::query("DELETE FROM jobs WHERE case_id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
        sqlx::query("DELETE FROM cases WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
        tx.commit().await.map_err(db_err)?;
        self.gc_blobs(&shas).await?;
        Ok(Deleted::Yes)
    }

    async fn create_job(&self, job: NewJob, limits: QueueLimits) -> StoreResult<CreateJob> {
        let mut tx = self.writer.begin().await.map_err(db_err)?;
        if let Some((key, hash)) = &job.idempotency {
            let seen = sqlx::query(
                "SELECT request_sha256, job_id FROM idempotency_keys WHERE tenant = ? AND key = ?",
            )
            .bind(&job.tenant)
            .bind(key)
            .fetch_optional(&mut *tx)
            .await
            .map_err(db_err)?;
            if let Some(row) = seen {
                let seen_hash: String = row.try_get("request_sha256").map_err(db_err)?;
                if &seen_hash != hash {
                    return Ok(CreateJob::KeyReused);
                }
                let job_id: String = row.try_get("job_id").map_err(db_err)?;
                let row = sqlx::query(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = ?"))
                    .bind(&job_id)
                    .fetch_one(&mut *tx)
                    .await
                    .map_err(db_err)?;
                return Ok(CreateJob::Replayed(job_from_row(&row)?));
            }
        }
        let case: Option<i64> =
            sqlx::query_scalar("SELECT 1 FROM cases WHERE tenant = ? AND id = ?")
                .bind(&job.tenant)
                .bind(&job.case_id)
                .fetch_optional(&mut *tx)
                .await
                .map_err(db_err)?;
        if case.is_none() {
            return Ok(CreateJob::CaseNotFound);
        }
        let (all, mine): (i64, i64) = sqlx::query_as(
            "SELECT COUNT(*), COALESCE(SUM(tenant = ?), 0) FROM jobs WHERE status = 'queued'",
        )
        .bind(&job.tenant)
        .fetch_one(&mut *tx)
        .await
        .map_err(db_err)?;
        if all as u64 >= limits.max_queued {
            return Ok(CreateJob::QueueFull);
        }
        if mine as u64 >= limits.max_queued_per_tenant {
            return Ok(CreateJob::TenantQueueFull);
        }
        let now = now_ms();
        let row = sqlx::query(&format!(
            "INSERT INTO jobs (id, tenant, case_id, status, parameters, created_at, webhook_url, webhook_secret, labels) VALUES (?, ?, ?, 'queued', ?, ?, ?, ?, ?) RETURNING {JOB_COLS}"
        ))
        .bind(&job.id)
        .bind(&job.tenant)
        .bind(&job.case_id)
        .bind(job.parameters.to_string())
        .bind(now)
        .bind(job.webhook.as_ref().map(|w| w.url.clone()))
        .bind(job.webhook.as_ref().map(|w| w.secret.clone()))
        .bind(listing::labels_json(&job.labels))
        .fetch_one(&mut *tx)
        .await
        .map_err(db_err)?;
        let record = job_from_row(&row)?;
        listing::insert_labels(&mut tx, "job_labels", "job_id", &job.id, &job.labels).await?;
        if let Some((key, hash)) = &job.idempotency {
            sqlx::query("INSERT INTO idempotency_keys (tenant, key, request_sha256, job_id, created_at) VALUES (?, ?, ?, ?, ?)")
                .bind(&job.tenant)
                .bind(key)
                .bind(hash)
                .bind(&job.id)
                .bind(now)
                .execute(&mut *tx)
                .await
                .map_err(db_err)?;
        }
        tx.commit().await.map_err(db_err)?;
        Ok(CreateJob::Created(record))
    }

    async fn get_job(&self, tenant: &str, id: &str) -> StoreResult<Option<JobRecord>> {
        let row = sqlx::query(&format!(
            "SELECT {JOB_COLS} FROM jobs WHERE tenant = ? AND id = ?"
        ))
        .bind(tenant)
        .bind(id)
        .fetch_optional(&self.reader)
        .await
        .map_err(db_err)?;
        row.as_ref().map(job_from_row).transpose()
    }

    async fn delete_job(&self, tenant: &str, id: &str) -> StoreResult<Deleted> {
        let mut tx = self.writer.begin().await.map_err(db_err)?;
        let status: Option<String> =
            sqlx::query_scalar("SELECT status FROM jobs WHERE tenant = ? AND id = ?")
                .bind(tenant)
                .bind(id)
                .fetch_optional(&mut *tx)
                .await
                .map_err(db_err)?;
        match status.as_deref().and_then(JobStatus::parse) {
            None => Ok(Deleted::NotFound),
            Some(s) if !s.is_terminal() => Ok(Deleted::InUse),
            Some(_) => {
                sqlx::query("DELETE FROM jobs WHERE id = ?")
                    .bind(id)
                    .execute(&mut *tx)
                    .await
                    .map_err(db_err)?;
                tx.commit().await.map_err(db_err)?;
                Ok(Deleted::Yes)
            }
        }
    }

    async fn get_result(&self, tenant: &str, id: &str) -> StoreResult<Option<ResultRecord>> {
        let row = sqlx::query(
            "SELECT r.body, r.sha256 FROM results r JOIN jobs j ON j.id = r.job_id WHERE j.tenant = ? AND j.id = ? AND j.status = 'succeeded'",
        )
        .bind(tenant)
        .bind(id)
        .fetch_optional(&self.reader)
        .await
        .map_err(db_err)?;
        row.map(|r| {
            Ok(ResultRecord {
                body: r.try_get("body").map_err(db_err)?,
                sha256: r.try_get("sha256").map_err(db_err)?,
            })
        })
        .transpose()
    }

    async fn replace_result(
        &self,
        tenant: &str,
        id: &str,
        expected_sha256: &str,
        body: String,
    ) -> StoreResult<bool> {
        let sha = sha256_hex(body.as_bytes());
        let done = sqlx::query(
            "UPDATE results SET body = ?, sha256 = ? WHERE job_id = ? AND sha256 = ? \
             AND job_id IN (SELECT id FROM jobs WHERE tenant = ? AND status = 'succeeded')",
        )
        .bind(&body)
        .bind(&sha)
        .bind(id)
        .bind(expected_sha256)
        .bind(tenant)
        .execute(&self.writer)
        .await
        .map_err(db_err)?;
        Ok(done.rows_affected() == 1)
    }

    async fn claim(&self, worker: &str, lease: Duration) -> StoreResult<Option<Claim>> {
        let now = now_ms();
        let t = lifecycle::next(JobState::QUEUED, Event::Claim).map_err(refused)?;
        let row = sqlx::query(&format!(
            "UPDATE jobs SET status = ?4, attempt = attempt + 1, lease_owner = ?1, lease_until = ?2, started_at = COALESCE(started_at, ?3) \
             WHERE seq = (SELECT seq FROM jobs WHERE status = ?5 ORDER BY seq LIMIT 1) RETURNING {JOB_COLS}"
        ))
        .bind(worker)
        .bind(now + lease_ms(lease))
        .bind(now)
        .bind(t.status.as_str())
        .bind(JobStatus::Queued.as_str())
        .fetch_optional(&self.writer)
        .await
        .map_err(db_err)?;
        match row {
            None => Ok(None),
            Some(r) => {
                let job = job_from_row(&r)?;
                Ok(Some(Claim {
                    attempt: job.attempt,
                    job,
                }))
            }
        }
    }

    async fn heartbeat(
        &self,
        job_id: &str,
        attempt: i64,
        progress: f64,
        stage: Option<&str>,
        lease: Duration,
    ) -> StoreResult<Heartbeat> {
        // The lease holder's heartbeat renews a running job's lease and changes nothing else.
        let t = lifecycle::next(JobState::RUNNING, Event::Heartbeat).map_err(refused)?;
        let row: Option<i64> = sqlx::query_scalar(
            "UPDATE jobs SET status = ?, lease_until = ?, progress = MAX(progress, ?), stage = COALESCE(?, stage) \
             WHERE id = ? AND attempt = ? AND status = ? RETURNING cancel_requested",
        )
        .bind(t.status.as_str())
        .bind(now_ms() + lease_ms(lease))
        .bind(progress.clamp(0.0, 1.0))
        .bind(stage)
        .bind(job_id)
        .bind(attempt)
        .bind(JobStatus::Running.as_str())
        .fetch_optional(&self.writer)
        .await
        .map_err(db_err)?;
        Ok(match row {
            None => Heartbeat::Lost,
            Some(c) => Heartbeat::Renewed {
                cancel_requested: c != 0,
            },
        })
    }

    async fn finish(&self, job_id: &str, attempt: i64, outcome: Outcome) -> StoreResult<bool> {
        let t =
            lifecycle::next(JobState::RUNNING, Event::Finish(outcome.ending())).map_err(refused)?;
        let (error, result) = match &outcome {
            Outcome::Succeeded(body) => (None, Some(body)),
            Outcome::Failed(problem) => (Some(problem.to_string()), None),
            Outcome::Canceled => (None, None),
        };
        let mut tx = self.writer.begin().await.map_err(db_err)?;
        let updated = sqlx::query(
            "UPDATE jobs SET status = ?, finished_at = ?, error = ?, progress = CASE WHEN ? = 'succeeded' THEN 1.0 ELSE progress END, \
             lease_owner = NULL, lease_until = NULL WHERE id = ? AND attempt = ? AND status = ?",
        )
        .bind(t.status.as_str())
        .bind(now_ms())
        .bind(error)
        .bind(t.status.as_str())
        .bind(job_id)
        .bind(attempt)
        .bind(JobStatus::Running.as_str())
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
        if updated.rows_affected() == 0 {
            return Ok(false);
        }
        if let Some(body) = result {
            sqlx::query("INSERT INTO results (job_id, body, sha256) VALUES (?, ?, ?)")
                .bind(job_id)
                .bind(body)
                .bind(sha256_hex(body.as_bytes()))
                .execute(&mut *tx)
                .await
                .map_err(db_err)?;
            if self.abort_in_result_write {
                std::process::abort();
            }
        }
        Self::insert_delivery_if_webhook(&mut tx, job_id).await?;
        tx.commit().await.map_err(db_err)?;
        Ok(true)
    }

    async fn release(&self, job_id: &str, attempt: i64) -> StoreResult<bool> {
        let mut tx = self.writer.begin().await.map_err(db_err)?;
        // The one writer connection serialises this read and the update below.
        let Some(state) = Self::lease_holder_state(&mut tx, job_id, attempt).await? else {
            return Ok(false);
        };
        let t = lifecycle::next(state, Event::HandBack).map_err(refused)?;
        sqlx::query(
            "UPDATE jobs SET status = ?1, finished_at = CASE WHEN ?2 THEN ?3 ELSE NULL END, lease_owner = NULL, lease_until = NULL \
             WHERE id = ?4 AND attempt = ?5",
        )
        .bind(t.status.as_str())
        .bind(t.finishes())
        .bind(now_ms())
        .bind(job_id)
        .bind(attempt)
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
        if t.finishes() {
            Self::insert_delivery_if_webhook(&mut tx, job_id).await?;
        }
        tx.commit().await.map_err(db_err)?;
        Ok(true)
    }

    async fn request_cancel(&self, tenant: &str, id: &str) -> StoreResult<CancelOutcome> {
        let mut tx = self.writer.begin().await.map_err(db_err)?;
        let Some(row) = sqlx::query(&format!(
            "SELECT {JOB_COLS} FROM jobs WHERE tenant = ? AND id = ?"
        ))
        .bind(tenant)
        .bind(id)
        .fetch_optional(&mut *tx)
        .await
        .map_err(db_err)?
        else {
            return Ok(CancelOutcome::NotFound);
        };
        let job = job_from_row(&row)?;
        let state = JobState {
            status: job.status,
            cancel_requested: job.cancel_requested,
            lost_leases: 0,
        };
        let t = match lifecycle::next(state, Event::Cancel) {
            Ok(t) => t,
            Err(_) => return Ok(CancelOutcome::AlreadyFinished(job)),
        };
        sqlx::query(
            "UPDATE jobs SET status = ?1, cancel_requested = ?2, finished_at = CASE WHEN ?3 THEN ?4 ELSE finished_at END \
             WHERE id = ?5 AND status = ?6",
        )
        .bind(t.status.as_str())
        .bind(t.cancel_requested)
        .bind(t.finishes())
        .bind(now_ms())
        .bind(id)
        .bind(job.status.as_str())
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
        if t.finishes() {
            Self::insert_delivery_if_webhook(&mut tx, id).await?;
        }
        let make = if t.finishes() {
            CancelOutcome::Canceled
        } else {
            CancelOutcome::Requested
        };
        let row = sqlx::query(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = ?"))
            .bind(id)
            .fetch_one(&mut *tx)
            .await
            .map_err(db_err)?;
        let job = job_from_row(&row)?;
        tx.commit().await.map_err(db_err)?;
        Ok(make(job))
    }

    async fn requeue_expired(&self, max_lost: i64) -> StoreResult<Vec<Expired>> {
        let now = now_ms();
        let mut tx = self.writer.begin().await.map_err(db_err)?;
        let rows: Vec<(String, i64, i64)> = sqlx::query_as(
            "SELECT id, lost_leases, cancel_requested FROM jobs WHERE status = 'running' AND lease_until < ?",
        )
        .bind(now)
        .fetch_all(&mut *tx)
        .await
        .map_err(db_err)?;
        let mut out = Vec::new();
        for (id, lost, cancel) in rows {
            let state = JobState {
                status: JobStatus::Running,
                cancel_requested: cancel != 0,
                lost_leases: lost,
            };
            let t = lifecycle::next(state, Event::LeaseExpired { max_lost }).map_err(refused)?;
            let error = t.error.as_ref().map(problem_text).transpose()?;
            sqlx::query(
                "UPDATE jobs SET status = ?, lost_leases = ?, lease_owner = NULL, lease_until = NULL, error = ?, \
                 finished_at = CASE WHEN ? THEN ? ELSE NULL END WHERE id = ?",
            )
            .bind(t.status.as_str())
            .bind(t.lost_leases)
            .bind(error)
            .bind(t.finishes())
            .bind(now)
            .bind(&id)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
            if t.finishes() {
                Self::insert_delivery_if_webhook(&mut tx, &id).await?;
            }
            out.push(Expired {
                job_id: id,
                now: t.status,
            });
        }
        tx.commit().await.map_err(db_err)?;
        Ok(out)
    }

    async fn purge(&self, cutoff_ms: i64) -> StoreResult<(u64, u64)> {
        let _guard = self.blob_lock.lock().await;
        let mut tx = self.writer.begin().await.map_err(db_err)?;
        let jobs = sqlx::query(
            "DELETE FROM jobs WHERE status IN ('succeeded', 'failed', 'canceled') AND finished_at < ?",
        )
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
            shas.extend(Self::case_shas(&mut tx, id).await?);
            sqlx::query("DELETE FROM cases WHERE id = ?")
                .bind(id)
                .execute(&mut *tx)
                .await
                .map_err(db_err)?;
        }
        tx.commit().await.map_err(db_err)?;
        self.gc_blobs(&shas).await?;
        Ok((jobs, cases.len() as u64))
    }

    async fn stats(&self) -> StoreResult<StoreStats> {
        let mut stats = StoreStats::default();
        for s in JobStatus::ALL {
            stats.jobs.insert(s.as_str(), 0);
        }
        let rows: Vec<(String, i64)> =
            sqlx::query_as("SELECT status, COUNT(*) FROM jobs GROUP BY status")
                .fetch_all(&self.reader)
                .await
                .map_err(db_err)?;
        for (s, n) in rows {
            if let Some(st) = JobStatus::parse(&s) {
                stats.jobs.insert(st.as_str(), n as u64);
            }
        }
        let cases: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM cases")
            .fetch_one(&self.reader)
            .await
            .map_err(db_err)?;
        let pending: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM deliveries WHERE state = 'pending'")
                .fetch_one(&self.reader)
                .await
                .map_err(db_err)?;
        stats.cases = cases as u64;
        stats.pending_webhooks = pending as u64;
        Ok(stats)
    }

    async fn due_deliveries(&self, limit: i64) -> StoreResult<Vec<Delivery>> {
        let cols: String = JOB_COLS
            .split(", ")
            .map(|c| format!("j.{c}"))
            .collect::<Vec<_>>()
            .join(", ");
        let rows = sqlx::query(&format!(
            "SELECT d.id AS delivery_id, d.attempts AS delivery_attempts, {cols} FROM deliveries d JOIN jobs j ON j.id = d.job_id \
             WHERE d.state = 'pending' AND d.next_at <= ? ORDER BY d.next_at LIMIT ?"
        ))
        .bind(now_ms())
        .bind(limit)
        .fetch_all(&self.reader)
        .await
        .map_err(db_err)?;
        rows.iter()
            .map(|r| {
                let job = job_from_row(r)?;
                let hook = job
                    .webhook
                    .clone()
                    .ok_or_else(|| StoreError::Corrupt("delivery without webhook".into()))?;
                Ok(Delivery {
                    id: r.try_get("delivery_id").map_err(db_err)?,
                    attempts: r.try_get("delivery_attempts").map_err(db_err)?,
                    url: hook.url,
                    secret: hook.secret,
                    job,
                })
            })
            .collect()
    }

    async fn add_dicom_delivery(&self, job_id: &str) -> StoreResult<()> {
        dicom::add(self, job_id).await
    }

    async fn get_dicom_delivery(
        &self,
        tenant: &str,
        job_id: &str,
    ) -> StoreResult<Option<DicomDelivery>> {
        dicom::get(self, tenant, job_id).await
    }

    async fn due_dicom_deliveries(
        &self,
        limit: i64,
        claim: Duration,
    ) -> StoreResult<Vec<DueDicomDelivery>> {
        dicom::due(self, limit, claim).await
    }

    async fn dicom_delivery_attempted(
        &self,
        job_id: &str,
        attempt: DicomAttempt,
    ) -> StoreResult<()> {
        dicom::attempted(self, job_id, attempt).await
    }

    async fn delivery_attempted(
        &self,
        id: &str,
        delivered: bool,
        retry_at_ms: Option<i64>,
    ) -> StoreResult<()> {
        let state = match (delivered, retry_at_ms) {
            (true, _) => "delivered",
            (false, Some(_)) => "pending",
            (false, None) => "gave_up",
        };
        sqlx::query("UPDATE deliveries SET attempts = attempts + 1, state = ?, next_at = COALESCE(?, next_at) WHERE id = ?")
            .bind(state)
            .bind(retry_at_ms)
            .bind(id)
            .execute(&self.writer)
            .await
            .map_err(db_err)?;
        Ok(())
    }

    async fn list_cases(&self, q: &ListQuery) -> StoreResult<Vec<CaseSummary>> {
        listing::list_cases(self, q).await
    }

    async fn list_jobs(&self, q: &JobListQuery) -> StoreResult<Vec<JobSummary>> {
        listing::list_jobs(self, q).await
    }

    async fn close(&self) {
        self.reader.close().await;
        self.writer.close().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn sqlite_store_meets_the_contract() {
        let root = tempfile::tempdir().unwrap();
        let n = std::sync::atomic::AtomicUsize::new(0);
        super::super::contract::run_all(|| {
            let dir = root.path().join(
                n.fetch_add(1, std::sync::atomic::Ordering::SeqCst)
                    .to_string(),
            );
            async move { SqliteStore::open(&dir).await.unwrap() }
        })
        .await;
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
