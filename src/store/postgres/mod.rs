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
//!
//! By concern: `migrations` (schema), `blobs`, `cases`, `jobs` (queue, leases,
//! results), `deliveries` (webhooks), `dicom` (DICOMweb pushes), `listing` (listings and
//! labels); here connecting, the errors, the wake-ups, housekeeping (ping, purge, stats) and
//! the `JobStore` implementation that calls them.

mod blobs;
mod cases;
mod deliveries;
mod dicom;
mod jobs;
mod listing;
mod migrations;
#[cfg(any(test, feature = "test-support"))]
pub mod scratch;

use super::rows::*;
use super::*;
use crate::lifecycle::{self, Event, JobState};
use crate::util::{new_id, sha256_hex};
use sqlx::postgres::{PgConnectOptions, PgListener, PgPool, PgPoolOptions};
use sqlx::{Connection, PgConnection};
use std::collections::HashMap;
use std::str::FromStr;
use std::sync::Arc;
use tokio::sync::Notify;

use blobs::{gc_blobs, put_blob, read_blobs};
use cases::case_shas;
use deliveries::insert_delivery_if_webhook;

/// The `LISTEN`/`NOTIFY` channel that tells idle workers there may be work.
pub const WAKE_CHANNEL: &str = "boneset_work";

/// Advisory lock (transaction scope) serialising schema migrations of replicas that start
/// at the same time. The value is "boneset" in ASCII.
const MIGRATION_LOCK: i64 = 0x0062_6f6e_6573_6574;
/// Advisory lock serialising job creation, so the queue bounds hold across replicas (two
/// replicas counting the queue at once could otherwise both admit the last free place).
const QUEUE_LOCK: i64 = MIGRATION_LOCK + 1;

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
/// too_many_connections, the connection exceptions (class 08), and the server ending the
/// session: admin_shutdown (a stop or `pg_terminate_backend`), crash_shutdown,
/// cannot_connect_now (starting up).
fn is_transient(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed | sqlx::Error::Io(_) => true,
        sqlx::Error::Database(d) => d.code().is_some_and(|c| {
            c.starts_with("08")
                || matches!(
                    c.as_ref(),
                    "40001" | "40P01" | "55P03" | "53300" | "57P01" | "57P02" | "57P03"
                )
        }),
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

impl PgStore {
    /// Connect to `url` (`postgres://user:password@host:port/database?...`, any option sqlx
    /// understands), bring the schema up to date and start listening for wake-ups. A database
    /// that is not up yet (containers starting together) is retried for about 30 seconds.
    /// Later, a request that gets no connection within `acquire_timeout` (the database down,
    /// or every connection busy) fails `Busy` at once: a dead pool is never waited on.
    pub async fn connect(
        url: &str,
        max_connections: u32,
        acquire_timeout: std::time::Duration,
    ) -> StoreResult<PgStore> {
        let opts = PgConnectOptions::from_str(url)
            .map_err(|e| StoreError::Db(format!("database URL: {e}")))?
            .application_name("boneset");
        let pool = PgPoolOptions::new()
            .max_connections(max_connections.max(2))
            .acquire_timeout(acquire_timeout)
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
        migrations::migrate(&pool).await?;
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

async fn ping(s: &PgStore) -> StoreResult<()> {
    sqlx::query("SELECT 1")
        .execute(&s.pool)
        .await
        .map_err(db_err)?;
    Ok(())
}

async fn purge(s: &PgStore, cutoff_ms: i64) -> StoreResult<(u64, u64)> {
    let mut tx = s.pool.begin().await.map_err(db_err)?;
    let finished = sql::statuses(true);
    let mut shas: Vec<String> = sqlx::query_scalar(&format!(
        "SELECT r.sha256 FROM results r JOIN jobs j ON j.id = r.job_id \
         WHERE j.status IN ({finished}) AND j.finished_at < $1"
    ))
    .bind(cutoff_ms)
    .fetch_all(&mut *tx)
    .await
    .map_err(db_err)?;
    let jobs = sqlx::query(&format!(
        "DELETE FROM jobs WHERE status IN ({finished}) AND finished_at < $1"
    ))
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

async fn stats(s: &PgStore) -> StoreResult<StoreStats> {
    let per_status: Vec<(String, i64)> =
        sqlx::query_as("SELECT status, COUNT(*) FROM jobs GROUP BY status")
            .fetch_all(&s.pool)
            .await
            .map_err(db_err)?;
    let (cases, pending): (i64, i64) = sqlx::query_as(
        "SELECT (SELECT COUNT(*) FROM cases), (SELECT COUNT(*) FROM deliveries WHERE state = 'pending')",
    )
    .fetch_one(&s.pool)
    .await
    .map_err(db_err)?;
    Ok(StoreStats::from_counts(per_status, cases, pending))
}

impl_job_store!(
    PgStore,
    async fn work_available(&self) {
        self.wake.notified().await
    }
);

#[cfg(test)]
mod tests;
