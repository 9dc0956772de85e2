//! The SQLite store's webhook deliveries: one row per completion notice in `deliveries`,
//! queued in the transaction that finishes the job, read when due, rescheduled or closed after
//! each attempt.

use super::*;

impl SqliteStore {
    pub(super) async fn insert_delivery_if_webhook(
        tx: &mut sqlx::SqliteConnection,
        job_id: &str,
    ) -> StoreResult<()> {
        sqlx::query(
            "INSERT INTO deliveries (id, job_id, state, attempts, next_at) SELECT ?1, id, 'pending', 0, ?2 FROM jobs WHERE id = ?3 AND webhook_url IS NOT NULL",
        )
        .bind(new_id("dlv"))
        .bind(now_ms())
        .bind(job_id)
        .execute(tx)
        .await
        .map_err(db_err)?;
        Ok(())
    }
}

pub(super) async fn due_deliveries(s: &SqliteStore, limit: i64) -> StoreResult<Vec<Delivery>> {
    let cols: String = JOB_COLS
        .split(", ")
        .map(|c| format!("j.{c}"))
        .collect::<Vec<_>>()
        .join(", ");
    let rows = sqlx::query(&format!(
        "SELECT d.id AS delivery_id, d.attempts AS delivery_attempts, {cols} FROM deliveries d JOIN jobs j ON j.id = d.job_id \
         WHERE d.state = 'pending' AND d.next_at <= ? ORDER BY d.next_at LIMIT ?"
    ))
    .bind(now_ms())
    .bind(limit)
    .fetch_all(&s.reader)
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

pub(super) async fn delivery_attempted(
    s: &SqliteStore,
    id: &str,
    delivered: bool,
    retry_at_ms: Option<i64>,
) -> StoreResult<()> {
    let state = match (delivered, retry_at_ms) {
        (true, _) => "delivered",
        (false, Some(_)) => "pending",
        (false, None) => "gave_up",
    };
    sqlx::query("UPDATE deliveries SET attempts = attempts + 1, state = ?, next_at = COALESCE(?, next_at) WHERE id = ?")
        .bind(state)
        .bind(retry_at_ms)
        .bind(id)
        .execute(&s.writer)
        .await
        .map_err(db_err)?;
    Ok(())
}
