//! The PostgreSQL store's webhook deliveries: one row per completion notice in `deliveries`,
//! queued in the transaction that finishes the job; reading due ones claims them for a while,
//! so one completion is not sent by every replica.

use super::*;

/// How long a delivery read by [`JobStore::due_deliveries`] is hidden from other replicas: a
/// batch of 16 deliveries, 8 in flight with a 10 s timeout each, is done (and recorded) in
/// about 20 s, so another replica does not send the same one again meanwhile. A replica that
/// dies mid-batch delays those deliveries by this much, nothing more (it was 5 minutes, and
/// the kill trials saw a completion notice wait that long); a batch slower than this may
/// be sent twice, with the same delivery id.
const DELIVERY_CLAIM_MS: i64 = 60 * 1000;

pub(super) async fn insert_delivery_if_webhook(
    conn: &mut PgConnection,
    job_id: &str,
) -> StoreResult<()> {
    sqlx::query(
        "INSERT INTO deliveries (id, job_id, state, attempts, next_at) \
         SELECT $1, id, 'pending', 0, boneset_now_ms() FROM jobs WHERE id = $2 AND webhook_url IS NOT NULL",
    )
    .bind(new_id("dlv"))
    .bind(job_id)
    .execute(conn)
    .await
    .map_err(db_err)?;
    Ok(())
}

pub(super) async fn due_deliveries(s: &PgStore, limit: i64) -> StoreResult<Vec<Delivery>> {
    let cols = job_cols("j");
    // Reading claims: the deliveries returned are hidden from the other replicas for
    // DELIVERY_CLAIM_MS (or until `delivery_attempted` reschedules them), so one
    // completion is not POSTed by every replica at once.
    let rows = sqlx::query_as::<_, DeliveryRow>(&format!(
        "WITH due AS (SELECT id, next_at FROM deliveries WHERE state = 'pending' AND next_at <= boneset_now_ms() \
                      ORDER BY next_at LIMIT $1 FOR UPDATE SKIP LOCKED), \
         claimed AS (UPDATE deliveries d SET next_at = boneset_now_ms() + $2 FROM due WHERE d.id = due.id \
                      RETURNING d.id, d.attempts, d.job_id, due.next_at AS due_at) \
         SELECT c.id AS delivery_id, c.attempts AS delivery_attempts, {cols} FROM claimed c JOIN jobs j ON j.id = c.job_id \
         ORDER BY c.due_at"
    ))
    .bind(limit)
    .bind(DELIVERY_CLAIM_MS)
    .fetch_all(&s.pool)
    .await
    .map_err(db_err)?;
    rows.into_iter().map(Delivery::try_from).collect()
}

pub(super) async fn delivery_attempted(
    s: &PgStore,
    id: &str,
    delivered: bool,
    retry_at_ms: Option<i64>,
) -> StoreResult<()> {
    let state = delivery_state(delivered, retry_at_ms);
    sqlx::query(
        "UPDATE deliveries SET attempts = attempts + 1, state = $1, next_at = COALESCE($2, next_at) WHERE id = $3",
    )
    .bind(state)
    .bind(retry_at_ms)
    .bind(id)
    .execute(&s.pool)
    .await
    .map_err(db_err)?;
    Ok(())
}
