//! The PostgreSQL schema and its migrations: the versioned DDL (the first version here, later
//! ones beside the code that uses them), applied at start-up under an advisory lock so that
//! replicas starting together migrate once. Migrations only add, so replicas of the previous
//! release keep working during a rolling update.

use super::*;

/// Versioned schema migrations, applied in order, each inside the one migration transaction.
/// Hand-rolled like the SQLite store's (a `schema_migrations` table) rather than
/// `sqlx::migrate!`, which needs sqlx's macros feature and a compile-time view of the files.
/// Migrations only ever add (expand first, contract in a later release) so replicas of the
/// previous version keep working during a rolling update.
pub(super) const MIGRATIONS: &[(i64, &str)] = &[
    (
        1,
        r#"
CREATE FUNCTION boneset_now_ms() RETURNS BIGINT LANGUAGE sql VOLATILE
  AS $$ SELECT floor(extract(epoch FROM clock_timestamp()) * 1000)::bigint $$;
CREATE TABLE blobs (
  sha256 TEXT PRIMARY KEY,
  size BIGINT NOT NULL,
  data BYTEA NOT NULL,
  created_at BIGINT NOT NULL DEFAULT boneset_now_ms()
);
CREATE TABLE cases (
  id TEXT PRIMARY KEY,
  tenant TEXT NOT NULL,
  created_at BIGINT NOT NULL,
  fragments TEXT NOT NULL,
  parameters TEXT NOT NULL,
  manifest_sha256 TEXT NOT NULL REFERENCES blobs(sha256),
  manifest_size BIGINT NOT NULL
);
CREATE INDEX cases_tenant ON cases(tenant, id);
CREATE INDEX cases_manifest ON cases(manifest_sha256);
CREATE INDEX cases_created ON cases(created_at);
CREATE TABLE case_files (
  case_id TEXT NOT NULL REFERENCES cases(id) ON DELETE CASCADE,
  name TEXT NOT NULL,
  sha256 TEXT NOT NULL REFERENCES blobs(sha256),
  size BIGINT NOT NULL,
  PRIMARY KEY (case_id, name)
);
CREATE INDEX case_files_sha ON case_files(sha256);
CREATE TABLE jobs (
  seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
  id TEXT NOT NULL UNIQUE,
  tenant TEXT NOT NULL,
  case_id TEXT NOT NULL REFERENCES cases(id),
  status TEXT NOT NULL CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'canceled')),
  progress DOUBLE PRECISION NOT NULL DEFAULT 0,
  stage TEXT,
  parameters TEXT NOT NULL,
  attempt BIGINT NOT NULL DEFAULT 0,
  lost_leases BIGINT NOT NULL DEFAULT 0,
  lease_owner TEXT,
  lease_until BIGINT,
  cancel_requested BOOLEAN NOT NULL DEFAULT false,
  created_at BIGINT NOT NULL,
  started_at BIGINT,
  finished_at BIGINT,
  error TEXT,
  webhook_url TEXT,
  webhook_secret TEXT
);
CREATE INDEX jobs_queue ON jobs(seq) WHERE status = 'queued';
CREATE INDEX jobs_leases ON jobs(lease_until) WHERE status = 'running';
CREATE INDEX jobs_finished ON jobs(finished_at) WHERE finished_at IS NOT NULL;
CREATE INDEX jobs_tenant ON jobs(tenant, id);
CREATE INDEX jobs_case ON jobs(case_id);
CREATE TABLE results (
  job_id TEXT PRIMARY KEY REFERENCES jobs(id) ON DELETE CASCADE,
  sha256 TEXT NOT NULL REFERENCES blobs(sha256)
);
CREATE INDEX results_sha ON results(sha256);
CREATE TABLE idempotency_keys (
  tenant TEXT NOT NULL,
  key TEXT NOT NULL,
  request_sha256 TEXT NOT NULL,
  job_id TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
  created_at BIGINT NOT NULL,
  PRIMARY KEY (tenant, key)
);
CREATE INDEX idempotency_job ON idempotency_keys(job_id);
CREATE TABLE deliveries (
  id TEXT PRIMARY KEY,
  job_id TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
  state TEXT NOT NULL,
  attempts BIGINT NOT NULL DEFAULT 0,
  next_at BIGINT NOT NULL
);
CREATE INDEX deliveries_due ON deliveries(state, next_at);
CREATE INDEX deliveries_job ON deliveries(job_id);
"#,
    ),
    (2, dicom::MIGRATION),
    (3, sql::LISTING_MIGRATION),
];

/// Apply the migrations not yet applied, under an advisory lock so that replicas starting
/// together migrate once, one after the other, each in one transaction.
pub(super) async fn migrate(pool: &PgPool) -> StoreResult<()> {
    let mut tx = pool.begin().await.map_err(db_err)?;
    sqlx::query("SELECT pg_advisory_xact_lock($1)")
        .bind(MIGRATION_LOCK)
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
    sqlx::raw_sql(
        "CREATE TABLE IF NOT EXISTS schema_migrations (version BIGINT PRIMARY KEY, applied_at BIGINT NOT NULL)",
    )
    .execute(&mut *tx)
    .await
    .map_err(db_err)?;
    let applied: Vec<i64> = sqlx::query_scalar("SELECT version FROM schema_migrations")
        .fetch_all(&mut *tx)
        .await
        .map_err(db_err)?;
    for (version, sql) in MIGRATIONS {
        if applied.contains(version) {
            continue;
        }
        sqlx::raw_sql(sql).execute(&mut *tx).await.map_err(db_err)?;
        sqlx::query(
            "INSERT INTO schema_migrations (version, applied_at) VALUES ($1, boneset_now_ms())",
        )
        .bind(version)
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
        tracing::info!(version, "PostgreSQL schema migrated");
    }
    let latest = MIGRATIONS.last().map(|m| m.0).unwrap_or(0);
    if let Some(newer) = applied.iter().copied().filter(|v| *v > latest).max() {
        // A newer release migrated this database (rolling update, or a rollback of this
        // replica). Migrations only add, so this version can still run; say so.
        tracing::warn!(
            database_version = newer,
            this_version = latest,
            "the database schema is newer than this boneset; running anyway"
        );
    }
    tx.commit().await.map_err(db_err)
}
