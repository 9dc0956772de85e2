//! The scale-out store: PostgreSQL for rows *and* blobs, shared by any number of stateless
//! `boneset serve` replicas.
//!
//! - Same crate as the SQLite store (sqlx, runtime-checked queries): one pool type, one error
//!   type and one migration style for both backends, no second driver stack.
//! - Blobs (manifests, meshes, result documents) are `bytea` rows addressed by their SHA-256,
//!   so a replica keeps nothing on local disk and any replica can serve any upload or result.
//!   Foreign keys from cases, case files and results to `blobs` make a dangling reference
//!   impossible; garbage collection deletes a blob only when nothing references it.
//! - Claims are one statement (`FOR UPDATE SKIP LOCKED` in an `UPDATE ... RETURNING`), so a
//!   claim is a short transaction and concurrent workers never wait for each other's rows.
//! - Time for leases and timestamps is the database's clock (`boneset_now_ms()`): replicas'
//!   clocks may disagree, the database's is the one they all share, so a lease is judged by
//!   the same clock that granted it.
//! - Job creation, a hand-back and a lease expiry `NOTIFY` the channel [`WAKE_CHANNEL`]; each
//!   store `LISTEN`s on a dedicated connection and [`JobStore::work_available`] resolves, so
//!   idle workers of every replica claim at once instead of at their next poll.

mod dicom;
mod listing;
#[cfg(any(test, feature = "test-support"))]
pub mod scratch;

use super::*;
use crate::jobs::lifecycle::{self, Event, JobState};
use crate::util::{new_id, sha256_hex};
use sqlx::postgres::{PgConnectOptions, PgListener, PgPool, PgPoolOptions, PgRow};
use sqlx::{Connection, PgConnection, Row};
use std::collections::HashMap;
use std::str::FromStr;
use std::sync::Arc;
use tokio::sync::Notify;

/// The `LISTEN`/`NOTIFY` channel that tells idle workers there may be work.
pub const WAKE_CHANNEL: &str = "boneset_work";

/// Advisory lock (transaction scope) serialising schema migrations of replicas that start
/// at the same time. The value is "boneset" in ASCII.
const MIGRATION_LOCK: i64 = 0x0062_6f6e_6573_6574;
/// Advisory lock serialising job creation, so the queue bounds hold across replicas (two
/// replicas counting the queue at once could otherwise both admit the last free place).
const QUEUE_LOCK: i64 = MIGRATION_LOCK + 1;

/// How long a delivery read by [`JobStore::due_deliveries`] is hidden from other replicas: a
/// batch of 16 deliveries with a 10 s timeout each must be done (and recorded) before another
/// replica may send the same one again. A replica that dies mid-batch delays those
/// deliveries by this much, nothing more.
const DELIVERY_CLAIM_MS: i64 = 5 * 60 * 1000;

/// Versioned schema migrations, applied in order, each inside the one migration transaction.
/// Hand-rolled like the SQLite store's (a `schema_migrations` table) rather than
/// `sqlx::migrate!`, which needs sqlx's macros feature and a compile-time view of the files.
/// Migrations only ever add (expand first, contract in a later release) so replicas of the
/// previous version keep working during a rolling update.
const MIGRATIONS: &[(i64, &str)] = &[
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
    (3, listing::MIGRATION),
];

const JOB_COLS: &str = "id, tenant, case_id, status, progress, stage, parameters, attempt, \
     cancel_requested, created_at, started_at, finished_at, error, webhook_url, webhook_secret, labels";

/// Whether a `--database` URL names PostgreSQL.
pub fn is_postgres_url(url: &str) -> bool {
    url.starts_with("postgres://") || url.starts_with("postgresql://")
}

/// Rows and blobs in one PostgreSQL database, shared by all replicas.
pub struct PgStore {
    pool: PgPool,
    wake: Arc<Notify>,
    listener: tokio::task::JoinHandle<()>,
}

impl Drop for PgStore {
    fn drop(&mut self) {
        // The listener holds its own connection; it must not outlive the store.
        self.listener.abort();
    }
}

/// Whether retrying shortly is expected to work: pool exhausted, database restarting or
/// unreachable; serialization_failure, deadlock_detected, lock_not_available,
/// too_many_connections, cannot_connect_now.
fn is_transient(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed | sqlx::Error::Io(_) => true,
        sqlx::Error::Database(d) => matches!(
            d.code().as_deref(),
            Some("40001" | "40P01" | "55P03" | "53300" | "57P03")
        ),
        _ => false,
    }
}

/// Transient failures are `Busy` (503 with Retry-After); a full disk on the server
/// (`disk_full`, 53100) is `Full` (507: the transaction was rolled back, nothing stored is
/// harmed); the rest a database error (500).
fn db_err(e: sqlx::Error) -> StoreError {
    if is_transient(&e) {
        return StoreError::Busy;
    }
    match &e {
        sqlx::Error::Database(d) if d.code().as_deref() == Some("53100") => {
            StoreError::Full(d.message().to_string())
        }
        _ => StoreError::Db(e.to_string()),
    }
}

fn is_fk_violation(e: &sqlx::Error) -> bool {
    matches!(e, sqlx::Error::Database(d) if d.code().as_deref() == Some("23503"))
}

fn json_col(row: &PgRow, col: &str) -> StoreResult<Value> {
    let s: String = row.try_get(col).map_err(db_err)?;
    serde_json::from_str(&s).map_err(|e| StoreError::Corrupt(format!("{col}: {e}")))
}

fn job_from_row(row: &PgRow) -> StoreResult<JobRecord> {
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
        cancel_requested: row.try_get("cancel_requested").map_err(db_err)?,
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

fn lease_ms(d: Duration) -> i64 {
    d.as_millis().min(i64::MAX as u128 / 2) as i64
}

impl PgStore {
    /// Connect to `url` (`postgres://user:password@host:port/database?...`, any option sqlx
    /// understands), bring the schema up to date and start listening for wake-ups. A database
    /// that is not up yet (containers starting together) is retried for about 30 seconds.
    pub async fn connect(url: &str, max_connections: u32) -> StoreResult<PgStore> {
        let opts = PgConnectOptions::from_str(url)
            .map_err(|e| StoreError::Db(format!("database URL: {e}")))?
            .application_name("boneset");
        let pool = PgPoolOptions::new()
            .max_connections(max_connections.max(2))
            .acquire_timeout(std::time::Duration::from_secs(10))
            .connect_lazy_with(opts.clone());
        // Wait for the server first (sqlx retries a refused connection within each acquire),
        // keeping sqlx's own message, never the URL, for the operator.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        loop {
            match pool.acquire().await {
                Ok(_) => break,
                Err(e) if is_transient(&e) && std::time::Instant::now() < deadline => {
                    tracing::warn!(error = %e, "PostgreSQL not reachable yet; retrying");
                    tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                }
                Err(sqlx::Error::PoolTimedOut) => {
                    return Err(StoreError::Db(
                        "cannot connect to PostgreSQL: no connection within 30 s (server down, wrong host or port, or refused)".into(),
                    ))
                }
                Err(e) => {
                    return Err(StoreError::Db(format!(
                        "cannot connect to PostgreSQL: {e}"
                    )))
                }
            }
        }
        migrate(&pool).await?;
        let wake = Arc::new(Notify::new());
        let listener = tokio::spawn(listen(opts, wake.clone()));
        Ok(PgStore {
            pool,
            wake,
            listener,
        })
    }

    /// The pool (tests and tools look at the rows directly).
    pub fn pool(&self) -> &PgPool {
        &self.pool
    }
}

/// Apply the migrations not yet applied, under an advisory lock so that replicas starting
/// together migrate once, one after the other, each in one transaction.
async fn migrate(pool: &PgPool) -> StoreResult<()> {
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

/// Forward `NOTIFY boneset_work` to the store's [`Notify`], reconnecting after failures. A
/// reconnect also wakes: notifications sent while disconnected are lost, so look anyway.
async fn listen(opts: PgConnectOptions, wake: Arc<Notify>) {
    let pool = PgPoolOptions::new()
        .max_connections(1)
        .connect_lazy_with(opts);
    loop {
        let attempt: Result<(), sqlx::Error> = async {
            let mut l = PgListener::connect_with(&pool).await?;
            l.listen(WAKE_CHANNEL).await?;
            wake.notify_one();
            loop {
                match l.try_recv().await? {
                    Some(_) => wake.notify_one(),
                    None => {
                        tracing::warn!(
                            "PostgreSQL listener reconnected; wake-ups may have been missed"
                        );
                        wake.notify_one();
                    }
                }
            }
        }
        .await;
        if let Err(e) = attempt {
            tracing::warn!(error = %e, "PostgreSQL listener failed; idle workers rely on polling until it reconnects");
        }
        tokio::time::sleep(std::time::Duration::from_secs(2)).await;
    }
}

/// Tell every replica's idle workers to look for work; delivered when the transaction commits.
async fn notify_work(conn: &mut PgConnection) -> StoreResult<()> {
    sqlx::query("SELECT pg_notify($1, '')")
        .bind(WAKE_CHANNEL)
        .execute(conn)
        .await
        .map_err(db_err)?;
    Ok(())
}

/// Make sure a blob row exists and hold it (`FOR KEY SHARE`) until the transaction ends, so a
/// concurrent garbage collection cannot delete it between this check and the row that
/// references it. Existing blobs are not sent again.
async fn put_blob(conn: &mut PgConnection, sha: &str, data: &[u8]) -> StoreResult<()> {
    for _ in 0..3 {
        let held: Option<i32> =
            sqlx::query_scalar("SELECT 1 FROM blobs WHERE sha256 = $1 FOR KEY SHARE")
                .bind(sha)
                .fetch_optional(&mut *conn)
                .await
                .map_err(db_err)?;
        if held.is_some() {
            return Ok(());
        }
        // Inserted rows are ours until commit; a conflict means another transaction inserted
        // it meanwhile: loop to lock that one.
        let inserted: Option<i32> = sqlx::query_scalar(
            "INSERT INTO blobs (sha256, size, data) VALUES ($1, $2, $3) ON CONFLICT (sha256) DO NOTHING RETURNING 1",
        )
        .bind(sha)
        .bind(data.len() as i64)
        .bind(data)
        .fetch_optional(&mut *conn)
        .await
        .map_err(db_err)?;
        if inserted.is_some() {
            return Ok(());
        }
    }
    Err(StoreError::Busy)
}

/// Delete the blobs among `shas` that nothing references any more, in the caller's
/// transaction. Each delete runs in a savepoint: when a concurrent upload started to
/// reference the blob (the foreign key says so), that blob stays and the rest goes on.
async fn gc_blobs(conn: &mut PgConnection, mut shas: Vec<String>) -> StoreResult<u64> {
    // One order everywhere: two collections never wait for each other in a cycle.
    shas.sort();
    shas.dedup();
    let mut deleted = 0;
    for sha in &shas {
        let mut sp = conn.begin().await.map_err(db_err)?;
        let r = sqlx::query(
            "DELETE FROM blobs WHERE sha256 = $1 \
             AND NOT EXISTS (SELECT 1 FROM case_files WHERE sha256 = $1) \
             AND NOT EXISTS (SELECT 1 FROM cases WHERE manifest_sha256 = $1) \
             AND NOT EXISTS (SELECT 1 FROM results WHERE sha256 = $1)",
        )
        .bind(sha)
        .execute(&mut *sp)
        .await;
        match r {
            Ok(done) => {
                deleted += done.rows_affected();
                sp.commit().await.map_err(db_err)?;
            }
            Err(e) if is_fk_violation(&e) => sp.rollback().await.map_err(db_err)?,
            Err(e) => return Err(db_err(e)),
        }
    }
    Ok(deleted)
}

/// Blob hashes of one case (manifest and meshes).
async fn case_shas(conn: &mut PgConnection, case_id: &str) -> StoreResult<Vec<String>> {
    sqlx::query_scalar(
        "SELECT manifest_sha256 FROM cases WHERE id = $1 UNION SELECT sha256 FROM case_files WHERE case_id = $1",
    )
    .bind(case_id)
    .fetch_all(conn)
    .await
    .map_err(db_err)
}

async fn insert_delivery_if_webhook(conn: &mut PgConnection, job_id: &str) -> StoreResult<()> {
    sqlx::query(
        "INSERT INTO deliveries (id, job_id, state, attempts, next_at) \
         SELECT $1, id, 'pending', 0, boneset_now_ms() FROM jobs WHERE id = $2 AND webhook_url IS NOT NULL",
    )
    .bind(new_id("dlv"))
    .bind(job_id)
    .execute(conn)
    .await
    .map_err(db_err)?;
    Ok(())
}

async fn read_blobs(pool: &PgPool, shas: Vec<String>) -> StoreResult<HashMap<String, Vec<u8>>> {
    let rows: Vec<(String, Vec<u8>)> =
        sqlx::query_as("SELECT sha256, data FROM blobs WHERE sha256 = ANY($1)")
            .bind(shas)
            .fetch_all(pool)
            .await
            .map_err(db_err)?;
    let mut out = HashMap::new();
    for (sha, data) in rows {
        if sha256_hex(&data) != sha {
            return Err(StoreError::Corrupt(format!(
                "blob {sha} does not match its hash"
            )));
        }
        out.insert(sha, data);
    }
    Ok(out)
}

#[async_trait]
impl JobStore for PgStore {
    async fn ping(&self) -> StoreResult<()> {
        sqlx::query("SELECT 1")
            .execute(&self.pool)
            .await
            .map_err(db_err)?;
        Ok(())
    }

    async fn put_case(&self, case: CaseRecord, bytes: CaseBytes) -> StoreResult<()> {
        // Blobs and rows in one transaction: a failed upload leaves nothing behind.
        let mut blobs: BTreeMap<&str, &[u8]> = BTreeMap::new();
        blobs.insert(&case.manifest.sha256, &bytes.manifest);
        for f in &case.files {
            let data = bytes
                .files
                .get(&f.name)
                .ok_or_else(|| StoreError::Corrupt(format!("no bytes for part {}", f.name)))?;
            blobs.insert(&f.sha256, data);
        }
        let mut tx = self.pool.begin().await.map_err(db_err)?;
        // BTreeMap order: uploads sharing blobs lock them in the same order (no deadlock).
        for (sha, data) in &blobs {
            put_blob(&mut tx, sha, data).await?;
        }
        sqlx::query(
            "INSERT INTO cases (id, tenant, created_at, fragments, parameters, manifest_sha256, manifest_size, labels) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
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
        listing::insert_labels(&mut tx, "case_labels", "case_id", &case.id, &case.labels).await?;
        for f in &case.files {
            sqlx::query(
                "INSERT INTO case_files (case_id, name, sha256, size) VALUES ($1, $2, $3, $4)",
            )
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

    async fn get_case(&self, tenant: &str, id: &str) -> StoreResult<Option<CaseRecord>> {
        let Some(row) = sqlx::query(
            "SELECT id, tenant, created_at, fragments, parameters, manifest_sha256, manifest_size, labels FROM cases WHERE tenant = $1 AND id = $2",
        )
        .bind(tenant)
        .bind(id)
        .fetch_optional(&self.pool)
        .await
        .map_err(db_err)?
        else {
            return Ok(None);
        };
        let fragments: Vec<String> = serde_json::from_value(json_col(&row, "fragments")?)
            .map_err(|e| StoreError::Corrupt(e.to_string()))?;
        let files: Vec<(String, String, i64)> = sqlx::query_as(
            "SELECT name, sha256, size FROM case_files WHERE case_id = $1 ORDER BY name",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await
        .map_err(db_err)?;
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
            files: files
                .into_iter()
                .map(|(name, sha256, size)| CaseFile {
                    name,
                    sha256,
                    size: size as u64,
                })
                .collect(),
            labels: listing::labels_col(&row)?,
        }))
    }

    async fn read_case(&self, case: &CaseRecord) -> StoreResult<CaseBytes> {
        let mut shas: Vec<String> = case.files.iter().map(|f| f.sha256.clone()).collect();
        shas.push(case.manifest.sha256.clone());
        let blobs = read_blobs(&self.pool, shas).await?;
        let get = |sha: &str| {
            blobs
                .get(sha)
                .cloned()
                .ok_or_else(|| StoreError::Corrupt(format!("blob {sha} is missing")))
        };
        let manifest = get(&case.manifest.sha256)?;
        let mut files = BTreeMap::new();
        for f in &case.files {
            files.insert(f.name.clone(), get(&f.sha256)?);
        }
        Ok(CaseBytes { manifest, files })
    }

    async fn delete_case(&self, tenant: &str, id: &str) -> StoreResult<Deleted> {
        let mut tx = self.pool.begin().await.map_err(db_err)?;
        // FOR UPDATE: a job being created for this case (FOR KEY SHARE) waits, then finds no
        // case; a job created before is seen by the check below.
        let exists: Option<i32> =
            sqlx::query_scalar("SELECT 1 FROM cases WHERE tenant = $1 AND id = $2 FOR UPDATE")
                .bind(tenant)
                .bind(id)
                .fetch_optional(&mut *tx)
                .await
                .map_err(db_err)?;
        if exists.is_none() {
            return Ok(Deleted::NotFound);
        }
        let busy: Option<i32> = sqlx::query_scalar(
            "SELECT 1 FROM jobs WHERE case_id = $1 AND status IN ('queued', 'running') LIMIT 1",
        )
        .bind(id)
        .fetch_optional(&mut *tx)
        .await
        .map_err(db_err)?;
        if busy.is_some() {
            return Ok(Deleted::InUse);
        }
        let mut shas = case_shas(&mut tx, id).await?;
        let result_shas: Vec<String> = sqlx::query_scalar(
            "SELECT r.sha256 FROM results r JOIN jobs j ON j.id = r.job_id WHERE j.case_id = $1",
        )
        .bind(id)
        .fetch_all(&mut *tx)
        .await
        .map_err(db_err)?;
        shas.extend(result_shas);
        sqlx::query("DELETE FROM jobs WHERE case_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
        sqlx::query("DELETE FROM cases WHERE id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
        gc_blobs(&mut tx, shas).await?;
        tx.commit().await.map_err(db_err)?;
        Ok(Deleted::Yes)
    }

    async fn create_job(&self, job: NewJob, limits: QueueLimits) -> StoreResult<CreateJob> {
        let mut tx = self.pool.begin().await.map_err(db_err)?;
        sqlx::query("SELECT pg_advisory_xact_lock($1)")
            .bind(QUEUE_LOCK)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
        if let Some((key, hash)) = &job.idempotency {
            let seen: Option<(String, String)> = sqlx::query_as(
                "SELECT request_sha256, job_id FROM idempotency_keys WHERE tenant = $1 AND key = $2",
            )
            .bind(&job.tenant)
            .bind(key)
            .fetch_optional(&mut *tx)
            .await
            .map_err(db_err)?;
            if let Some((seen_hash, job_id)) = seen {
                if &seen_hash != hash {
                    return Ok(CreateJob::KeyReused);
                }
                let row = sqlx::query(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = $1"))
                    .bind(&job_id)
                    .fetch_one(&mut *tx)
                    .await
                    .map_err(db_err)?;
                return Ok(CreateJob::Replayed(job_from_row(&row)?));
            }
        }
        // FOR KEY SHARE: the case cannot be deleted under the job being created.
        let case: Option<i32> =
            sqlx::query_scalar("SELECT 1 FROM cases WHERE tenant = $1 AND id = $2 FOR KEY SHARE")
                .bind(&job.tenant)
                .bind(&job.case_id)
                .fetch_optional(&mut *tx)
                .await
                .map_err(db_err)?;
        if case.is_none() {
            return Ok(CreateJob::CaseNotFound);
        }
        let (all, mine): (i64, i64) = sqlx::query_as(
            "SELECT COUNT(*), COUNT(*) FILTER (WHERE tenant = $1) FROM jobs WHERE status = 'queued'",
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
        let row = sqlx::query(&format!(
            "INSERT INTO jobs (id, tenant, case_id, status, parameters, created_at, webhook_url, webhook_secret, labels) \
             VALUES ($1, $2, $3, 'queued', $4, boneset_now_ms(), $5, $6, $7) RETURNING {JOB_COLS}"
        ))
        .bind(&job.id)
        .bind(&job.tenant)
        .bind(&job.case_id)
        .bind(job.parameters.to_string())
        .bind(job.webhook.as_ref().map(|w| w.url.clone()))
        .bind(job.webhook.as_ref().map(|w| w.secret.clone()))
        .bind(listing::labels_json(&job.labels))
        .fetch_one(&mut *tx)
        .await
        .map_err(db_err)?;
        let record = job_from_row(&row)?;
        listing::insert_labels(&mut tx, "job_labels", "job_id", &job.id, &job.labels).await?;
        if let Some((key, hash)) = &job.idempotency {
            sqlx::query(
                "INSERT INTO idempotency_keys (tenant, key, request_sha256, job_id, created_at) VALUES ($1, $2, $3, $4, $5)",
            )
            .bind(&job.tenant)
            .bind(key)
            .bind(hash)
            .bind(&job.id)
            .bind(record.created_at)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
        }
        notify_work(&mut tx).await?;
        tx.commit().await.map_err(db_err)?;
        Ok(CreateJob::Created(record))
    }

    async fn get_job(&self, tenant: &str, id: &str) -> StoreResult<Option<JobRecord>> {
        let row = sqlx::query(&format!(
            "SELECT {JOB_COLS} FROM jobs WHERE tenant = $1 AND id = $2"
        ))
        .bind(tenant)
        .bind(id)
        .fetch_optional(&self.pool)
        .await
        .map_err(db_err)?;
        row.as_ref().map(job_from_row).transpose()
    }

    async fn delete_job(&self, tenant: &str, id: &str) -> StoreResult<Deleted> {
        let mut tx = self.pool.begin().await.map_err(db_err)?;
        let status: Option<String> =
            sqlx::query_scalar("SELECT status FROM jobs WHERE tenant = $1 AND id = $2 FOR UPDATE")
                .bind(tenant)
                .bind(id)
                .fetch_optional(&mut *tx)
                .await
                .map_err(db_err)?;
        match status.as_deref().and_then(JobStatus::parse) {
            None => Ok(Deleted::NotFound),
            Some(s) if !s.is_terminal() => Ok(Deleted::InUse),
            Some(_) => {
                let shas: Vec<String> =
                    sqlx::query_scalar("SELECT sha256 FROM results WHERE job_id = $1")
                        .bind(id)
                        .fetch_all(&mut *tx)
                        .await
                        .map_err(db_err)?;
                sqlx::query("DELETE FROM jobs WHERE id = $1")
                    .bind(id)
                    .execute(&mut *tx)
                    .await
                    .map_err(db_err)?;
                gc_blobs(&mut tx, shas).await?;
                tx.commit().await.map_err(db_err)?;
                Ok(Deleted::Yes)
            }
        }
    }

    async fn get_result(&self, tenant: &str, id: &str) -> StoreResult<Option<ResultRecord>> {
        let row: Option<(Vec<u8>, String)> = sqlx::query_as(
            "SELECT b.data, r.sha256 FROM results r JOIN jobs j ON j.id = r.job_id JOIN blobs b ON b.sha256 = r.sha256 \
             WHERE j.tenant = $1 AND j.id = $2 AND j.status = 'succeeded'",
        )
        .bind(tenant)
        .bind(id)
        .fetch_optional(&self.pool)
        .await
        .map_err(db_err)?;
        let Some((data, sha256)) = row else {
            return Ok(None);
        };
        if sha256_hex(&data) != sha256 {
            return Err(StoreError::Corrupt(format!(
                "result blob {sha256} does not match its hash"
            )));
        }
        let body = String::from_utf8(data)
            .map_err(|_| StoreError::Corrupt(format!("result blob {sha256} is not UTF-8")))?;
        Ok(Some(ResultRecord { body, sha256 }))
    }

    async fn claim(&self, worker: &str, lease: Duration) -> StoreResult<Option<Claim>> {
        // One statement: the row is locked, skipped by every other claimer, updated and
        // returned in a single short transaction.
        let t = lifecycle::next(JobState::QUEUED, Event::Claim).map_err(refused)?;
        let row = sqlx::query(&format!(
            "UPDATE jobs SET status = $3, attempt = attempt + 1, lease_owner = $1, \
             lease_until = boneset_now_ms() + $2, started_at = COALESCE(started_at, boneset_now_ms()) \
             WHERE seq = (SELECT seq FROM jobs WHERE status = $4 ORDER BY seq LIMIT 1 FOR UPDATE SKIP LOCKED) \
             RETURNING {JOB_COLS}"
        ))
        .bind(worker)
        .bind(lease_ms(lease))
        .bind(t.status.as_str())
        .bind(JobStatus::Queued.as_str())
        .fetch_optional(&self.pool)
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
        let row: Option<bool> = sqlx::query_scalar(
            "UPDATE jobs SET status = $6, lease_until = boneset_now_ms() + $1, progress = GREATEST(progress, $2), \
             stage = COALESCE($3, stage) WHERE id = $4 AND attempt = $5 AND status = $7 \
             RETURNING cancel_requested",
        )
        .bind(lease_ms(lease))
        .bind(progress.clamp(0.0, 1.0))
        .bind(stage)
        .bind(job_id)
        .bind(attempt)
        .bind(t.status.as_str())
        .bind(JobStatus::Running.as_str())
        .fetch_optional(&self.pool)
        .await
        .map_err(db_err)?;
        Ok(match row {
            None => Heartbeat::Lost,
            Some(c) => Heartbeat::Renewed {
                cancel_requested: c,
            },
        })
    }

    async fn replace_result(
        &self,
        tenant: &str,
        id: &str,
        expected_sha256: &str,
        body: String,
    ) -> StoreResult<bool> {
        let sha = sha256_hex(body.as_bytes());
        let mut tx = self.pool.begin().await.map_err(db_err)?;
        let current: Option<String> = sqlx::query_scalar(
            "SELECT r.sha256 FROM results r JOIN jobs j ON j.id = r.job_id \
             WHERE j.tenant = $1 AND j.id = $2 AND j.status = 'succeeded' FOR UPDATE OF r",
        )
        .bind(tenant)
        .bind(id)
        .fetch_optional(&mut *tx)
        .await
        .map_err(db_err)?;
        if current.as_deref() != Some(expected_sha256) {
            return Ok(false);
        }
        put_blob(&mut tx, &sha, body.as_bytes()).await?;
        sqlx::query("UPDATE results SET sha256 = $1 WHERE job_id = $2")
            .bind(&sha)
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
        gc_blobs(&mut tx, vec![expected_sha256.to_string()]).await?;
        tx.commit().await.map_err(db_err)?;
        Ok(true)
    }

    async fn finish(&self, job_id: &str, attempt: i64, outcome: Outcome) -> StoreResult<bool> {
        let t =
            lifecycle::next(JobState::RUNNING, Event::Finish(outcome.ending())).map_err(refused)?;
        let (error, result) = match &outcome {
            Outcome::Succeeded(body) => (None, Some(body)),
            Outcome::Failed(problem) => (Some(problem.to_string()), None),
            Outcome::Canceled => (None, None),
        };
        let mut tx = self.pool.begin().await.map_err(db_err)?;
        // The fence: only the attempt holding the lease moves the job to a terminal status.
        let updated = sqlx::query(
            "UPDATE jobs SET status = $1, finished_at = boneset_now_ms(), error = $2, \
             progress = CASE WHEN $1 = 'succeeded' THEN 1.0 ELSE progress END, lease_owner = NULL, lease_until = NULL \
             WHERE id = $3 AND attempt = $4 AND status = $5",
        )
        .bind(t.status.as_str())
        .bind(error)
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
            let sha = sha256_hex(body.as_bytes());
            put_blob(&mut tx, &sha, body.as_bytes()).await?;
            sqlx::query("INSERT INTO results (job_id, sha256) VALUES ($1, $2)")
                .bind(job_id)
                .bind(&sha)
                .execute(&mut *tx)
                .await
                .map_err(db_err)?;
        }
        insert_delivery_if_webhook(&mut tx, job_id).await?;
        tx.commit().await.map_err(db_err)?;
        Ok(true)
    }

    async fn release(&self, job_id: &str, attempt: i64) -> StoreResult<bool> {
        let mut tx = self.pool.begin().await.map_err(db_err)?;
        // Locked until the commit: a cancel request cannot slip in between.
        let row: Option<(bool, i64)> = sqlx::query_as(
            "SELECT cancel_requested, lost_leases FROM jobs WHERE id = $1 AND attempt = $2 AND status = $3 FOR UPDATE",
        )
        .bind(job_id)
        .bind(attempt)
        .bind(JobStatus::Running.as_str())
        .fetch_optional(&mut *tx)
        .await
        .map_err(db_err)?;
        let Some((cancel_requested, lost_leases)) = row else {
            return Ok(false);
        };
        let state = JobState {
            status: JobStatus::Running,
            cancel_requested,
            lost_leases,
        };
        let t = lifecycle::next(state, Event::HandBack).map_err(refused)?;
        sqlx::query(
            "UPDATE jobs SET status = $1, finished_at = CASE WHEN $2 THEN boneset_now_ms() ELSE NULL END, \
             lease_owner = NULL, lease_until = NULL WHERE id = $3 AND attempt = $4",
        )
        .bind(t.status.as_str())
        .bind(t.finishes())
        .bind(job_id)
        .bind(attempt)
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
        if t.finishes() {
            insert_delivery_if_webhook(&mut tx, job_id).await?;
        }
        if t.requeues(state.status) {
            // Handed back by a replica that is shutting down: another one should take it now.
            notify_work(&mut tx).await?;
        }
        tx.commit().await.map_err(db_err)?;
        Ok(true)
    }

    async fn request_cancel(&self, tenant: &str, id: &str) -> StoreResult<CancelOutcome> {
        let mut tx = self.pool.begin().await.map_err(db_err)?;
        let Some(row) = sqlx::query(&format!(
            "SELECT {JOB_COLS} FROM jobs WHERE tenant = $1 AND id = $2 FOR UPDATE"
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
            "UPDATE jobs SET status = $1, cancel_requested = $2, \
             finished_at = CASE WHEN $3 THEN boneset_now_ms() ELSE finished_at END WHERE id = $4 AND status = $5",
        )
        .bind(t.status.as_str())
        .bind(t.cancel_requested)
        .bind(t.finishes())
        .bind(id)
        .bind(job.status.as_str())
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
        if t.finishes() {
            insert_delivery_if_webhook(&mut tx, id).await?;
        }
        let make = if t.finishes() {
            CancelOutcome::Canceled
        } else {
            CancelOutcome::Requested
        };
        let row = sqlx::query(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = $1"))
            .bind(id)
            .fetch_one(&mut *tx)
            .await
            .map_err(db_err)?;
        let job = job_from_row(&row)?;
        tx.commit().await.map_err(db_err)?;
        Ok(make(job))
    }

    async fn requeue_expired(&self, max_lost: i64) -> StoreResult<Vec<Expired>> {
        let mut tx = self.pool.begin().await.map_err(db_err)?;
        // SKIP LOCKED: every replica runs this; each expired job is handled by one of them, and
        // a heartbeat racing with it either renews first or finds the lease gone.
        let rows: Vec<(String, i64, bool)> = sqlx::query_as(
            "SELECT id, lost_leases, cancel_requested FROM jobs \
             WHERE status = 'running' AND lease_until < boneset_now_ms() ORDER BY seq FOR UPDATE SKIP LOCKED",
        )
        .fetch_all(&mut *tx)
        .await
        .map_err(db_err)?;
        let mut out = Vec::new();
        for (id, lost, cancel) in rows {
            let state = JobState {
                status: JobStatus::Running,
                cancel_requested: cancel,
                lost_leases: lost,
            };
            let t = lifecycle::next(state, Event::LeaseExpired { max_lost }).map_err(refused)?;
            let error = t.error.as_ref().map(problem_text).transpose()?;
            sqlx::query(
                "UPDATE jobs SET status = $1, lost_leases = $2, lease_owner = NULL, lease_until = NULL, \
                 error = $3, finished_at = CASE WHEN $4 THEN boneset_now_ms() ELSE NULL END WHERE id = $5",
            )
            .bind(t.status.as_str())
            .bind(t.lost_leases)
            .bind(error)
            .bind(t.finishes())
            .bind(&id)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
            if t.finishes() {
                insert_delivery_if_webhook(&mut tx, &id).await?;
            }
            out.push(Expired {
                job_id: id,
                now: t.status,
            });
        }
        if out.iter().any(|e| e.now == JobStatus::Queued) {
            notify_work(&mut tx).await?;
        }
        tx.commit().await.map_err(db_err)?;
        Ok(out)
    }

    async fn purge(&self, cutoff_ms: i64) -> StoreResult<(u64, u64)> {
        let mut tx = self.pool.begin().await.map_err(db_err)?;
        let mut shas: Vec<String> = sqlx::query_scalar(
            "SELECT r.sha256 FROM results r JOIN jobs j ON j.id = r.job_id \
             WHERE j.status IN ('succeeded', 'failed', 'canceled') AND j.finished_at < $1",
        )
        .bind(cutoff_ms)
        .fetch_all(&mut *tx)
        .await
        .map_err(db_err)?;
        let jobs = sqlx::query(
            "DELETE FROM jobs WHERE status IN ('succeeded', 'failed', 'canceled') AND finished_at < $1",
        )
        .bind(cutoff_ms)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?
            .rows_affected();
        let cases: Vec<String> = sqlx::query_scalar(
            "SELECT id FROM cases c WHERE created_at < $1 AND NOT EXISTS (SELECT 1 FROM jobs j WHERE j.case_id = c.id) \
             FOR UPDATE SKIP LOCKED",
        )
        .bind(cutoff_ms)
        .fetch_all(&mut *tx)
        .await
        .map_err(db_err)?;
        for id in &cases {
            shas.extend(case_shas(&mut tx, id).await?);
        }
        sqlx::query("DELETE FROM cases WHERE id = ANY($1)")
            .bind(&cases)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
        // Also blobs that nothing references (none should exist: every write is one
        // transaction; this is the safety net for a collection that lost a race).
        let orphans: Vec<String> = sqlx::query_scalar(
            "SELECT sha256 FROM blobs b WHERE created_at < $1 \
             AND NOT EXISTS (SELECT 1 FROM case_files f WHERE f.sha256 = b.sha256) \
             AND NOT EXISTS (SELECT 1 FROM cases c WHERE c.manifest_sha256 = b.sha256) \
             AND NOT EXISTS (SELECT 1 FROM results r WHERE r.sha256 = b.sha256) LIMIT 1000",
        )
        .bind(cutoff_ms)
        .fetch_all(&mut *tx)
        .await
        .map_err(db_err)?;
        shas.extend(orphans);
        gc_blobs(&mut tx, shas).await?;
        tx.commit().await.map_err(db_err)?;
        Ok((jobs, cases.len() as u64))
    }

    async fn stats(&self) -> StoreResult<StoreStats> {
        let mut stats = StoreStats::default();
        for s in JobStatus::ALL {
            stats.jobs.insert(s.as_str(), 0);
        }
        let rows: Vec<(String, i64)> =
            sqlx::query_as("SELECT status, COUNT(*) FROM jobs GROUP BY status")
                .fetch_all(&self.pool)
                .await
                .map_err(db_err)?;
        for (s, n) in rows {
            if let Some(st) = JobStatus::parse(&s) {
                stats.jobs.insert(st.as_str(), n as u64);
            }
        }
        let (cases, pending): (i64, i64) = sqlx::query_as(
            "SELECT (SELECT COUNT(*) FROM cases), (SELECT COUNT(*) FROM deliveries WHERE state = 'pending')",
        )
        .fetch_one(&self.pool)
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
        // Reading claims: the deliveries returned are hidden from the other replicas for
        // DELIVERY_CLAIM_MS (or until `delivery_attempted` reschedules them), so one
        // completion is not POSTed by every replica at once.
        let rows = sqlx::query(&format!(
            "WITH due AS (SELECT id, next_at FROM deliveries WHERE state = 'pending' AND next_at <= boneset_now_ms() \
                          ORDER BY next_at LIMIT $1 FOR UPDATE SKIP LOCKED), \
             claimed AS (UPDATE deliveries d SET next_at = boneset_now_ms() + $2 FROM due WHERE d.id = due.id \
                          RETURNING d.id, d.attempts, d.job_id, due.next_at AS due_at) \
             SELECT c.id AS delivery_id, c.attempts AS delivery_attempts, {cols} FROM claimed c JOIN jobs j ON j.id = c.job_id \
             ORDER BY c.due_at"
        ))
        .bind(limit)
        .bind(DELIVERY_CLAIM_MS)
        .fetch_all(&self.pool)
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
        sqlx::query(
            "UPDATE deliveries SET attempts = attempts + 1, state = $1, next_at = COALESCE($2, next_at) WHERE id = $3",
        )
        .bind(state)
        .bind(retry_at_ms)
        .bind(id)
        .execute(&self.pool)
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

    async fn work_available(&self) {
        self.wake.notified().await
    }
}

#[cfg(test)]
mod tests;
