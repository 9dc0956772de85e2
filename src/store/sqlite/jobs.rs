//! The SQLite store's jobs and results: creation under the idempotency key and the queue
//! bounds, the claim, heartbeat, finish, hand-back, cancel and lease expiry that persist what
//! [`crate::lifecycle`] decides (fenced by the attempt number), and the result documents.

use super::*;
use crate::store::sql::{self, Now, Values};
use sqlx::QueryBuilder;

/// The store's values for [`sql::push_transition`]: the process's clock, SQLite's scalar
/// `MAX`.
fn values(now: i64) -> Values<'static> {
    Values {
        now: Now::Bound(now),
        greatest: "MAX",
        worker: None,
        lease_ms: None,
        progress: None,
    }
}

pub(super) async fn create_job(
    s: &SqliteStore,
    job: NewJob,
    limits: QueueLimits,
) -> StoreResult<CreateJob> {
    // One transaction on the single writer: the checks and the insert see the same queue,
    // and a refusal (returned before the commit) rolls back with nothing written.
    let mut tx = s.writer.begin().await.map_err(db_err)?;
    if let Some(answer) = replay(&mut tx, &job).await? {
        return Ok(answer);
    }
    if let Some(refusal) = admission(&mut tx, &job, limits).await? {
        return Ok(refusal);
    }
    let record = insert_job(&mut tx, &job).await?;
    tx.commit().await.map_err(db_err)?;
    Ok(CreateJob::Created(record))
}

/// The answer to a request whose idempotency key was seen before: the job it created, or a
/// refusal when the key comes with a different request; `None` for a new request.
async fn replay(conn: &mut sqlx::SqliteConnection, job: &NewJob) -> StoreResult<Option<CreateJob>> {
    let Some((key, hash)) = &job.idempotency else {
        return Ok(None);
    };
    let seen: Option<(String, String)> = sqlx::query_as(
        "SELECT request_sha256, job_id FROM idempotency_keys WHERE tenant = ? AND key = ?",
    )
    .bind(&job.tenant)
    .bind(key)
    .fetch_optional(&mut *conn)
    .await
    .map_err(db_err)?;
    let Some((seen_hash, job_id)) = seen else {
        return Ok(None);
    };
    if &seen_hash != hash {
        return Ok(Some(CreateJob::KeyReused));
    }
    let row = sqlx::query_as::<_, JobRow>(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = ?"))
        .bind(&job_id)
        .fetch_one(&mut *conn)
        .await
        .map_err(db_err)?;
    Ok(Some(CreateJob::Replayed(JobRecord::try_from(row)?)))
}

/// Why a new job cannot be queued (its case is gone, or a queue bound is reached), or `None`
/// when it can.
async fn admission(
    conn: &mut sqlx::SqliteConnection,
    job: &NewJob,
    limits: QueueLimits,
) -> StoreResult<Option<CreateJob>> {
    let case: Option<i64> = sqlx::query_scalar("SELECT 1 FROM cases WHERE tenant = ? AND id = ?")
        .bind(&job.tenant)
        .bind(&job.case_id)
        .fetch_optional(&mut *conn)
        .await
        .map_err(db_err)?;
    if case.is_none() {
        return Ok(Some(CreateJob::CaseNotFound));
    }
    let (all, mine): (i64, i64) = sqlx::query_as(
        "SELECT COUNT(*), COALESCE(SUM(tenant = ?), 0) FROM jobs WHERE status = 'queued'",
    )
    .bind(&job.tenant)
    .fetch_one(&mut *conn)
    .await
    .map_err(db_err)?;
    if all as u64 >= limits.max_queued {
        return Ok(Some(CreateJob::QueueFull));
    }
    if mine as u64 >= limits.max_queued_per_tenant {
        return Ok(Some(CreateJob::TenantQueueFull));
    }
    Ok(None)
}

/// Writes the queued job with its labels and, when it has one, its idempotency key (so a
/// repeated request finds this job), both stamped with the same time.
async fn insert_job(conn: &mut sqlx::SqliteConnection, job: &NewJob) -> StoreResult<JobRecord> {
    let now = now_ms();
    let row = sqlx::query_as::<_, JobRow>(&format!(
        "INSERT INTO jobs (id, tenant, case_id, status, parameters, created_at, webhook_url, webhook_secret, labels) VALUES (?, ?, ?, 'queued', ?, ?, ?, ?, ?) RETURNING {JOB_COLS}"
    ))
    .bind(&job.id)
    .bind(&job.tenant)
    .bind(&job.case_id)
    .bind(job.parameters.to_string())
    .bind(now)
    .bind(job.webhook.as_ref().map(|w| w.url.clone()))
    .bind(job.webhook.as_ref().map(|w| w.secret.clone()))
    .bind(labels_json(&job.labels))
    .fetch_one(&mut *conn)
    .await
    .map_err(db_err)?;
    let record = JobRecord::try_from(row)?;
    listing::insert_labels(&mut *conn, "job_labels", "job_id", &job.id, &job.labels).await?;
    if let Some((key, hash)) = &job.idempotency {
        sqlx::query("INSERT INTO idempotency_keys (tenant, key, request_sha256, job_id, created_at) VALUES (?, ?, ?, ?, ?)")
            .bind(&job.tenant)
            .bind(key)
            .bind(hash)
            .bind(&job.id)
            .bind(now)
            .execute(&mut *conn)
            .await
            .map_err(db_err)?;
    }
    Ok(record)
}

pub(super) async fn get_job(
    s: &SqliteStore,
    tenant: &str,
    id: &str,
) -> StoreResult<Option<JobRecord>> {
    let row = sqlx::query_as::<_, JobRow>(&format!(
        "SELECT {JOB_COLS} FROM jobs WHERE tenant = ? AND id = ?"
    ))
    .bind(tenant)
    .bind(id)
    .fetch_optional(&s.reader)
    .await
    .map_err(db_err)?;
    row.map(JobRecord::try_from).transpose()
}

pub(super) async fn delete_job(s: &SqliteStore, tenant: &str, id: &str) -> StoreResult<Deleted> {
    let mut tx = s.writer.begin().await.map_err(db_err)?;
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

pub(super) async fn get_result(
    s: &SqliteStore,
    tenant: &str,
    id: &str,
) -> StoreResult<Option<ResultRecord>> {
    let row: Option<(String, String)> = sqlx::query_as(
        "SELECT r.body, r.sha256 FROM results r JOIN jobs j ON j.id = r.job_id WHERE j.tenant = ? AND j.id = ? AND j.status = 'succeeded'",
    )
    .bind(tenant)
    .bind(id)
    .fetch_optional(&s.reader)
    .await
    .map_err(db_err)?;
    Ok(row.map(|(body, sha256)| ResultRecord { body, sha256 }))
}

pub(super) async fn replace_result(
    s: &SqliteStore,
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
    .execute(&s.writer)
    .await
    .map_err(db_err)?;
    Ok(done.rows_affected() == 1)
}

pub(super) async fn claim(
    s: &SqliteStore,
    worker: &str,
    lease: Duration,
) -> StoreResult<Option<Claim>> {
    let state = JobState::QUEUED;
    let t = lifecycle::next(state, Event::Claim).map_err(refused)?;
    let mut qb = QueryBuilder::new("UPDATE jobs SET ");
    let v = Values {
        worker: Some(worker),
        lease_ms: Some(lease_ms(lease)),
        ..values(now_ms())
    };
    sql::push_transition(&mut qb, state, &t, v)?;
    qb.push(" WHERE seq = (SELECT seq FROM jobs WHERE status = ")
        .push_bind(state.status.as_str())
        .push(format!(" ORDER BY seq LIMIT 1) RETURNING {JOB_COLS}"));
    let row = qb
        .build_query_as::<JobRow>()
        .fetch_optional(&s.writer)
        .await
        .map_err(db_err)?;
    match row {
        None => Ok(None),
        Some(r) => {
            let job = JobRecord::try_from(r)?;
            Ok(Some(Claim {
                attempt: job.attempt,
                job,
            }))
        }
    }
}

pub(super) async fn heartbeat(
    s: &SqliteStore,
    job_id: &str,
    attempt: i64,
    progress: f64,
    stage: Option<&str>,
    lease: Duration,
) -> StoreResult<Heartbeat> {
    // The lease holder's heartbeat: the lease renewed, the progress raised, and the stage.
    let state = JobState::RUNNING;
    let t = lifecycle::next(state, Event::Heartbeat).map_err(refused)?;
    let mut qb = QueryBuilder::new("UPDATE jobs SET ");
    let v = Values {
        lease_ms: Some(lease_ms(lease)),
        progress: Some(progress),
        ..values(now_ms())
    };
    sql::push_transition(&mut qb, state, &t, v)?;
    qb.push(", stage = COALESCE(")
        .push_bind(stage)
        .push(", stage) WHERE id = ")
        .push_bind(job_id)
        .push(" AND attempt = ")
        .push_bind(attempt);
    sql::push_guard(&mut qb, state);
    qb.push(" RETURNING cancel_requested");
    let row: Option<i64> = qb
        .build_query_scalar()
        .fetch_optional(&s.writer)
        .await
        .map_err(db_err)?;
    Ok(match row {
        None => Heartbeat::Lost,
        Some(c) => Heartbeat::Renewed {
            cancel_requested: c != 0,
        },
    })
}

pub(super) async fn finish(
    s: &SqliteStore,
    job_id: &str,
    attempt: i64,
    outcome: Outcome,
) -> StoreResult<bool> {
    let state = JobState::RUNNING;
    let t = lifecycle::next(state, Event::Finish(outcome.ending())).map_err(refused)?;
    let (error, result) = match &outcome {
        Outcome::Succeeded(body) => (None, Some(body)),
        Outcome::Failed(problem) => (Some(problem.to_string()), None),
        Outcome::Canceled => (None, None),
    };
    let mut tx = s.writer.begin().await.map_err(db_err)?;
    let mut qb = QueryBuilder::new("UPDATE jobs SET ");
    sql::push_transition(&mut qb, state, &t, values(now_ms()))?;
    qb.push(", error = ")
        .push_bind(error)
        .push(" WHERE id = ")
        .push_bind(job_id)
        .push(" AND attempt = ")
        .push_bind(attempt);
    sql::push_guard(&mut qb, state);
    let updated = qb.build().execute(&mut *tx).await.map_err(db_err)?;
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
        #[cfg(any(test, feature = "test-support"))]
        if s.abort_in_result_write {
            std::process::abort();
        }
    }
    SqliteStore::insert_delivery_if_webhook(&mut tx, job_id).await?;
    tx.commit().await.map_err(db_err)?;
    Ok(true)
}

pub(super) async fn release(s: &SqliteStore, job_id: &str, attempt: i64) -> StoreResult<bool> {
    let mut tx = s.writer.begin().await.map_err(db_err)?;
    // The one writer connection serialises this read and the update below.
    let Some(state) = SqliteStore::lease_holder_state(&mut tx, job_id, attempt).await? else {
        return Ok(false);
    };
    let t = lifecycle::next(state, Event::HandBack).map_err(refused)?;
    let mut qb = QueryBuilder::new("UPDATE jobs SET ");
    sql::push_transition(&mut qb, state, &t, values(now_ms()))?;
    qb.push(" WHERE id = ")
        .push_bind(job_id)
        .push(" AND attempt = ")
        .push_bind(attempt);
    sql::push_guard(&mut qb, state);
    qb.build().execute(&mut *tx).await.map_err(db_err)?;
    if t.finishes() {
        SqliteStore::insert_delivery_if_webhook(&mut tx, job_id).await?;
    }
    tx.commit().await.map_err(db_err)?;
    Ok(true)
}

pub(super) async fn request_cancel(
    s: &SqliteStore,
    tenant: &str,
    id: &str,
) -> StoreResult<CancelOutcome> {
    let mut tx = s.writer.begin().await.map_err(db_err)?;
    let Some(row) = sqlx::query_as::<_, JobRow>(&format!(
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
    let job = JobRecord::try_from(row)?;
    let state = JobState {
        status: job.status,
        cancel_requested: job.cancel_requested,
        lost_leases: 0,
    };
    let t = match lifecycle::next(state, Event::Cancel) {
        Ok(t) => t,
        Err(_) => return Ok(CancelOutcome::AlreadyFinished(job)),
    };
    let mut qb = QueryBuilder::new("UPDATE jobs SET ");
    sql::push_transition(&mut qb, state, &t, values(now_ms()))?;
    qb.push(" WHERE id = ").push_bind(id);
    sql::push_guard(&mut qb, state);
    qb.build().execute(&mut *tx).await.map_err(db_err)?;
    if t.finishes() {
        SqliteStore::insert_delivery_if_webhook(&mut tx, id).await?;
    }
    let make = if t.finishes() {
        CancelOutcome::Canceled
    } else {
        CancelOutcome::Requested
    };
    let row = sqlx::query_as::<_, JobRow>(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = ?"))
        .bind(id)
        .fetch_one(&mut *tx)
        .await
        .map_err(db_err)?;
    let job = JobRecord::try_from(row)?;
    tx.commit().await.map_err(db_err)?;
    Ok(make(job))
}

pub(super) async fn requeue_expired(s: &SqliteStore, max_lost: i64) -> StoreResult<Vec<Expired>> {
    let now = now_ms();
    let mut tx = s.writer.begin().await.map_err(db_err)?;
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
        let mut qb = QueryBuilder::new("UPDATE jobs SET ");
        sql::push_transition(&mut qb, state, &t, values(now))?;
        qb.push(" WHERE id = ").push_bind(&id);
        sql::push_guard(&mut qb, state);
        qb.build().execute(&mut *tx).await.map_err(db_err)?;
        if t.finishes() {
            SqliteStore::insert_delivery_if_webhook(&mut tx, &id).await?;
        }
        out.push(Expired {
            job_id: id,
            now: t.status,
        });
    }
    tx.commit().await.map_err(db_err)?;
    Ok(out)
}

impl SqliteStore {
    /// What the lifecycle needs of a job that `attempt` still runs; `None` when it lost the
    /// lease (fenced out) or the job is gone.
    pub(super) async fn lease_holder_state(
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
}

fn lease_ms(d: Duration) -> i64 {
    d.as_millis().min(i64::MAX as u128) as i64
}
