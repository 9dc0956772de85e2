//! SQL that both backends write the same way: migration 3 (client labels and the listing
//! indexes, the same DDL in SQLite and PostgreSQL), the filters every listing shares, and a
//! lifecycle transition as the assignments of an `UPDATE jobs` ([`push_transition`]),
//! built with sqlx's `QueryBuilder`, which writes each database's placeholders (`?`, `$1`).

use super::{JobStatus, ListQuery, StoreError, StoreResult};
use crate::lifecycle::{JobState, Lease, Progress, Transition};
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

/// How a store writes "now", a store timestamp (ms since the epoch).
#[derive(Debug, Clone, Copy)]
pub(super) enum Now {
    /// A bound value: the process's clock (SQLite: one process).
    Bound(i64),
    /// A SQL expression: the database server's clock (PostgreSQL: one clock for every
    /// replica).
    Sql(&'static str),
}

impl Now {
    fn push<'a, DB>(self, qb: &mut QueryBuilder<'a, DB>)
    where
        DB: Database,
        i64: Encode<'a, DB> + Type<DB>,
    {
        match self {
            Now::Bound(ms) => {
                qb.push_bind(ms);
            }
            Now::Sql(expr) => {
                qb.push(expr);
            }
        }
    }
}

/// What a transition may need written that the lifecycle does not hold: the store's clock,
/// the claiming worker, the lease's length, the reported progress; and the dialect's name for
/// the larger of two values.
#[derive(Debug, Clone, Copy)]
pub(super) struct Values<'v> {
    /// Now.
    pub now: Now,
    /// `MAX` (SQLite's scalar form) or `GREATEST` (PostgreSQL).
    pub greatest: &'static str,
    /// The worker taking the lease ([`Lease::Take`]).
    pub worker: Option<&'v str>,
    /// The lease's length, ms ([`Lease::Take`], [`Lease::Renew`]).
    pub lease_ms: Option<i64>,
    /// The progress the worker reports, 0.0-1.0 ([`Progress::Raise`]).
    pub progress: Option<f64>,
}

/// The assignments of `UPDATE jobs SET ...` that write `t`, the lifecycle's decision for a
/// job in `state`: the one place where a transition becomes SQL, for both backends. Writes
/// the status; the cancel request and the lost leases where they change; the lease
/// (`Take`: the next attempt, the worker, the lease's end, `started_at` at the first claim;
/// `Renew`: the lease's end; `Clear`: no holder); the progress; `finished_at` when the job
/// finishes; the given-up problem as its error. The caller adds its own columns (a
/// heartbeat's stage, a finished run's error) and the guard ([`push_guard`]).
pub(super) fn push_transition<'a, DB>(
    qb: &mut QueryBuilder<'a, DB>,
    state: JobState,
    t: &Transition,
    v: Values<'_>,
) -> StoreResult<()>
where
    DB: Database,
    String: Encode<'a, DB> + Type<DB>,
    i64: Encode<'a, DB> + Type<DB>,
    f64: Encode<'a, DB> + Type<DB>,
    bool: Encode<'a, DB> + Type<DB>,
{
    let missing = |what: &str| {
        StoreError::Corrupt(format!(
            "the store did not give the {what} a {:?} transition needs",
            t.lease
        ))
    };
    qb.push("status = ")
        .push_bind(t.status.as_str().to_string());
    if t.cancel_requested != state.cancel_requested {
        qb.push(", cancel_requested = ")
            .push_bind(t.cancel_requested);
    }
    if t.lost_leases != state.lost_leases {
        qb.push(", lost_leases = ").push_bind(t.lost_leases);
    }
    let lease_until = |qb: &mut QueryBuilder<'a, DB>| -> StoreResult<()> {
        let ms = v.lease_ms.ok_or_else(|| missing("lease length"))?;
        qb.push(", lease_until = ");
        v.now.push(qb);
        qb.push(" + ").push_bind(ms);
        Ok(())
    };
    match t.lease {
        Lease::Keep => {}
        Lease::Take => {
            let worker = v.worker.ok_or_else(|| missing("worker"))?;
            qb.push(", attempt = attempt + 1, lease_owner = ")
                .push_bind(worker.to_string());
            lease_until(qb)?;
            qb.push(", started_at = COALESCE(started_at, ");
            v.now.push(qb);
            qb.push(")");
        }
        Lease::Renew => lease_until(qb)?,
        Lease::Clear => {
            qb.push(", lease_owner = NULL, lease_until = NULL");
        }
    }
    match t.progress {
        Progress::Keep => {}
        Progress::Raise => {
            let p = v.progress.ok_or_else(|| missing("progress"))?;
            qb.push(format!(", progress = {}(progress, ", v.greatest))
                .push_bind(p.clamp(0.0, 1.0))
                .push(")");
        }
        Progress::Complete => {
            qb.push(", progress = 1.0");
        }
    }
    if t.finishes() {
        qb.push(", finished_at = ");
        v.now.push(qb);
    }
    if let Some(g) = t.error {
        qb.push(", error = ").push_bind(super::given_up_text(g)?);
    }
    Ok(())
}

/// The guard of a transition's `UPDATE`: ` AND status = <the status it was decided on>`, so
/// that a job that moved meanwhile (a cancel, an expired lease) is not written.
pub(super) fn push_guard<'a, DB>(qb: &mut QueryBuilder<'a, DB>, state: JobState)
where
    DB: Database,
    String: Encode<'a, DB> + Type<DB>,
{
    qb.push(" AND status = ")
        .push_bind(state.status.as_str().to_string());
}

/// The statuses `terminal` picks (the finished ones, or those still to run) as a SQL list,
/// `'succeeded', 'failed', 'canceled'`: retention and case deletion in both backends ask the
/// lifecycle ([`JobStatus::is_terminal`]) rather than spelling the set out.
pub(super) fn statuses(terminal: bool) -> String {
    JobStatus::ALL
        .into_iter()
        .filter(|s| s.is_terminal() == terminal)
        .map(|s| format!("'{}'", s.as_str()))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lifecycle::{next, Ending, Event};

    fn sql(state: JobState, event: Event, v: Values<'_>) -> String {
        let t = next(state, event).unwrap();
        let mut qb = QueryBuilder::<sqlx::Postgres>::new("");
        push_transition(&mut qb, state, &t, v).unwrap();
        push_guard(&mut qb, state);
        qb.into_sql()
    }

    const PG: Values<'static> = Values {
        now: Now::Sql("boneset_now_ms()"),
        greatest: "GREATEST",
        worker: None,
        lease_ms: None,
        progress: None,
    };

    /// Each kind of transition as the SQL a store runs; what does not change is not written.
    #[test]
    fn transitions_as_sql() {
        let claim = Values {
            worker: Some("w1"),
            lease_ms: Some(30_000),
            ..PG
        };
        assert_eq!(
            sql(JobState::QUEUED, Event::Claim, claim),
            "status = $1, attempt = attempt + 1, lease_owner = $2, lease_until = \
             boneset_now_ms() + $3, started_at = COALESCE(started_at, boneset_now_ms()) \
             AND status = $4"
        );
        let beat = Values {
            lease_ms: Some(30_000),
            progress: Some(0.5),
            ..PG
        };
        assert_eq!(
            sql(JobState::RUNNING, Event::Heartbeat, beat),
            "status = $1, lease_until = boneset_now_ms() + $2, progress = GREATEST(progress, $3) \
             AND status = $4"
        );
        assert_eq!(
            sql(JobState::RUNNING, Event::Finish(Ending::Succeeded), PG),
            "status = $1, lease_owner = NULL, lease_until = NULL, progress = 1.0, \
             finished_at = boneset_now_ms() AND status = $2"
        );
        assert_eq!(
            sql(JobState::RUNNING, Event::Finish(Ending::Failed), PG),
            "status = $1, lease_owner = NULL, lease_until = NULL, finished_at = boneset_now_ms() \
             AND status = $2"
        );
        let lost = JobState {
            lost_leases: 2,
            ..JobState::RUNNING
        };
        assert_eq!(
            sql(lost, Event::LeaseExpired { max_lost: 3 }, PG),
            "status = $1, lost_leases = $2, lease_owner = NULL, lease_until = NULL, \
             finished_at = boneset_now_ms(), error = $3 AND status = $4"
        );
        assert_eq!(
            sql(JobState::RUNNING, Event::Cancel, PG),
            "status = $1, cancel_requested = $2 AND status = $3"
        );
        let sqlite = Values {
            now: Now::Bound(7),
            greatest: "MAX",
            ..PG
        };
        let mut qb = QueryBuilder::<sqlx::Sqlite>::new("");
        let t = next(JobState::QUEUED, Event::Cancel).unwrap();
        push_transition(&mut qb, JobState::QUEUED, &t, sqlite).unwrap();
        assert_eq!(qb.into_sql(), "status = ?, finished_at = ?");
    }

    /// A transition that needs a value the store did not give is an error, not a write.
    #[test]
    fn a_missing_value_is_an_error() {
        let t = next(JobState::QUEUED, Event::Claim).unwrap();
        let mut qb = QueryBuilder::<sqlx::Postgres>::new("");
        assert!(push_transition(&mut qb, JobState::QUEUED, &t, PG).is_err());
    }

    #[test]
    fn the_status_sets_are_the_lifecycles() {
        assert_eq!(statuses(true), "'succeeded', 'failed', 'canceled'");
        assert_eq!(statuses(false), "'queued', 'running'");
    }
}
