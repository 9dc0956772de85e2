//! SQL that both backends write the same way: migration 3 (client labels and the listing
//! indexes, the same DDL in SQLite and PostgreSQL) and the filters every listing shares,
//! built with sqlx's `QueryBuilder`, which writes each database's placeholders (`?`, `$1`).

use super::ListQuery;
use sqlx::{Database, Encode, QueryBuilder, Type};

/// Schema migration 3: labels and the listing indexes. Additive only: replicas of the
/// previous release insert rows without labels and get the default.
pub(super) const LISTING_MIGRATION: &str = r#"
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

/// The filters every listing shares, on the rows of `alias` whose labels are in `table`:
/// the tenant, the creation window, the page (strictly after `q.after` in the newest-first
/// order) and every label.
pub(super) fn push_filters<'a, DB>(
    qb: &mut QueryBuilder<'a, DB>,
    alias: &str,
    table: &str,
    owner_col: &str,
    q: &ListQuery,
) where
    DB: Database,
    String: Encode<'a, DB> + Type<DB>,
    i64: Encode<'a, DB> + Type<DB>,
{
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
