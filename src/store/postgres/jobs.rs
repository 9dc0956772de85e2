//! The PostgreSQL store's jobs and results: creation under the idempotency key and the queue
//! bounds (an advisory lock across replicas), claims with `FOR UPDATE SKIP LOCKED`, and the
//! heartbeat, finish, hand-back, cancel and lease expiry that persist what
//! [`crate::lifecycle`] decides (fenced by the attempt number, timed by the database's clock).

use super::*;
use crate::store::sql::{self, Now, Values};
use sqlx::QueryBuilder;

/// The store's values for [`sql::push_transition`]: the database server's clock (one clock
/// for every replica), PostgreSQL's `GREATEST`.
const VALUES: Values<'static> = Values {
    now: Now::Sql("boneset_now_ms()"),
    greatest: "GREATEST",
    worker: None,
    lease_ms: None,
    progress: None,
};

pub(super) async fn create_job(
    s: &PgStore,
    job: NewJob,
    limits: QueueLimits,
) -> StoreResult<CreateJob> {
    // One transaction under the queue lock: the checks and the insert see the same queue, and
    // a refusal (returned before the commit) rolls back with nothing written.
    let mut tx = s.pool.begin().await.map_err(db_err)?;
    sqlx::query("SELECT pg_advisory_xact_lock($1)")
        .bind(QUEUE_LOCK)
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
    if let Some(answer) = replay(&mut tx, &job).await? {
        return Ok(answer);
    }
    if let Some(refusal) = admission(&mut tx, &job, limits).await? {
        return Ok(refusal);
    }
    let record = insert_job(&mut tx, &job).await?;
    notify_work(&mut tx).await?;
    tx.commit().await.map_err(db_err)?;
    Ok(CreateJob::Created(record))
}

/// The answer to a request whose idempotency key was seen before: the job it created, or a
/// refusal when the key comes with a different request; `None` for a new request.
async fn replay(conn: &mut sqlx::PgConnection, job: &NewJob) -> StoreResult<Option<CreateJob>> {
    let Some((key, hash)) = &job.idempotency else {
        return Ok(None);
    };
    let seen: Option<(String, String)> = sqlx::query_as(
        "SELECT request_sha256, job_id FROM idempotency_keys WHERE tenant = $1 AND key = $2",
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
    let row = sqlx::query_as::<_, JobRow>(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = $1"))
        .bind(&job_id)
        .fetch_one(&mut *conn)
        .await
        .map_err(db_err)?;
    Ok(Some(CreateJob::Replayed(JobRecord::try_from(row)?)))
}

/// Why a new job cannot be queued (its case is gone, or a queue bound is reached), or `None`
/// when it can. The case row stays locked until the transaction ends.
async fn admission(
    conn: &mut sqlx::PgConnection,
    job: &NewJob,
    limits: QueueLimits,
) -> StoreResult<Option<CreateJob>> {
    // FOR KEY SHARE: the case cannot be deleted under the job being created.
    let case: Option<i32> =
        sqlx::query_scalar("SELECT 1 FROM cases WHERE tenant = $1 AND id = $2 FOR KEY SHARE")
            .bind(&job.tenant)
            .bind(&job.case_id)
            .fetch_optional(&mut *conn)
            .await
            .map_err(db_err)?;
    if case.is_none() {
        return Ok(Some(CreateJob::CaseNotFound));
    }
    let (all, mine): (i64, i64) = sqlx::query_as(
        "SELECT COUNT(*), COUNT(*) FILTER (WHERE tenant = $1) FROM jobs WHERE status = 'queued'",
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
/// repeated request finds this job).
async fn insert_job(conn: &mut sqlx::PgConnection, job: &NewJob) -> StoreResult<JobRecord> {
    let row = sqlx::query_as::<_, JobRow>(&format!(
        "INSERT INTO jobs (id, tenant, case_id, status, parameters, created_at, webhook_url, webhook_secret, labels) \
         VALUES ($1, $2, $3, 'queued', $4, boneset_now_ms(), $5, $6, $7) RETURNING {JOB_COLS}"
    ))
    .bind(&job.id)
    .bind(&job.tenant)
    .bind(&job.case_id)
    .bind(job.parameters.to_string())
    .bind(job.webhook.as_ref().map(|w| w.url.clone()))
    .bind(job.webhook.as_ref().map(|w| w.secret.clone()))
    .bind(labels_json(&job.labels))
    .fetch_one(&mut *conn)
    .await
    .map_err(db_err)?;
    let record = JobRecord::try_from(row)?;
    listing::insert_labels(&mut *conn, "job_labels", "job_id", &job.id, &job.labels).await?;
    if let Some((key, hash)) = &job.idempotency {
        sqlx::query(
            "INSERT INTO idempotency_keys (tenant, key, request_sha256, job_id, created_at) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(&job.tenant)
        .bind(key)
        .bind(hash)
        .bind(&job.id)
        .bind(record.created_at)
        .execute(&mut *conn)
        .await
        .map_err(db_err)?;
    }
    Ok(record)
}

pub(super) async fn get_job(s: &PgStore, tenant: &str, id: &str) -> StoreResult<Option<JobRecord>> {
    let row = sqlx::query_as::<_, JobRow>(&format!(
        "SELECT {JOB_COLS} FROM jobs WHERE tenant = $1 AND id = $2"
    ))
    .bind(tenant)
    .bind(id)
    .fetch_optional(&s.pool)
    .await
    .map_err(db_err)?;
    row.map(JobRecord::try_from).transpose()
}

pub(super) async fn delete_job(s: &PgStore, tenant: &str, id: &str) -> StoreResult<Deleted> {
    let mut tx = s.pool.begin().await.map_err(db_err)?;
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

pub(super) async fn get_result(
    s: &PgStore,
    tenant: &str,
    id: &str,
) -> StoreResult<Option<ResultRecord>> {
    let row: Option<(Vec<u8>, String)> = sqlx::query_as(
        "SELECT b.data, r.sha256 FROM results r JOIN jobs j ON j.id = r.job_id JOIN blobs b ON b.sha256 = r.sha256 \
         WHERE j.tenant = $1 AND j.id = $2 AND j.status = 'succeeded'",
    )
    .bind(tenant)
    .bind(id)
    .fetch_optional(&s.pool)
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

pub(super) async fn replace_result(
    s: &PgStore,
    tenant: &str,
    id: &str,
    expected_sha256: &str,
    body: String,
) -> StoreResult<bool> {
    let sha = sha256_hex(body.as_bytes());
    let mut tx = s.pool.begin().await.map_err(db_err)?;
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

pub(super) async fn claim(
    s: &PgStore,
    worker: &str,
    lease: Duration,
) -> StoreResult<Option<Claim>> {
    // One statement: the row is locked, skipped by every other claimer, updated and
    // returned in a single short transaction.
    let state = JobState::QUEUED;
    let t = lifecycle::next(state, Event::Claim).map_err(refused)?;
    let mut qb = QueryBuilder::new("UPDATE jobs SET ");
    let v = Values {
        worker: Some(worker),
        lease_ms: Some(lease_ms(lease)),
        ..VALUES
    };
    sql::push_transition(&mut qb, state, &t, v)?;
    qb.push(" WHERE seq = (SELECT seq FROM jobs WHERE status = ")
        .push_bind(state.status.as_str())
        .push(format!(
            " ORDER BY seq LIMIT 1 FOR UPDATE SKIP LOCKED) RETURNING {JOB_COLS}"
        ));
    let row = qb
        .build_query_as::<JobRow>()
        .fetch_optional(&s.pool)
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
    s: &PgStore,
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
        ..VALUES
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
    let row: Option<bool> = qb
        .build_query_scalar()
        .fetch_optional(&s.pool)
        .await
        .map_err(db_err)?;
    Ok(match row {
        None => Heartbeat::Lost,
        Some(c) => Heartbeat::Renewed {
            cancel_requested: c,
        },
    })
}

pub(super) async fn finish(
    s: &PgStore,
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
    let mut tx = s.pool.begin().await.map_err(db_err)?;
    // The fence: only the attempt holding the lease moves the job to a terminal status.
    let mut qb = QueryBuilder::new("UPDATE jobs SET ");
    sql::push_transition(&mut qb, state, &t, VALUES)?;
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

pub(super) async fn release(s: &PgStore, job_id: &str, attempt: i64) -> StoreResult<bool> {
    let mut tx = s.pool.begin().await.map_err(db_err)?;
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
    let mut qb = QueryBuilder::new("UPDATE jobs SET ");
    sql::push_transition(&mut qb, state, &t, VALUES)?;
    qb.push(" WHERE id = ")
        .push_bind(job_id)
        .push(" AND attempt = ")
        .push_bind(attempt);
    sql::push_guard(&mut qb, state);
    qb.build().execute(&mut *tx).await.map_err(db_err)?;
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

pub(super) async fn request_cancel(
    s: &PgStore,
    tenant: &str,
    id: &str,
) -> StoreResult<CancelOutcome> {
    let mut tx = s.pool.begin().await.map_err(db_err)?;
    let Some(row) = sqlx::query_as::<_, JobRow>(&format!(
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
    sql::push_transition(&mut qb, state, &t, VALUES)?;
    qb.push(" WHERE id = ").push_bind(id);
    sql::push_guard(&mut qb, state);
    qb.build().execute(&mut *tx).await.map_err(db_err)?;
    if t.finishes() {
        insert_delivery_if_webhook(&mut tx, id).await?;
    }
    let make = if t.finishes() {
        CancelOutcome::Canceled
    } else {
        CancelOutcome::Requested
    };
    let row = sqlx::query_as::<_, JobRow>(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = $1"))
        .bind(id)
        .fetch_one(&mut *tx)
        .await
        .map_err(db_err)?;
    let job = JobRecord::try_from(row)?;
    tx.commit().await.map_err(db_err)?;
    Ok(make(job))
}

pub(super) async fn requeue_expired(s: &PgStore, max_lost: i64) -> StoreResult<Vec<Expired>> {
    let mut tx = s.pool.begin().await.map_err(db_err)?;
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
        let mut qb = QueryBuilder::new("UPDATE jobs SET ");
        sql::push_transition(&mut qb, state, &t, VALUES)?;
        qb.push(" WHERE id = ").push_bind(&id);
        sql::push_guard(&mut qb, state);
        qb.build().execute(&mut *tx).await.map_err(db_err)?;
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

fn lease_ms(d: Duration) -> i64 {
    d.as_millis().min(i64::MAX as u128 / 2) as i64
}
