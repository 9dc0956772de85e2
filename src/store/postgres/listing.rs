//! The PostgreSQL side of the listings (`GET /v1/cases`, `GET /v1/jobs`) and of client
//! labels: labels live in a JSON text column of their row (read with it) and, for filtering,
//! one row per label in `case_labels` / `job_labels` (removed with the case or job by the
//! foreign key). Pages are keyset pages on `(created_at, id)`, newest first, served by the
//! indexes below.

use super::*;
use sqlx::{Postgres, QueryBuilder};

/// Schema migration 3: labels and the listing indexes. Additive only: replicas of the
/// previous release insert rows without labels and get the default.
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
pub(super) fn labels_col(row: &PgRow) -> StoreResult<Labels> {
    serde_json::from_value(json_col(row, "labels")?)
        .map_err(|e| StoreError::Corrupt(format!("labels: {e}")))
}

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

/// The filters every listing shares, on the rows of `alias` whose labels are in `table`.
fn push_filters(
    qb: &mut QueryBuilder<'_, Postgres>,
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

pub(super) async fn list_cases(s: &PgStore, q: &ListQuery) -> StoreResult<Vec<CaseSummary>> {
    let mut qb = QueryBuilder::<Postgres>::new(
        "SELECT c.id, c.created_at, c.fragments, c.labels FROM cases c",
    );
    push_filters(&mut qb, "c", "case_labels", "case_id", q);
    qb.push(" ORDER BY c.created_at DESC, c.id DESC LIMIT ")
        .push_bind(i64::from(q.limit));
    let rows = qb.build().fetch_all(&s.pool).await.map_err(db_err)?;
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
fn frem_col(r: &PgRow) -> StoreResult<Option<f64>> {
    let text: Option<String> = r.try_get("best_frem").map_err(db_err)?;
    Ok(text.and_then(|t| t.parse().ok()))
}

pub(super) async fn list_jobs(s: &PgStore, q: &JobListQuery) -> StoreResult<Vec<JobSummary>> {
    let cols: String = JOB_COLS
        .split(", ")
        .map(|c| format!("j.{c}"))
        .collect::<Vec<_>>()
        .join(", ");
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
    push_filters(&mut qb, "j", "job_labels", "job_id", &q.list);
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
    let rows = qb.build().fetch_all(&s.pool).await.map_err(db_err)?;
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
