//! The PostgreSQL side of the listings (`GET /v1/cases`, `GET /v1/jobs`) and of client
//! labels: labels live in a JSON text column of their row (read with it) and, for filtering,
//! one row per label in `case_labels` / `job_labels` (removed with the case or job by the
//! foreign key). Pages are keyset pages on `(created_at, id)`, newest first, served by the
//! indexes of migration 3 (`store/sql.rs`, with the filters both backends share).

use super::*;
use sqlx::{Postgres, QueryBuilder};

/// Write the filter rows of a case's or a job's labels, inside the transaction of its insert.
pub(super) async fn insert_labels(
    conn: &mut PgConnection,
    table: &str,
    owner_col: &str,
    owner: &str,
    labels: &Labels,
) -> StoreResult<()> {
    if labels.is_empty() {
        return Ok(());
    }
    let (keys, values): (Vec<&str>, Vec<&str>) =
        labels.iter().map(|(k, v)| (k.as_str(), v.as_str())).unzip();
    sqlx::query(&format!(
        "INSERT INTO {table} ({owner_col}, key, value) SELECT $1, k, v FROM UNNEST($2::text[], $3::text[]) AS l(k, v)"
    ))
    .bind(owner)
    .bind(keys)
    .bind(values)
    .execute(conn)
    .await
    .map_err(db_err)?;
    Ok(())
}

pub(super) async fn list_cases(s: &PgStore, q: &ListQuery) -> StoreResult<Vec<CaseSummary>> {
    let mut qb = QueryBuilder::<Postgres>::new(
        "SELECT c.id, c.created_at, c.fragments, c.labels FROM cases c",
    );
    sql::push_filters(&mut qb, "c", "case_labels", "case_id", q);
    qb.push(" ORDER BY c.created_at DESC, c.id DESC LIMIT ")
        .push_bind(i64::from(q.limit));
    let rows = qb
        .build_query_as::<CaseSummaryRow>()
        .fetch_all(&s.pool)
        .await
        .map_err(db_err)?;
    rows.into_iter().map(CaseSummary::try_from).collect()
}

pub(super) async fn list_jobs(s: &PgStore, q: &JobListQuery) -> StoreResult<Vec<JobSummary>> {
    let cols = job_cols("j");
    // The page is chosen first (index order, LIMIT); only its succeeded jobs' result blobs
    // are then parsed, once each, for the best solution's numbers.
    let mut qb = QueryBuilder::<Postgres>::new(format!(
        "SELECT {cols}, (d.doc->'solutions'->0->>'rank')::bigint AS best_rank, \
         d.doc->'solutions'->0->>'frem' AS best_frem, \
         (CASE WHEN json_typeof(d.doc->'solutions'->0->'warnings') = 'array' \
               THEN json_array_length(d.doc->'solutions'->0->'warnings') ELSE 0 END \
          + CASE WHEN json_typeof(d.doc->'warnings') = 'array' \
               THEN json_array_length(d.doc->'warnings') ELSE 0 END)::bigint AS best_warnings \
         FROM (SELECT * FROM jobs j"
    ));
    sql::push_filters(&mut qb, "j", "job_labels", "job_id", &q.list);
    if let Some(c) = &q.case_id {
        qb.push(" AND j.case_id = ").push_bind(c.clone());
    }
    if !q.statuses.is_empty() {
        let statuses: Vec<&str> = q.statuses.iter().map(|st| st.as_str()).collect();
        qb.push(" AND j.status = ANY(")
            .push_bind(statuses)
            .push(")");
    }
    qb.push(" ORDER BY j.created_at DESC, j.id DESC LIMIT ")
        .push_bind(i64::from(q.list.limit))
        .push(
            ") j LEFT JOIN LATERAL (SELECT convert_from(b.data, 'UTF8')::json AS doc \
             FROM results r JOIN blobs b ON b.sha256 = r.sha256 \
             WHERE r.job_id = j.id AND j.status = 'succeeded') d ON true \
             ORDER BY j.created_at DESC, j.id DESC",
        );
    let rows = qb
        .build_query_as::<JobSummaryRow>()
        .fetch_all(&s.pool)
        .await
        .map_err(db_err)?;
    rows.into_iter().map(JobSummary::try_from).collect()
}
