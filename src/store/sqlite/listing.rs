//! The SQLite side of the listings (`GET /v1/cases`, `GET /v1/jobs`) and of client labels:
//! labels live in a JSON column of their row (read with it) and, for filtering, one row per
//! label in `case_labels` / `job_labels` (removed with the case or job by the foreign key).
//! Pages are keyset pages on `(created_at, id)`, newest first, served by the indexes of
//! migration 3 (`store/sql.rs`, with the filters both backends share).

use super::*;
use sqlx::{QueryBuilder, Sqlite};

/// Write the filter rows of a case's or a job's labels, inside the transaction of its insert.
pub(super) async fn insert_labels(
    tx: &mut sqlx::SqliteConnection,
    table: &str,
    owner_col: &str,
    owner: &str,
    labels: &Labels,
) -> StoreResult<()> {
    for (k, v) in labels {
        sqlx::query(&format!(
            "INSERT INTO {table} ({owner_col}, key, value) VALUES (?, ?, ?)"
        ))
        .bind(owner)
        .bind(k)
        .bind(v)
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
    }
    Ok(())
}

pub(super) async fn list_cases(s: &SqliteStore, q: &ListQuery) -> StoreResult<Vec<CaseSummary>> {
    let mut qb = QueryBuilder::<Sqlite>::new(
        "SELECT c.id, c.created_at, c.fragments, c.labels FROM cases c",
    );
    sql::push_filters(&mut qb, "c", "case_labels", "case_id", q);
    qb.push(" ORDER BY c.created_at DESC, c.id DESC LIMIT ")
        .push_bind(i64::from(q.limit));
    let rows = qb
        .build_query_as::<CaseSummaryRow>()
        .fetch_all(&s.reader)
        .await
        .map_err(db_err)?;
    rows.into_iter().map(CaseSummary::try_from).collect()
}

pub(super) async fn list_jobs(s: &SqliteStore, q: &JobListQuery) -> StoreResult<Vec<JobSummary>> {
    let cols = job_cols("j");
    // The page is chosen first (index order, LIMIT); only its succeeded jobs' results are
    // then read for the best solution's numbers.
    let mut qb = QueryBuilder::<Sqlite>::new(format!(
        "SELECT {cols}, CAST(json_extract(r.body, '$.solutions[0].rank') AS INTEGER) AS best_rank, \
         r.body -> '$.solutions[0].frem' AS best_frem, \
         COALESCE(json_array_length(r.body, '$.solutions[0].warnings'), 0) \
           + COALESCE(json_array_length(r.body, '$.warnings'), 0) AS best_warnings \
         FROM (SELECT * FROM jobs j"
    ));
    sql::push_filters(&mut qb, "j", "job_labels", "job_id", &q.list);
    if let Some(c) = &q.case_id {
        qb.push(" AND j.case_id = ").push_bind(c.clone());
    }
    if !q.statuses.is_empty() {
        qb.push(" AND j.status IN (");
        let mut sep = qb.separated(", ");
        for st in &q.statuses {
            sep.push_bind(st.as_str());
        }
        qb.push(")");
    }
    qb.push(" ORDER BY j.created_at DESC, j.id DESC LIMIT ")
        .push_bind(i64::from(q.list.limit))
        .push(
            ") j LEFT JOIN results r ON r.job_id = j.id AND j.status = 'succeeded' \
             ORDER BY j.created_at DESC, j.id DESC",
        );
    let rows = qb
        .build_query_as::<JobSummaryRow>()
        .fetch_all(&s.reader)
        .await
        .map_err(db_err)?;
    rows.into_iter().map(JobSummary::try_from).collect()
}
