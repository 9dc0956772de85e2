//! The SQLite schema and its migrations: the versioned DDL (the first version here, later ones
//! beside the code that uses them), applied in order at start-up, and the integrity checks that
//! refuse a damaged database before anything is served from it.

use super::*;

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
    (3, sql::LISTING_MIGRATION),
];

impl SqliteStore {
    /// Refuse to start on a damaged database (a disk fault, a copy taken mid-write): serving
    /// from it could lose or mix up patients' cases. A crash or `kill -9` never causes this.
    pub(super) async fn check_integrity(&self) -> StoreResult<()> {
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

    pub(super) async fn migrate(&self) -> StoreResult<()> {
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
}
