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

fn from_row(r: &SqliteRow) -> StoreResult<DicomDelivery> {
    let state: String = r.try_get("d_state").map_err(db_err)?;
    let stored: Option<String> = r.try_get("d_stored").map_err(db_err)?;
    Ok(DicomDelivery {
        state: DicomDeliveryState::parse(&state)
            .ok_or_else(|| StoreError::Corrupt(format!("DICOMweb delivery state `{state}`")))?,
        attempts: r.try_get("d_attempts").map_err(db_err)?,
        stored: stored
            .map(|s| serde_json::from_str(&s))
            .transpose()
            .map_err(|e| StoreError::Corrupt(format!("stored series: {e}")))?,
        answer: r.try_get("d_answer").map_err(db_err)?,
        next_at: Some(r.try_get("d_next_at").map_err(db_err)?),
        attempted_at: r.try_get("d_attempted_at").map_err(db_err)?,
    })
}

const COLS: &str = "d.state AS d_state, d.attempts AS d_attempts, d.stored AS d_stored, \
     d.answer AS d_answer, d.next_at AS d_next_at, d.attempted_at AS d_attempted_at";

pub(super) async fn get(
    s: &SqliteStore,
    tenant: &str,
    job_id: &str,
) -> StoreResult<Option<DicomDelivery>> {
    let row = sqlx::query(&format!(
        "SELECT {COLS} FROM dicom_deliveries d JOIN jobs j ON j.id = d.job_id WHERE d.job_id = ? AND j.tenant = ?"
    ))
    .bind(job_id)
    .bind(tenant)
    .fetch_optional(&s.reader)
    .await
    .map_err(db_err)?;
    row.as_ref().map(from_row).transpose()
}

pub(super) async fn due(
    s: &SqliteStore,
    limit: i64,
    claim: Duration,
) -> StoreResult<Vec<DueDicomDelivery>> {
    let cols: String = JOB_COLS
        .split(", ")
        .map(|c| format!("j.{c}"))
        .collect::<Vec<_>>()
        .join(", ");
    let now = now_ms();
    let mut tx = s.writer.begin().await.map_err(db_err)?;
    let rows = sqlx::query(&format!(
        "SELECT d.attempts AS d_attempts, {cols} FROM dicom_deliveries d JOIN jobs j ON j.id = d.job_id \
         WHERE d.state = 'pending' AND j.status = 'succeeded' AND d.next_at <= ? ORDER BY d.next_at, j.finished_at LIMIT ?"
    ))
    .bind(now)
    .bind(limit)
    .fetch_all(&mut *tx)
    .await
    .map_err(db_err)?;
    let mut out = Vec::with_capacity(rows.len());
    for r in &rows {
        let job = job_from_row(r)?;
        sqlx::query("UPDATE dicom_deliveries SET next_at = ? WHERE job_id = ?")
            .bind(now + claim.as_millis() as i64)
            .bind(&job.id)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
        out.push(DueDicomDelivery {
            attempts: r.try_get("d_attempts").map_err(db_err)?,
            job,
        });
    }
    tx.commit().await.map_err(db_err)?;
    Ok(out)
}

pub(super) async fn attempted(
    s: &SqliteStore,
    job_id: &str,
    attempt: DicomAttempt,
) -> StoreResult<()> {
    let (state, next_at, answer, stored) = match attempt {
        DicomAttempt::Delivered { stored, answer } => (
            DicomDeliveryState::Delivered,
            None,
            answer,
            Some(serde_json::to_string(&stored).expect("JSON serialises")),
        ),
        DicomAttempt::Retry { at_ms, answer } => {
            (DicomDeliveryState::Pending, Some(at_ms), answer, None)
        }
        DicomAttempt::Failed { answer } => (DicomDeliveryState::Failed, None, answer, None),
    };
    sqlx::query(
        "UPDATE dicom_deliveries SET attempts = attempts + 1, state = ?, next_at = COALESCE(?, next_at), \
         answer = ?, stored = COALESCE(?, stored), attempted_at = ? WHERE job_id = ?",
    )
    .bind(state.as_str())
    .bind(next_at)
    .bind(answer)
    .bind(stored)
    .bind(now_ms())
    .bind(job_id)
    .execute(&s.writer)
    .await
    .map_err(db_err)?;
    Ok(())
}
