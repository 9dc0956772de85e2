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
    let cols = job_cols("j");
    let rows = sqlx::query_as::<_, DeliveryRow>(&format!(
        "SELECT d.id AS delivery_id, d.attempts AS delivery_attempts, {cols} FROM deliveries d JOIN jobs j ON j.id = d.job_id \
         WHERE d.state = 'pending' AND d.next_at <= ? ORDER BY d.next_at LIMIT ?"
    ))
    .bind(now_ms())
    .bind(limit)
    .fetch_all(&s.reader)
    .await
    .map_err(db_err)?;
    rows.into_iter().map(Delivery::try_from).collect()
}

pub(super) async fn delivery_attempted(
    s: &SqliteStore,
    id: &str,
    delivered: bool,
    retry_at_ms: Option<i64>,
) -> StoreResult<()> {
    let state = delivery_state(delivered, retry_at_ms);
    sqlx::query("UPDATE deliveries SET attempts = attempts + 1, state = ?, next_at = COALESCE(?, next_at) WHERE id = ?")
        .bind(state)
        .bind(retry_at_ms)
        .bind(id)
        .execute(&s.writer)
        .await
        .map_err(db_err)?;
    Ok(())
}
