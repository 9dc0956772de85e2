//! The PostgreSQL side of the DICOMweb pushes: one row per job in `dicom_deliveries`,
//! removed with the job (foreign key, `ON DELETE CASCADE`); due pushes are claimed with
//! `FOR UPDATE SKIP LOCKED` so one replica pushes each.

use super::*;

/// Schema migration 2: the DICOMweb pushes.
pub(super) const MIGRATION: &str = r#"
CREATE TABLE dicom_deliveries (
  job_id TEXT PRIMARY KEY REFERENCES jobs(id) ON DELETE CASCADE,
  state TEXT NOT NULL CHECK (state IN ('pending', 'delivered', 'failed')),
  attempts BIGINT NOT NULL DEFAULT 0,
  next_at BIGINT NOT NULL DEFAULT 0,
  attempted_at BIGINT,
  answer TEXT,
  stored TEXT
);
CREATE INDEX dicom_deliveries_due ON dicom_deliveries(state, next_at);
"#;

pub(super) async fn add(s: &PgStore, job_id: &str) -> StoreResult<()> {
    sqlx::query(
        "INSERT INTO dicom_deliveries (job_id, state) SELECT id, 'pending' FROM jobs WHERE id = $1 \
         ON CONFLICT (job_id) DO NOTHING",
    )
    .bind(job_id)
    .execute(&s.pool)
    .await
    .map_err(db_err)?;
    Ok(())
}

pub(super) async fn get(
    s: &PgStore,
    tenant: &str,
    job_id: &str,
) -> StoreResult<Option<DicomDelivery>> {
    let row = sqlx::query_as::<_, DicomDeliveryRow>(&format!(
        "SELECT {DICOM_COLS} FROM dicom_deliveries d JOIN jobs j ON j.id = d.job_id WHERE d.job_id = $1 AND j.tenant = $2"
    ))
    .bind(job_id)
    .bind(tenant)
    .fetch_optional(&s.pool)
    .await
    .map_err(db_err)?;
    row.map(DicomDelivery::try_from).transpose()
}

pub(super) async fn due(
    s: &PgStore,
    limit: i64,
    claim: Duration,
) -> StoreResult<Vec<DueDicomDelivery>> {
    let cols = job_cols("j");
    let rows = sqlx::query_as::<_, DueDicomRow>(&format!(
        "WITH due AS (SELECT d.job_id, d.next_at FROM dicom_deliveries d JOIN jobs j ON j.id = d.job_id \
                      WHERE d.state = 'pending' AND j.status = 'succeeded' AND d.next_at <= boneset_now_ms() \
                      ORDER BY d.next_at LIMIT $1 FOR UPDATE OF d SKIP LOCKED), \
         claimed AS (UPDATE dicom_deliveries d SET next_at = boneset_now_ms() + $2 FROM due WHERE d.job_id = due.job_id \
                      RETURNING d.job_id, d.attempts, due.next_at AS due_at) \
         SELECT c.attempts AS d_attempts, {cols} FROM claimed c JOIN jobs j ON j.id = c.job_id ORDER BY c.due_at"
    ))
    .bind(limit)
    .bind(claim.as_millis() as i64)
    .fetch_all(&s.pool)
    .await
    .map_err(db_err)?;
    rows.into_iter().map(DueDicomDelivery::try_from).collect()
}

pub(super) async fn attempted(s: &PgStore, job_id: &str, attempt: DicomAttempt) -> StoreResult<()> {
    let row = DicomAttemptRow::from(attempt);
    sqlx::query(
        "UPDATE dicom_deliveries SET attempts = attempts + 1, state = $1, next_at = COALESCE($2, next_at), \
         answer = $3, stored = COALESCE($4, stored), attempted_at = boneset_now_ms() WHERE job_id = $5",
    )
    .bind(row.state.as_str())
    .bind(row.next_at)
    .bind(row.answer)
    .bind(row.stored)
    .bind(job_id)
    .execute(&s.pool)
    .await
    .map_err(db_err)?;
    Ok(())
}

pub(super) async fn requeue(
    s: &PgStore,
    tenant: &str,
    job_id: &str,
) -> StoreResult<Option<DicomDelivery>> {
    // One statement: under READ COMMITTED a second replica's UPDATE waits for the first's
    // row lock, then re-checks `state = 'failed'` on the new row and matches nothing, so the
    // push is reset (and sent) once.
    let row = sqlx::query_as::<_, DicomDeliveryRow>(&format!(
        "UPDATE dicom_deliveries AS d SET state = 'pending', attempts = 0, next_at = boneset_now_ms() \
         WHERE d.job_id = $1 AND d.state = 'failed' \
         AND EXISTS (SELECT 1 FROM jobs j WHERE j.id = d.job_id AND j.tenant = $2 AND j.status = 'succeeded') \
         RETURNING {DICOM_RETURNING}"
    ))
    .bind(job_id)
    .bind(tenant)
    .fetch_optional(&s.pool)
    .await
    .map_err(db_err)?;
    row.map(DicomDelivery::try_from).transpose()
}
