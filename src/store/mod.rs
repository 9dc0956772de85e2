//! The `JobStore` contract: cases and their files, jobs whose status and queue state live in
//! one row, leases fenced by an attempt number, results, idempotency keys, tenants (every
//! lookup is filtered by tenant) and webhook deliveries.
//!
//! [`sqlite::SqliteStore`] implements it for one process (SQLite in WAL mode plus
//! content-addressed files), [`postgres::PgStore`] for several replicas (rows and bytea
//! blobs, `FOR UPDATE SKIP LOCKED` claims, LISTEN/NOTIFY wake-ups); both pass the same suite,
//! `contract.rs`. Which state a job goes to is decided by [`crate::lifecycle`], a domain
//! module below both the stores and the job runner; the stores persist it.

pub use crate::lifecycle::JobStatus;
use crate::lifecycle::{Ending, GivenUp, Refused};
use crate::problem::Problem;
use async_trait::async_trait;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::BTreeMap;
use std::time::Duration;

#[macro_use]
mod by_concern;
#[cfg(test)]
pub(crate) mod contract;
pub mod postgres;
mod rows;
mod sql;
pub mod sqlite;

/// Open the store that `--database` names: PostgreSQL for a `postgres://` or `postgresql://`
/// URL (several replicas, nothing on local disk), else the embedded SQLite store in
/// `data_dir`. The error never repeats the URL (it may carry a password). `acquire_timeout`
/// bounds a PostgreSQL request's wait for a connection (then [`StoreError::Busy`]).
pub async fn open(
    database: Option<&str>,
    data_dir: &std::path::Path,
    max_connections: u32,
    acquire_timeout: std::time::Duration,
) -> StoreResult<std::sync::Arc<dyn JobStore>> {
    match database.map(str::trim).filter(|u| !u.is_empty()) {
        Some(url) if postgres::is_postgres_url(url) => Ok(std::sync::Arc::new(
            postgres::PgStore::connect(url, max_connections, acquire_timeout).await?,
        )),
        Some(url) => Err(StoreError::Db(format!(
            "unsupported database URL scheme `{}`: use postgres://... or leave it unset for SQLite in the data directory",
            url.split(':').next().unwrap_or_default()
        ))),
        None => Ok(std::sync::Arc::new(sqlite::SqliteStore::open(data_dir).await?)),
    }
}

/// Why the store failed. Callers map these to `500`/`503`; details are logged, not shown.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database is locked or its pool exhausted; retrying shortly is expected to work.
    #[error("store busy")]
    Busy,
    /// A database error.
    #[error("database: {0}")]
    Db(String),
    /// A blob file could not be read or written.
    #[error("blob storage: {0}")]
    Io(String),
    /// The stored data is not what this version expects.
    #[error("corrupt record: {0}")]
    Corrupt(String),
    /// The disk (or the database's quota) is full: nothing was written, what is stored is
    /// intact, and retrying after space is freed works (`507`).
    #[error("storage full: {0}")]
    Full(String),
}

/// Result of a store operation.
pub type StoreResult<T> = Result<T, StoreError>;

/// One stored file of a case (a mesh), content-addressed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CaseFile {
    /// The part name, i.e. the mesh file name the manifest uses.
    pub name: String,
    /// SHA-256 of the bytes (the blob address).
    pub sha256: String,
    /// Size in bytes.
    pub size: u64,
}

/// A stored case: an uploaded, fully validated manifest and its meshes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaseRecord {
    /// The case id.
    pub id: String,
    /// The owning tenant.
    pub tenant: String,
    /// Upload time, ms since the epoch.
    pub created_at: i64,
    /// Fragment ids in manifest order.
    pub fragments: Vec<String>,
    /// The manifest's `parameters` object (`{}` when absent).
    pub parameters: Value,
    /// The manifest blob.
    pub manifest: CaseFile,
    /// The mesh blobs.
    pub files: Vec<CaseFile>,
    /// The client's labels, set at upload.
    #[serde(default)]
    pub labels: Labels,
}

/// Client labels of a case or a job: key to value, as given at creation (validated by the
/// API: bounded in number and size). Stored with the row and, for filtering, one row per
/// label.
pub type Labels = BTreeMap<String, String>;

/// The bytes of a case, as uploaded.
#[derive(Debug, Clone, PartialEq)]
pub struct CaseBytes {
    /// The manifest (`case.json`).
    pub manifest: Vec<u8>,
    /// Mesh bytes by part name.
    pub files: BTreeMap<String, Vec<u8>>,
}

/// A completion webhook of a job. The secret is stored so deliveries can be signed, and is
/// never returned by the API.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WebhookSpec {
    /// Where to POST the completion notice.
    pub url: String,
    /// The HMAC-SHA256 key.
    pub secret: String,
}

/// A stored job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    /// The job id.
    pub id: String,
    /// The owning tenant.
    pub tenant: String,
    /// The case it reconstructs.
    pub case_id: String,
    /// Where the job is in its lifecycle.
    pub status: JobStatus,
    /// 0.0-1.0, as last reported by the worker's heartbeat.
    pub progress: f64,
    /// The engine stage of the last progress report.
    pub stage: Option<String>,
    /// The job's parameter overrides, as given.
    pub parameters: Value,
    /// Claims so far; the current lease's fencing token.
    pub attempt: i64,
    /// Whether the client asked a running job to stop.
    pub cancel_requested: bool,
    /// ms since the epoch.
    pub created_at: i64,
    /// First claim, ms since the epoch.
    pub started_at: Option<i64>,
    /// Terminal time, ms since the epoch.
    pub finished_at: Option<i64>,
    /// The problem document of a failed job.
    pub error: Option<Value>,
    /// The completion webhook, if any.
    pub webhook: Option<WebhookSpec>,
    /// The client's labels, set at creation.
    #[serde(default)]
    pub labels: Labels,
}

/// What a client asks for when creating a job.
#[derive(Debug, Clone, PartialEq)]
pub struct NewJob {
    /// Job id (chosen by the caller so logs can carry it before the insert).
    pub id: String,
    /// The owning tenant.
    pub tenant: String,
    /// The case to reconstruct (must belong to `tenant`).
    pub case_id: String,
    /// Parameter overrides (already validated).
    pub parameters: Value,
    /// Optional completion webhook.
    pub webhook: Option<WebhookSpec>,
    /// `Idempotency-Key` and the SHA-256 of the request it came with.
    pub idempotency: Option<(String, String)>,
    /// The client's labels (already validated).
    pub labels: Labels,
}

/// Bounds checked atomically with the insert.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QueueLimits {
    /// Queued jobs across all tenants.
    pub max_queued: u64,
    /// Queued jobs of one tenant.
    pub max_queued_per_tenant: u64,
}

/// The outcome of [`JobStore::create_job`].
#[derive(Debug, Clone, PartialEq)]
pub enum CreateJob {
    /// A new job was queued.
    Created(JobRecord),
    /// The idempotency key was seen with the same request: the original job.
    Replayed(JobRecord),
    /// The idempotency key was seen with a different request.
    KeyReused,
    /// No such case for this tenant.
    CaseNotFound,
    /// The global queue is full.
    QueueFull,
    /// The tenant's share of the queue is full.
    TenantQueueFull,
}

/// A job claimed by a worker: the job and the fencing token of the lease.
#[derive(Debug, Clone, PartialEq)]
pub struct Claim {
    /// The job as claimed (status `running`).
    pub job: JobRecord,
    /// The attempt number; every later write for this run must present it.
    pub attempt: i64,
}

/// What a heartbeat learnt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Heartbeat {
    /// The lease was renewed; `cancel_requested` tells whether the client asked to stop.
    Renewed {
        /// The client asked the job to stop.
        cancel_requested: bool,
    },
    /// The lease is no longer ours (expired and re-claimed, or the job was finished/deleted).
    Lost,
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// The result document (JSON text), written in the same transaction as the status.
    Succeeded(String),
    /// The problem document.
    Failed(Value),
    /// Stopped on the client's request.
    Canceled,
}

/// The outcome of [`JobStore::request_cancel`].
#[derive(Debug, Clone, PartialEq)]
pub enum CancelOutcome {
    /// No such job for this tenant.
    NotFound,
    /// The job was queued and is now canceled.
    Canceled(JobRecord),
    /// The job is running; the worker has been asked to stop.
    Requested(JobRecord),
    /// The job had already finished; nothing changed.
    AlreadyFinished(JobRecord),
}

/// The outcome of a delete.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Deleted {
    /// Deleted, with everything that belonged to it.
    Yes,
    /// No such resource for this tenant.
    NotFound,
    /// Still in use (a case with unfinished jobs, a job not finished).
    InUse,
}

/// A stored result document.
#[derive(Debug, Clone, PartialEq)]
pub struct ResultRecord {
    /// The JSON text, served byte for byte.
    pub body: String,
    /// SHA-256 of `body` (the strong ETag).
    pub sha256: String,
}

/// A pending webhook delivery.
#[derive(Debug, Clone, PartialEq)]
pub struct Delivery {
    /// Delivery id (sent as `Boneset-Delivery`, stable across retries).
    pub id: String,
    /// The finished job it reports on (immutable, so every retry sends the same body).
    pub job: JobRecord,
    /// Target URL.
    pub url: String,
    /// HMAC key.
    pub secret: String,
    /// Attempts made so far.
    pub attempts: i64,
}

/// Where the DICOMweb push of a job stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DicomDeliveryState {
    /// Not stored yet: the job has not succeeded, or attempts failed and more will follow.
    Pending,
    /// Stored in the archive.
    Delivered,
    /// Given up (the archive refused, or every attempt failed).
    Failed,
}

impl DicomDeliveryState {
    /// The stable lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            DicomDeliveryState::Pending => "pending",
            DicomDeliveryState::Delivered => "delivered",
            DicomDeliveryState::Failed => "failed",
        }
    }

    /// Parse the stable name.
    pub fn parse(s: &str) -> Option<Self> {
        [Self::Pending, Self::Delivered, Self::Failed]
            .into_iter()
            .find(|v| v.as_str() == s)
    }
}

/// The DICOMweb push of a job's best solution into its tenant's archive.
#[derive(Debug, Clone, PartialEq)]
pub struct DicomDelivery {
    /// Where it stands.
    pub state: DicomDeliveryState,
    /// Attempts made so far.
    pub attempts: i64,
    /// What the archive stored (when delivered).
    pub stored: Option<StoredSeries>,
    /// The archive's last answer (status and the start of its body) or why it was not reached.
    pub answer: Option<String>,
    /// Next attempt, ms since the epoch (pending after a failed attempt).
    pub next_at: Option<i64>,
    /// Last attempt, ms since the epoch.
    pub attempted_at: Option<i64>,
}

/// The series an archive stored.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StoredSeries {
    /// Study Instance UID.
    pub study_instance_uid: String,
    /// Series Instance UID.
    pub series_instance_uid: String,
    /// SOP Instance UIDs, one per fragment.
    pub sop_instance_uids: Vec<String>,
}

/// A push that is due: the succeeded job and the attempts so far.
#[derive(Debug, Clone, PartialEq)]
pub struct DueDicomDelivery {
    /// The job (succeeded).
    pub job: JobRecord,
    /// Attempts made so far.
    pub attempts: i64,
}

/// The outcome of one push attempt.
#[derive(Debug, Clone, PartialEq)]
pub enum DicomAttempt {
    /// Stored: the SOP Instance UIDs and the archive's answer.
    Delivered {
        /// What was stored.
        stored: StoredSeries,
        /// The archive's answer.
        answer: String,
    },
    /// Failed; try again at `at_ms`.
    Retry {
        /// Next attempt, ms since the epoch.
        at_ms: i64,
        /// What went wrong.
        answer: String,
    },
    /// Given up.
    Failed {
        /// The archive's answer or why it was not reached.
        answer: String,
    },
}

impl Outcome {
    /// The lifecycle's name for this ending.
    pub fn ending(&self) -> Ending {
        match self {
            Outcome::Succeeded(_) => Ending::Succeeded,
            Outcome::Failed(_) => Ending::Failed,
            Outcome::Canceled => Ending::Canceled,
        }
    }
}

/// An event the lifecycle refuses where the store's own guard (the status it selected or
/// fenced on) said it applies: the store and the lifecycle disagree, a bug.
fn refused(r: Refused) -> StoreError {
    StoreError::Corrupt(format!("the job lifecycle refused a transition: {r:?}"))
}

/// Why the lifecycle gave a job up, as the problem document text stored in its `error`.
fn given_up_text(g: GivenUp) -> StoreResult<String> {
    serde_json::to_string(&Problem::from(g)).map_err(|e| StoreError::Corrupt(e.to_string()))
}

/// A position in a listing: the last item of the page before. Listings are newest first by
/// `(created_at, id)`, a total order, so the next page starts strictly after this pair and a
/// row inserted meanwhile (newer than every listed one) never shifts the pages.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PageAfter {
    /// The item's creation time, ms since the epoch.
    pub created_at: i64,
    /// The item's id.
    pub id: String,
}

/// What every listing filters on.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ListQuery {
    /// Only this tenant's items.
    pub tenant: String,
    /// Every one of these labels (key, value) must be set on the item.
    pub labels: Vec<(String, String)>,
    /// Created at or after this time, ms since the epoch.
    pub created_after: Option<i64>,
    /// Created before this time, ms since the epoch.
    pub created_before: Option<i64>,
    /// Start after this item (the next page); `None` for the first page.
    pub after: Option<PageAfter>,
    /// At most this many items.
    pub limit: u32,
}

/// What a listing of jobs filters on besides [`ListQuery`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JobListQuery {
    /// The common filters.
    pub list: ListQuery,
    /// Only jobs in one of these statuses (empty: any).
    pub statuses: Vec<JobStatus>,
    /// Only jobs of this case.
    pub case_id: Option<String>,
}

/// A case as a list view shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct CaseSummary {
    /// The case id.
    pub id: String,
    /// Upload time, ms since the epoch.
    pub created_at: i64,
    /// Fragment ids in manifest order.
    pub fragments: Vec<String>,
    /// The client's labels.
    pub labels: Labels,
}

/// The best (first-ranked) solution of a succeeded job, read from its result document.
#[derive(Debug, Clone, PartialEq)]
pub struct BestSolution {
    /// Its rank (1).
    pub rank: i64,
    /// Its frem, mm (`None` if the document has none).
    pub frem: Option<f64>,
    /// Warnings on it plus those on the result as a whole.
    pub warnings: i64,
}

/// A job as a list view shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct JobSummary {
    /// The job.
    pub job: JobRecord,
    /// The best solution, when the job succeeded.
    pub best: Option<BestSolution>,
}

/// Counts for metrics and readiness.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StoreStats {
    /// Jobs per status.
    pub jobs: BTreeMap<&'static str, u64>,
    /// Stored cases.
    pub cases: u64,
    /// Webhook deliveries not yet delivered nor given up.
    pub pending_webhooks: u64,
}

/// What [`JobStore::requeue_expired`] did to one job.
#[derive(Debug, Clone, PartialEq)]
pub struct Expired {
    /// The job.
    pub job_id: String,
    /// `queued` again, or `failed` when it lost too many leases.
    pub now: JobStatus,
}

/// The persistence contract of the service. Every method is one short transaction; every
/// read a client can trigger is filtered by tenant. Implementations must pass the contract
/// suite (`contract.rs`, one test per check).
#[async_trait]
pub trait JobStore: Send + Sync + 'static {
    /// Cheap round trip for readiness.
    async fn ping(&self) -> StoreResult<()>;

    /// Store a validated case: blobs first, then the rows in one transaction. On error nothing
    /// is left behind.
    async fn put_case(&self, case: CaseRecord, bytes: CaseBytes) -> StoreResult<()>;
    /// A tenant's case.
    async fn get_case(&self, tenant: &str, id: &str) -> StoreResult<Option<CaseRecord>>;
    /// The bytes of a case (for the worker and the glTF export).
    async fn read_case(&self, case: &CaseRecord) -> StoreResult<CaseBytes>;
    /// Delete a case and its blobs; refused while it has unfinished jobs. Its finished jobs
    /// and their results go with it.
    async fn delete_case(&self, tenant: &str, id: &str) -> StoreResult<Deleted>;

    /// Queue a job, honouring the idempotency key and the queue bounds in one transaction.
    async fn create_job(&self, job: NewJob, limits: QueueLimits) -> StoreResult<CreateJob>;
    /// A tenant's job.
    async fn get_job(&self, tenant: &str, id: &str) -> StoreResult<Option<JobRecord>>;
    /// Delete a finished job with its result; refused while queued or running.
    async fn delete_job(&self, tenant: &str, id: &str) -> StoreResult<Deleted>;
    /// The result of a tenant's succeeded job.
    async fn get_result(&self, tenant: &str, id: &str) -> StoreResult<Option<ResultRecord>>;
    /// Replace the result document of a tenant's succeeded job (a saved adjustment appends a
    /// solution to it), only if it is still the one with `expected_sha256`: false when it
    /// changed meanwhile (read it again and retry) or the job is gone.
    async fn replace_result(
        &self,
        tenant: &str,
        id: &str,
        expected_sha256: &str,
        body: String,
    ) -> StoreResult<bool>;

    /// Claim the oldest queued job: status `running`, `attempt + 1`, a lease until now + `lease`.
    async fn claim(&self, worker: &str, lease: Duration) -> StoreResult<Option<Claim>>;
    /// Renew the lease and record progress, if `attempt` still holds it.
    async fn heartbeat(
        &self,
        job_id: &str,
        attempt: i64,
        progress: f64,
        stage: Option<&str>,
        lease: Duration,
    ) -> StoreResult<Heartbeat>;
    /// Finish a run, if `attempt` still holds the lease. The status, the result (or error)
    /// and the webhook delivery are written in one transaction. Returns false when fenced out.
    async fn finish(&self, job_id: &str, attempt: i64, outcome: Outcome) -> StoreResult<bool>;
    /// Hand a running job back to the queue (graceful shutdown), if `attempt` holds the lease.
    async fn release(&self, job_id: &str, attempt: i64) -> StoreResult<bool>;
    /// Cancel a queued job at once, or ask the worker of a running one to stop.
    async fn request_cancel(&self, tenant: &str, id: &str) -> StoreResult<CancelOutcome>;
    /// Re-queue running jobs whose lease expired; a job that lost `max_lost` leases fails.
    async fn requeue_expired(&self, max_lost: i64) -> StoreResult<Vec<Expired>>;

    /// Delete finished jobs (and their results) finished before `cutoff_ms`, and cases created
    /// before it that have no job left. Returns (jobs, cases) deleted.
    async fn purge(&self, cutoff_ms: i64) -> StoreResult<(u64, u64)>;
    /// Counts per status, cases, pending webhooks.
    async fn stats(&self) -> StoreResult<StoreStats>;

    /// Webhook deliveries due now, oldest first.
    async fn due_deliveries(&self, limit: i64) -> StoreResult<Vec<Delivery>>;
    /// Record a delivery attempt: delivered, or retry at `retry_at_ms`, or give up (`None`).
    async fn delivery_attempted(
        &self,
        id: &str,
        delivered: bool,
        retry_at_ms: Option<i64>,
    ) -> StoreResult<()>;

    /// Make the DICOMweb push of a job (pending; due once the job succeeds). Idempotent: a
    /// second call for the same job changes nothing.
    async fn add_dicom_delivery(&self, job_id: &str) -> StoreResult<()>;
    /// The DICOMweb push of a tenant's job, if it has one.
    async fn get_dicom_delivery(
        &self,
        tenant: &str,
        job_id: &str,
    ) -> StoreResult<Option<DicomDelivery>>;
    /// Pushes of succeeded jobs due now, oldest first; each returned one is hidden from other
    /// readers for `claim` (or until [`JobStore::dicom_delivery_attempted`] records it).
    async fn due_dicom_deliveries(
        &self,
        limit: i64,
        claim: Duration,
    ) -> StoreResult<Vec<DueDicomDelivery>>;
    /// Record a push attempt.
    async fn dicom_delivery_attempted(
        &self,
        job_id: &str,
        attempt: DicomAttempt,
    ) -> StoreResult<()>;
    /// Send a given-up push again: the `failed` push of a tenant's succeeded job goes back to
    /// `pending` with no attempts, due now (the archive's last answer and the time of the last
    /// attempt are kept until the next attempt replaces them). One guarded `UPDATE ... WHERE
    /// state = 'failed'`, so of concurrent calls (on any replica) exactly one resets it and
    /// the others find it pending. The push as reset, or `None` when there was no failed push
    /// of a succeeded job of this tenant to reset (nothing changed).
    async fn requeue_dicom_delivery(
        &self,
        tenant: &str,
        job_id: &str,
    ) -> StoreResult<Option<DicomDelivery>>;

    /// A tenant's cases, newest first (by `(created_at, id)`), filtered as `q` says.
    async fn list_cases(&self, q: &ListQuery) -> StoreResult<Vec<CaseSummary>>;
    /// A tenant's jobs, newest first (by `(created_at, id)`), filtered as `q` says, each with
    /// the best solution of its result when it succeeded.
    async fn list_jobs(&self, q: &JobListQuery) -> StoreResult<Vec<JobSummary>>;

    /// Resolves when another process may have queued work (PostgreSQL: `LISTEN`/`NOTIFY`),
    /// so idle workers claim at once rather than at their next poll. The default never
    /// resolves: one process wakes its own workers, and the poll covers the rest.
    async fn work_available(&self) {
        std::future::pending::<()>().await
    }

    /// Close the store at a clean shutdown (SQLite: the last connection checkpoints the WAL
    /// into the database file). Nothing may use the store afterwards.
    async fn close(&self) {}
}
