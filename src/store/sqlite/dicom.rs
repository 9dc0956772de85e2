//! The SQLite side of the DICOMweb pushes: one row per job in `dicom_deliveries`, removed
//! with the job (foreign key, `ON DELETE CASCADE`).

use super::*;

/// Schema migration 2: the DICOMweb pushes.
pub(super) const MIGRATION: &str = r#"
CREATE TABLE dicom_deliveries (
  job_id TEXT PRIMARY KEY REFERENCES jobs(id) ON DELETE CASCADE,
  state TEXT NOT NULL,
  attempts INTEGER NOT NULL DEFAULT 0,
  next_at INTEGER NOT NULL DEFAULT 0,
  attempted_at INTEGER,
  answer TEXT,
  stored TEXT
);
CREATE INDEX dicom_deliveries_due ON dicom_deliveries(state, next_at);
"#;

pub(super) async fn add(s: &SqliteStore, job_id: &str) -> StoreResult<()> {
    sqlx::query(
        "INSERT INTO dicom_deliveries (job_id, state) SELECT id, 'pending' FROM jobs WHERE id = ? \
         ON CONFLICT (job_id) DO NOTHING",
    )
    .bind(job_id)
    .execute(&s.writer)
    .await
    .map_err(db_err)?;
    Ok(())
}

pub(super) async fn get(
    s: &SqliteStore,
    tenant: &str,
    job_id: &str,
) -> StoreResult<Option<DicomDelivery>> {
    let row = sqlx::query_as::<_, DicomDeliveryRow>(&format!(
        "SELECT {DICOM_COLS} FROM dicom_deliveries d JOIN jobs j ON j.id = d.job_id WHERE d.job_id = ? AND j.tenant = ?"
    ))
    .bind(job_id)
    .bind(tenant)
    .fetch_optional(&s.reader)
    .await
    .map_err(db_err)?;
    row.map(DicomDelivery::try_from).transpose()
}

pub(super) async fn due(
    s: &SqliteStore,
    limit: i64,
    claim: Duration,
) -> StoreResult<Vec<DueDicomDelivery>> {
    let cols = job_cols("j");
    let now = now_ms();
    let mut tx = s.writer.begin().await.map_err(db_err)?;
    let rows = sqlx::query_as::<_, DueDicomRow>(&format!(
        "SELECT d.attempts AS d_attempts, {cols} FROM dicom_deliveries d JOIN jobs j ON j.id = d.job_id \
         WHERE d.state = 'pending' AND j.status = 'succeeded' AND d.next_at <= ? ORDER BY d.next_at, j.finished_at LIMIT ?"
    ))
    .bind(now)
    .bind(limit)
    .fetch_all(&mut *tx)
    .await
    .map_err(db_err)?;
    let mut out = Vec::with_capacity(rows.len());
    for r in rows {
        let due = DueDicomDelivery::try_from(r)?;
        sqlx::query("UPDATE dicom_deliveries SET next_at = ? WHERE job_id = ?")
            .bind(now + claim.as_millis() as i64)
            .bind(&due.job.id)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
        out.push(due);
    }
    tx.commit().await.map_err(db_err)?;
    Ok(out)
}

pub(super) async fn attempted(
    s: &SqliteStore,
    job_id: &str,
    attempt: DicomAttempt,
) -> StoreResult<()> {
    let row = DicomAttemptRow::from(attempt);
    sqlx::query(
        "UPDATE dicom_deliveries SET attempts = attempts + 1, state = ?, next_at = COALESCE(?, next_at), \
         answer = ?, stored = COALESCE(?, stored), attempted_at = ? WHERE job_id = ?",
    )
    .bind(row.state.as_str())
    .bind(row.next_at)
    .bind(row.answer)
    .bind(row.stored)
    .bind(now_ms())
    .bind(job_id)
    .execute(&s.writer)
    .await
    .map_err(db_err)?;
    Ok(())
}

pub(super) async fn requeue(
    s: &SqliteStore,
    tenant: &str,
    job_id: &str,
) -> StoreResult<Option<DicomDelivery>> {
    // The state guard makes the reset happen once, however many callers race for it; the
    // job guard keeps it to the tenant's own succeeded jobs (the API checked both already,
    // but the job may have been deleted since).
    let row = sqlx::query_as::<_, DicomDeliveryRow>(&format!(
        "UPDATE dicom_deliveries AS d SET state = 'pending', attempts = 0, next_at = ? \
         WHERE d.job_id = ? AND d.state = 'failed' \
         AND EXISTS (SELECT 1 FROM jobs j WHERE j.id = d.job_id AND j.tenant = ? AND j.status = 'succeeded') \
         RETURNING {DICOM_RETURNING}"
    ))
    .bind(now_ms())
    .bind(job_id)
    .bind(tenant)
    .fetch_optional(&s.writer)
    .await
    .map_err(db_err)?;
    row.map(DicomDelivery::try_from).transpose()
}
