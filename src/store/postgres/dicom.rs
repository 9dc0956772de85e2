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

fn from_row(r: &PgRow) -> StoreResult<DicomDelivery> {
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
    s: &PgStore,
    tenant: &str,
    job_id: &str,
) -> StoreResult<Option<DicomDelivery>> {
    let row = sqlx::query(&format!(
        "SELECT {COLS} FROM dicom_deliveries d JOIN jobs j ON j.id = d.job_id WHERE d.job_id = $1 AND j.tenant = $2"
    ))
    .bind(job_id)
    .bind(tenant)
    .fetch_optional(&s.pool)
    .await
    .map_err(db_err)?;
    row.as_ref().map(from_row).transpose()
}

pub(super) async fn due(
    s: &PgStore,
    limit: i64,
    claim: Duration,
) -> StoreResult<Vec<DueDicomDelivery>> {
    let cols: String = JOB_COLS
        .split(", ")
        .map(|c| format!("j.{c}"))
        .collect::<Vec<_>>()
        .join(", ");
    let rows = sqlx::query(&format!(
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
    rows.iter()
        .map(|r| {
            Ok(DueDicomDelivery {
                attempts: r.try_get("d_attempts").map_err(db_err)?,
                job: job_from_row(r)?,
            })
        })
        .collect()
}

pub(super) async fn attempted(s: &PgStore, job_id: &str, attempt: DicomAttempt) -> StoreResult<()> {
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
        "UPDATE dicom_deliveries SET attempts = attempts + 1, state = $1, next_at = COALESCE($2, next_at), \
         answer = $3, stored = COALESCE($4, stored), attempted_at = boneset_now_ms() WHERE job_id = $5",
    )
    .bind(state.as_str())
    .bind(next_at)
    .bind(answer)
    .bind(stored)
    .bind(job_id)
    .execute(&s.pool)
    .await
    .map_err(db_err)?;
    Ok(())
}
