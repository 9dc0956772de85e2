//! The SQLite store's jobs and results: creation under the idempotency key and the queue
//! bounds, the claim, heartbeat, finish, hand-back, cancel and lease expiry that persist what
//! [`crate::lifecycle`] decides (fenced by the attempt number), and the result documents.

use super::*;

pub(super) async fn create_job(
    s: &SqliteStore,
    job: NewJob,
    limits: QueueLimits,
) -> StoreResult<CreateJob> {
    let mut tx = s.writer.begin().await.map_err(db_err)?;
    if let Some((key, hash)) = &job.idempotency {
        let seen: Option<(String, String)> = sqlx::query_as(
            "SELECT request_sha256, job_id FROM idempotency_keys WHERE tenant = ? AND key = ?",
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
            let row =
                sqlx::query_as::<_, JobRow>(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = ?"))
                    .bind(&job_id)
                    .fetch_one(&mut *tx)
                    .await
                    .map_err(db_err)?;
            return Ok(CreateJob::Replayed(JobRecord::try_from(row)?));
        }
    }
    let case: Option<i64> = sqlx::query_scalar("SELECT 1 FROM cases WHERE tenant = ? AND id = ?")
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
    .fetch_one(&mut *tx)
    .await
    .map_err(db_err)?;
    let record = JobRecord::try_from(row)?;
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
    let now = now_ms();
    let t = lifecycle::next(JobState::QUEUED, Event::Claim).map_err(refused)?;
    let row = sqlx::query_as::<_, JobRow>(&format!(
        "UPDATE jobs SET status = ?4, attempt = attempt + 1, lease_owner = ?1, lease_until = ?2, started_at = COALESCE(started_at, ?3) \
         WHERE seq = (SELECT seq FROM jobs WHERE status = ?5 ORDER BY seq LIMIT 1) RETURNING {JOB_COLS}"
    ))
    .bind(worker)
    .bind(now + lease_ms(lease))
    .bind(now)
    .bind(t.status.as_str())
    .bind(JobStatus::Queued.as_str())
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
    let t = lifecycle::next(JobState::RUNNING, Event::Finish(outcome.ending())).map_err(refused)?;
    let (error, result) = match &outcome {
        Outcome::Succeeded(body) => (None, Some(body)),
        Outcome::Failed(problem) => (Some(problem.to_string()), None),
        Outcome::Canceled => (None, None),
    };
    let mut tx = s.writer.begin().await.map_err(db_err)?;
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
        let error = t.error.map(given_up_text).transpose()?;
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
