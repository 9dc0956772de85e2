//! The rows both backends read, and their mapping into the store's records: one
//! `#[derive(sqlx::FromRow)]` type per kind of row, generic over the database (the columns
//! have the same names and, as Rust sees them, the same types in SQLite and PostgreSQL), and
//! one `TryFrom` into the record that checks what the database cannot (statuses, JSON text).
//! Also the few values both write the same way.

use super::*;

/// The columns of [`JobRow`], in the order every job query selects them.
pub(super) const JOB_COLS: &str = "id, tenant, case_id, status, progress, stage, parameters, attempt, \
     cancel_requested, created_at, started_at, finished_at, error, webhook_url, webhook_secret, labels";

/// [`JOB_COLS`] qualified by a table alias (`j.id, j.tenant, ...`), for joins.
pub(super) fn job_cols(alias: &str) -> String {
    JOB_COLS
        .split(", ")
        .map(|c| format!("{alias}.{c}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Parse a column holding JSON text.
fn json_text(col: &str, text: &str) -> StoreResult<Value> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt(format!("{col}: {e}")))
}

/// Parse a `labels` column (a JSON object of strings).
fn labels_text(text: &str) -> StoreResult<Labels> {
    serde_json::from_value(json_text("labels", text)?)
        .map_err(|e| StoreError::Corrupt(format!("labels: {e}")))
}

/// Parse a `fragments` column (a JSON array of fragment ids).
fn fragments_text(text: &str) -> StoreResult<Vec<String>> {
    serde_json::from_value(json_text("fragments", text)?)
        .map_err(|e| StoreError::Corrupt(format!("fragments: {e}")))
}

/// The JSON text of labels, as stored in the `labels` columns.
pub(super) fn labels_json(labels: &Labels) -> String {
    serde_json::to_string(labels).expect("string maps serialise")
}

/// A row of `jobs` ([`JOB_COLS`]).
#[derive(sqlx::FromRow)]
pub(super) struct JobRow {
    id: String,
    tenant: String,
    case_id: String,
    status: String,
    progress: f64,
    stage: Option<String>,
    parameters: String,
    attempt: i64,
    /// `INTEGER` 0/1 in SQLite, `BOOLEAN` in PostgreSQL: sqlx reads both as `bool`.
    cancel_requested: bool,
    created_at: i64,
    started_at: Option<i64>,
    finished_at: Option<i64>,
    error: Option<String>,
    webhook_url: Option<String>,
    webhook_secret: Option<String>,
    labels: String,
}

impl TryFrom<JobRow> for JobRecord {
    type Error = StoreError;

    fn try_from(r: JobRow) -> StoreResult<JobRecord> {
        Ok(JobRecord {
            status: JobStatus::parse(&r.status)
                .ok_or_else(|| StoreError::Corrupt(format!("status {}", r.status)))?,
            parameters: json_text("parameters", &r.parameters)?,
            error: r
                .error
                .map(|e| serde_json::from_str(&e).map_err(|e| StoreError::Corrupt(e.to_string())))
                .transpose()?,
            webhook: match (r.webhook_url, r.webhook_secret) {
                (Some(url), Some(secret)) => Some(WebhookSpec { url, secret }),
                _ => None,
            },
            labels: labels_text(&r.labels)?,
            id: r.id,
            tenant: r.tenant,
            case_id: r.case_id,
            progress: r.progress,
            stage: r.stage,
            attempt: r.attempt,
            cancel_requested: r.cancel_requested,
            created_at: r.created_at,
            started_at: r.started_at,
            finished_at: r.finished_at,
        })
    }
}

/// A row of `cases`.
#[derive(sqlx::FromRow)]
pub(super) struct CaseRow {
    id: String,
    tenant: String,
    created_at: i64,
    fragments: String,
    parameters: String,
    manifest_sha256: String,
    manifest_size: i64,
    labels: String,
}

/// The columns of [`CaseRow`].
pub(super) const CASE_COLS: &str =
    "id, tenant, created_at, fragments, parameters, manifest_sha256, manifest_size, labels";

/// A row of `case_files` (`name, sha256, size`).
#[derive(sqlx::FromRow)]
pub(super) struct CaseFileRow {
    name: String,
    sha256: String,
    size: i64,
}

impl From<CaseFileRow> for CaseFile {
    fn from(r: CaseFileRow) -> CaseFile {
        CaseFile {
            name: r.name,
            sha256: r.sha256,
            size: r.size as u64,
        }
    }
}

/// A case is its row and its file rows (read in name order).
impl TryFrom<(CaseRow, Vec<CaseFileRow>)> for CaseRecord {
    type Error = StoreError;

    fn try_from((r, files): (CaseRow, Vec<CaseFileRow>)) -> StoreResult<CaseRecord> {
        Ok(CaseRecord {
            fragments: fragments_text(&r.fragments)?,
            parameters: json_text("parameters", &r.parameters)?,
            manifest: CaseFile {
                name: "manifest".into(),
                sha256: r.manifest_sha256,
                size: r.manifest_size as u64,
            },
            files: files.into_iter().map(CaseFile::from).collect(),
            labels: labels_text(&r.labels)?,
            id: r.id,
            tenant: r.tenant,
            created_at: r.created_at,
        })
    }
}

/// A row of a case listing (`id, created_at, fragments, labels`).
#[derive(sqlx::FromRow)]
pub(super) struct CaseSummaryRow {
    id: String,
    created_at: i64,
    fragments: String,
    labels: String,
}

impl TryFrom<CaseSummaryRow> for CaseSummary {
    type Error = StoreError;

    fn try_from(r: CaseSummaryRow) -> StoreResult<CaseSummary> {
        Ok(CaseSummary {
            fragments: fragments_text(&r.fragments)?,
            labels: labels_text(&r.labels)?,
            id: r.id,
            created_at: r.created_at,
        })
    }
}

/// A row of a job listing: the job and its best solution's numbers (`best_rank` is null
/// unless the job succeeded).
#[derive(sqlx::FromRow)]
pub(super) struct JobSummaryRow {
    #[sqlx(flatten)]
    job: JobRow,
    best_rank: Option<i64>,
    /// The JSON text of the number: parsed here, so it is the same `f64` the result document
    /// gives any JSON reader.
    best_frem: Option<String>,
    best_warnings: i64,
}

impl TryFrom<JobSummaryRow> for JobSummary {
    type Error = StoreError;

    fn try_from(r: JobSummaryRow) -> StoreResult<JobSummary> {
        Ok(JobSummary {
            job: r.job.try_into()?,
            best: r.best_rank.map(|rank| BestSolution {
                rank,
                frem: r.best_frem.and_then(|t| t.parse().ok()),
                warnings: r.best_warnings,
            }),
        })
    }
}

/// A due webhook delivery: its id and attempts, and the job it reports on.
#[derive(sqlx::FromRow)]
pub(super) struct DeliveryRow {
    delivery_id: String,
    delivery_attempts: i64,
    #[sqlx(flatten)]
    job: JobRow,
}

impl TryFrom<DeliveryRow> for Delivery {
    type Error = StoreError;

    fn try_from(r: DeliveryRow) -> StoreResult<Delivery> {
        let job = JobRecord::try_from(r.job)?;
        let hook = job
            .webhook
            .clone()
            .ok_or_else(|| StoreError::Corrupt("delivery without webhook".into()))?;
        Ok(Delivery {
            id: r.delivery_id,
            attempts: r.delivery_attempts,
            url: hook.url,
            secret: hook.secret,
            job,
        })
    }
}

/// What a webhook delivery attempt leaves in its row's `state`: delivered, pending again
/// (retried at `retry_at_ms`), or given up.
pub(super) fn delivery_state(delivered: bool, retry_at_ms: Option<i64>) -> &'static str {
    match (delivered, retry_at_ms) {
        (true, _) => "delivered",
        (false, Some(_)) => "pending",
        (false, None) => "gave_up",
    }
}

/// The columns of [`DicomDeliveryRow`], from `dicom_deliveries d`.
pub(super) const DICOM_COLS: &str =
    "d.state AS d_state, d.attempts AS d_attempts, d.stored AS d_stored, \
     d.answer AS d_answer, d.next_at AS d_next_at, d.attempted_at AS d_attempted_at";

/// The columns of [`DicomDeliveryRow`] in the `RETURNING` clause of an `UPDATE` of
/// `dicom_deliveries`: unqualified, since SQLite refuses a table name or alias there.
pub(super) const DICOM_RETURNING: &str =
    "state AS d_state, attempts AS d_attempts, stored AS d_stored, \
     answer AS d_answer, next_at AS d_next_at, attempted_at AS d_attempted_at";

/// A row of `dicom_deliveries` ([`DICOM_COLS`]).
#[derive(sqlx::FromRow)]
pub(super) struct DicomDeliveryRow {
    d_state: String,
    d_attempts: i64,
    d_stored: Option<String>,
    d_answer: Option<String>,
    d_next_at: i64,
    d_attempted_at: Option<i64>,
}

impl TryFrom<DicomDeliveryRow> for DicomDelivery {
    type Error = StoreError;

    fn try_from(r: DicomDeliveryRow) -> StoreResult<DicomDelivery> {
        Ok(DicomDelivery {
            state: DicomDeliveryState::parse(&r.d_state).ok_or_else(|| {
                StoreError::Corrupt(format!("DICOMweb delivery state `{}`", r.d_state))
            })?,
            attempts: r.d_attempts,
            stored: r
                .d_stored
                .map(|s| serde_json::from_str(&s))
                .transpose()
                .map_err(|e| StoreError::Corrupt(format!("stored series: {e}")))?,
            answer: r.d_answer,
            next_at: Some(r.d_next_at),
            attempted_at: r.d_attempted_at,
        })
    }
}

/// A due DICOMweb push: its attempts (`d_attempts`) and the succeeded job.
#[derive(sqlx::FromRow)]
pub(super) struct DueDicomRow {
    d_attempts: i64,
    #[sqlx(flatten)]
    job: JobRow,
}

impl TryFrom<DueDicomRow> for DueDicomDelivery {
    type Error = StoreError;

    fn try_from(r: DueDicomRow) -> StoreResult<DueDicomDelivery> {
        Ok(DueDicomDelivery {
            attempts: r.d_attempts,
            job: r.job.try_into()?,
        })
    }
}

/// What a DICOMweb push attempt writes into its row.
pub(super) struct DicomAttemptRow {
    /// The new state.
    pub state: DicomDeliveryState,
    /// The next attempt, if one is due (else `next_at` is kept).
    pub next_at: Option<i64>,
    /// The archive's answer.
    pub answer: String,
    /// The JSON text of the stored series (when delivered; else `stored` is kept).
    pub stored: Option<String>,
}

impl From<DicomAttempt> for DicomAttemptRow {
    fn from(attempt: DicomAttempt) -> DicomAttemptRow {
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
        DicomAttemptRow {
            state,
            next_at,
            answer,
            stored,
        }
    }
}

impl StoreStats {
    /// The counts as read: jobs per status name (every status present, 0 when none; unknown
    /// names ignored), cases, pending webhook deliveries.
    pub(super) fn from_counts(per_status: Vec<(String, i64)>, cases: i64, pending: i64) -> Self {
        let mut stats = StoreStats::default();
        for s in JobStatus::ALL {
            stats.jobs.insert(s.as_str(), 0);
        }
        for (s, n) in per_status {
            if let Some(st) = JobStatus::parse(&s) {
                stats.jobs.insert(st.as_str(), n as u64);
            }
        }
        stats.cases = cases as u64;
        stats.pending_webhooks = pending as u64;
        stats
    }
}
