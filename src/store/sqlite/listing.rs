//! The SQLite side of the listings (`GET /v1/cases`, `GET /v1/jobs`) and of client labels:
//! labels live in a JSON column of their row (read with it) and, for filtering, one row per
//! label in `case_labels` / `job_labels` (removed with the case or job by the foreign key).
//! Pages are keyset pages on `(created_at, id)`, newest first, served by the indexes below.

use super::*;
use sqlx::{QueryBuilder, Sqlite};

/// Schema migration 3: labels and the listing indexes.
pub(super) const MIGRATION: &str = r#"
ALTER TABLE cases ADD COLUMN labels TEXT NOT NULL DEFAULT '{}';
ALTER TABLE jobs ADD COLUMN labels TEXT NOT NULL DEFAULT '{}';
CREATE TABLE case_labels (
  case_id TEXT NOT NULL REFERENCES cases(id) ON DELETE CASCADE,
  key TEXT NOT NULL,
  value TEXT NOT NULL,
  PRIMARY KEY (case_id, key)
);
CREATE INDEX case_labels_value ON case_labels(key, value);
CREATE TABLE job_labels (
  job_id TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
  key TEXT NOT NULL,
  value TEXT NOT NULL,
  PRIMARY KEY (job_id, key)
);
CREATE INDEX job_labels_value ON job_labels(key, value);
CREATE INDEX cases_listing ON cases(tenant, created_at, id);
CREATE INDEX jobs_listing ON jobs(tenant, created_at, id);
CREATE INDEX jobs_case_listing ON jobs(tenant, case_id, created_at, id);
CREATE INDEX jobs_status_listing ON jobs(tenant, status, created_at, id);
"#;

/// The JSON text of labels, as stored in the `labels` columns.
pub(super) fn labels_json(labels: &Labels) -> String {
    serde_json::to_string(labels).expect("string maps serialise")
}

/// Parse a `labels` column.
pub(super) fn labels_col(row: &SqliteRow) -> StoreResult<Labels> {
    serde_json::from_value(json_col(row, "labels")?)
        .map_err(|e| StoreError::Corrupt(format!("labels: {e}")))
}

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

/// The filters every listing shares, on the rows of `alias` whose labels are in `table`.
fn push_filters(
    qb: &mut QueryBuilder<'_, Sqlite>,
    alias: &str,
    table: &str,
    owner_col: &str,
    q: &ListQuery,
) {
    qb.push(format!(" WHERE {alias}.tenant = "))
        .push_bind(q.tenant.clone());
    if let Some(t) = q.created_after {
        qb.push(format!(" AND {alias}.created_at >= ")).push_bind(t);
    }
    if let Some(t) = q.created_before {
        qb.push(format!(" AND {alias}.created_at < ")).push_bind(t);
    }
    if let Some(a) = &q.after {
        qb.push(format!(" AND ({alias}.created_at, {alias}.id) < ("))
            .push_bind(a.created_at)
            .push(", ")
            .push_bind(a.id.clone())
            .push(")");
    }
    for (k, v) in &q.labels {
        qb.push(format!(
            " AND EXISTS (SELECT 1 FROM {table} l WHERE l.{owner_col} = {alias}.id AND l.key = "
        ))
        .push_bind(k.clone())
        .push(" AND l.value = ")
        .push_bind(v.clone())
        .push(")");
    }
}

pub(super) async fn list_cases(s: &SqliteStore, q: &ListQuery) -> StoreResult<Vec<CaseSummary>> {
    let mut qb = QueryBuilder::<Sqlite>::new(
        "SELECT c.id, c.created_at, c.fragments, c.labels FROM cases c",
    );
    push_filters(&mut qb, "c", "case_labels", "case_id", q);
    qb.push(" ORDER BY c.created_at DESC, c.id DESC LIMIT ")
        .push_bind(i64::from(q.limit));
    let rows = qb.build().fetch_all(&s.reader).await.map_err(db_err)?;
    rows.iter()
        .map(|r| {
            Ok(CaseSummary {
                id: r.try_get("id").map_err(db_err)?,
                created_at: r.try_get("created_at").map_err(db_err)?,
                fragments: serde_json::from_value(json_col(r, "fragments")?)
                    .map_err(|e| StoreError::Corrupt(format!("fragments: {e}")))?,
                labels: labels_col(r)?,
            })
        })
        .collect()
}

/// The best solution's frem, read as the JSON text of the number: parsed here, so it is the
/// same `f64` the result document gives any JSON reader.
fn frem_col(r: &SqliteRow) -> StoreResult<Option<f64>> {
    let text: Option<String> = r.try_get("best_frem").map_err(db_err)?;
    Ok(text.and_then(|t| t.parse().ok()))
}

pub(super) async fn list_jobs(s: &SqliteStore, q: &JobListQuery) -> StoreResult<Vec<JobSummary>> {
    let cols: String = JOB_COLS
        .split(", ")
        .map(|c| format!("j.{c}"))
        .collect::<Vec<_>>()
        .join(", ");
    // The page is chosen first (index order, LIMIT); only its succeeded jobs' results are
    // then read for the best solution's numbers.
    let mut qb = QueryBuilder::<Sqlite>::new(format!(
        "SELECT {cols}, CAST(json_extract(r.body, '$.solutions[0].rank') AS INTEGER) AS best_rank, \
         r.body -> '$.solutions[0].frem' AS best_frem, \
         COALESCE(json_array_length(r.body, '$.solutions[0].warnings'), 0) \
           + COALESCE(json_array_length(r.body, '$.warnings'), 0) AS best_warnings \
         FROM (SELECT * FROM jobs j"
    ));
    push_filters(&mut qb, "j", "job_labels", "job_id", &q.list);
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
    let rows = qb.build().fetch_all(&s.reader).await.map_err(db_err)?;
    rows.iter()
        .map(|r| {
            let rank: Option<i64> = r.try_get("best_rank").map_err(db_err)?;
            Ok(JobSummary {
                job: job_from_row(r)?,
                best: match rank {
                    Some(rank) => Some(BestSolution {
                        rank,
                        frem: frem_col(r)?,
                        warnings: r.try_get("best_warnings").map_err(db_err)?,
                    }),
                    None => None,
                },
            })
        })
        .collect()
}
