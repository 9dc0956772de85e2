//! The job lifecycle, readable in one place:
//!
//! 1. the API queues a job (`store.create_job`) and wakes the scheduler;
//! 2. the scheduler, a task that only waits and claims, takes the oldest queued job when a
//!    slot of `--concurrent-jobs` is free (`store.claim`: `running`, `attempt + 1`, a lease);
//! 3. the run parses the case and calls the engine on the dedicated Rayon pool inside
//!    `catch_unwind`; progress goes to the [`hub`] for SSE; meanwhile the async side renews
//!    the lease every third of it and learns about cancel requests;
//! 4. the outcome is written with `store.finish`, fenced by the attempt: a worker that lost
//!    its lease writes nothing. A succeeded status and its result are one transaction;
//! 5. a lease that expires (crash, `kill -9`) puts the job back in the queue
//!    (the scheduler's maintenance loop, `store.requeue_expired`); after
//!    `--max-lost-leases` losses it fails;
//! 6. on shutdown the scheduler stops claiming, running jobs get a grace period, then are
//!    stopped at the engine's next checkpoint and handed back (`store.release`).

pub mod dicomweb;
pub mod doc;
#[cfg(any(test, feature = "test-support"))]
pub mod failpoint;
pub mod hub;
pub mod wado;
pub mod webhook;

use crate::metrics::Metrics;
use crate::problem::Problem;
use crate::store::{CaseBytes, Claim, Heartbeat, JobRecord, JobStore, Outcome, StoreError};
use boneset_engine::{EngineError, Params};
#[cfg(any(test, feature = "test-support"))]
use failpoint::Failpoint;
use http::StatusCode;
use hub::{Hub, JobChannel, Sink, StopReason};
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{watch, Notify, Semaphore};
use tokio::task::JoinSet;
use tracing::{error, info, warn, Instrument};

/// How long a worker keeps trying to write an outcome while the store fails (a database
/// outage); past it the lease expires and the job runs again elsewhere.
pub const FINISH_PATIENCE: Duration = Duration::from_secs(600);

/// How long a worker retries reading a claimed job's case while the store is busy before it
/// hands the job back (at most a third of the lease, which nothing renews before the run).
pub const LOAD_PATIENCE: Duration = Duration::from_secs(5);

/// A claimed job's case, or why there is none.
enum Loaded {
    /// The case's files and its parameters.
    Ready(CaseBytes, serde_json::Value),
    /// The job cannot run (its case was deleted, or the stored case is unreadable).
    Failed(Problem),
    /// The store did not answer: hand the job back.
    StoreAway,
}

/// Settings of the workers.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Jobs running at once in this process (0: none).
    pub concurrent_jobs: usize,
    /// Nice increment of the engine threads (see [`lower_thread_priority`]).
    pub engine_nice: i32,
    /// Lease of a claim.
    pub lease: Duration,
    /// Leases a job may lose before it fails.
    pub max_lost_leases: i64,
    /// Idle poll interval (work queued by other processes, expired leases).
    pub poll: Duration,
    /// Grace period for running jobs on shutdown.
    pub shutdown_grace: Duration,
    /// Retention of finished jobs and their uploads.
    pub retention: Duration,
    /// Limits for parsing cases (as at upload).
    pub limits: boneset_io::Limits,
    /// Injected fault (tests only).
    #[cfg(any(test, feature = "test-support"))]
    pub failpoint: Failpoint,
    /// Webhook delivery settings.
    pub webhooks: webhook::WebhookConfig,
    /// DICOMweb push settings (the tenants' archives).
    pub dicomweb: dicomweb::DicomwebConfig,
}

/// Everything the workers share with the API.
pub struct Runtime {
    /// The store.
    pub store: Arc<dyn JobStore>,
    /// Live progress of local runs.
    pub hub: Hub,
    /// Metrics registry.
    pub metrics: Arc<Metrics>,
    /// Settings.
    pub cfg: WorkerConfig,
    pool: rayon::ThreadPool,
    wake: Notify,
    webhook_wake: Notify,
    dicom_wake: Notify,
    shutdown: watch::Sender<bool>,
    worker_id: String,
    draining: AtomicBool,
}

/// How the engine side of a run ended.
enum RunEnd {
    Done(String),
    Cancelled,
    Failed(Problem),
}

impl Runtime {
    /// Build the runtime with its Rayon pool of `engine_threads` threads.
    pub fn new(
        store: Arc<dyn JobStore>,
        metrics: Arc<Metrics>,
        cfg: WorkerConfig,
        engine_threads: usize,
    ) -> Result<Arc<Runtime>, String> {
        let nice = cfg.engine_nice;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(engine_threads.max(1))
            .thread_name(|i| format!("boneset-engine-{i}"))
            // Each engine thread lowers its own priority as it starts, so the async runtime's
            // threads (nice 0) win the cores whenever a request is waiting.
            .start_handler(move |_| lower_thread_priority(nice))
            // A panic that escapes catch_unwind (it should not) is logged, not an abort.
            .panic_handler(|_| error!("panic escaped a job on the engine pool"))
            .build()
            .map_err(|e| format!("engine thread pool: {e}"))?;
        Ok(Arc::new(Runtime {
            store,
            hub: Hub::default(),
            metrics,
            cfg,
            pool,
            wake: Notify::new(),
            webhook_wake: Notify::new(),
            dicom_wake: Notify::new(),
            shutdown: watch::channel(false).0,
            worker_id: crate::util::new_id("worker"),
            draining: AtomicBool::new(false),
        }))
    }

    /// A job was queued: let an idle worker claim it now rather than at the next poll.
    pub fn wake(&self) {
        self.wake.notify_one();
    }

    /// A DICOMweb push was queued (again, by a client): let the sender try it now rather
    /// than at its next poll.
    pub fn wake_dicom_sender(&self) {
        self.dicom_wake.notify_one();
    }

    /// Whether shutdown has begun (readiness turns false).
    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// Start the scheduler, the maintenance loop, the webhook sender and the DICOMweb pusher. The returned set
    /// finishes after [`Runtime::shutdown`] once running jobs are finished or handed back.
    pub fn start(self: &Arc<Self>) -> JoinSet<()> {
        let mut set = JoinSet::new();
        set.spawn(self.clone().scheduler());
        set.spawn(self.clone().maintenance());
        set.spawn(webhook::sender(self.clone()));
        set.spawn(dicomweb::sender(self.clone()));
        set
    }

    /// Stop claiming; running jobs get the grace period, then are handed back.
    pub fn shutdown(&self) {
        self.draining.store(true, Ordering::SeqCst);
        let _ = self.shutdown.send(true);
    }

    async fn stopped(&self) {
        let mut rx = self.shutdown.subscribe();
        let _ = rx.wait_for(|s| *s).await;
    }

    async fn scheduler(self: Arc<Self>) {
        let slots = Arc::new(Semaphore::new(self.cfg.concurrent_jobs));
        let mut runs = JoinSet::new();
        if self.cfg.concurrent_jobs > 0 {
            loop {
                let permit = tokio::select! {
                    p = slots.clone().acquire_owned() => p.expect("semaphore is never closed"),
                    _ = self.stopped() => break,
                };
                if self.is_draining() {
                    break;
                }
                match self.store.claim(&self.worker_id, self.cfg.lease).await {
                    Ok(Some(claim)) => {
                        let rt = self.clone();
                        runs.spawn(async move {
                            rt.run(claim).await;
                            drop(permit);
                        });
                    }
                    Ok(None) => {
                        drop(permit);
                        tokio::select! {
                            _ = self.wake.notified() => {}
                            _ = tokio::time::sleep(self.cfg.poll) => {}
                            _ = self.stopped() => break,
                        }
                    }
                    Err(e) => {
                        drop(permit);
                        warn!(error = %e, "claim failed; retrying");
                        tokio::time::sleep(self.cfg.poll).await;
                    }
                }
                while let Some(r) = runs.try_join_next() {
                    if let Err(e) = r {
                        error!(error = %e, "job task failed");
                    }
                }
            }
        }
        self.drain(runs).await;
    }

    async fn drain(&self, mut runs: JoinSet<()>) {
        if runs.is_empty() {
            return;
        }
        info!(
            running = runs.len(),
            grace_s = self.cfg.shutdown_grace.as_secs(),
            "shutdown: letting running jobs finish"
        );
        let all_done = async { while runs.join_next().await.is_some() {} };
        if tokio::time::timeout(self.cfg.shutdown_grace, all_done)
            .await
            .is_ok()
        {
            return;
        }
        for (id, ch) in self.hub.running() {
            info!(job_id = %id, "shutdown: handing the job back");
            ch.stop(StopReason::Shutdown);
        }
        // The engine stops at its next checkpoint; past this the lease expiry re-runs the job.
        let all_done = async { while runs.join_next().await.is_some() {} };
        if tokio::time::timeout(Duration::from_secs(10), all_done)
            .await
            .is_err()
        {
            warn!(
                "shutdown: a job did not stop in time; its lease will expire and it will run again"
            );
        }
    }

    async fn maintenance(self: Arc<Self>) {
        let every = (self.cfg.lease / 2).clamp(Duration::from_millis(200), Duration::from_secs(10));
        let mut last_purge = Instant::now() - Duration::from_secs(3600);
        loop {
            tokio::select! {
                _ = tokio::time::sleep(every) => {}
                _ = self.stopped() => return,
            }
            match self.store.requeue_expired(self.cfg.max_lost_leases).await {
                Ok(expired) => {
                    for e in &expired {
                        warn!(job_id = %e.job_id, now = e.now.as_str(), "lease expired");
                    }
                    if !expired.is_empty() {
                        self.wake();
                        self.webhook_wake.notify_one();
                        self.dicom_wake.notify_one();
                    }
                }
                Err(e) => warn!(error = %e, "requeue of expired leases failed"),
            }
            if last_purge.elapsed() >= Duration::from_secs(60) {
                last_purge = Instant::now();
                let cutoff = crate::util::now_ms() - self.cfg.retention.as_millis() as i64;
                match self.store.purge(cutoff).await {
                    Ok((0, 0)) => {}
                    Ok((jobs, cases)) => info!(
                        jobs,
                        cases, "retention: deleted finished jobs and their uploads"
                    ),
                    Err(e) => warn!(error = %e, "retention purge failed"),
                }
            }
        }
    }

    async fn run(self: Arc<Self>, claim: Claim) {
        let Claim { job, attempt } = claim;
        let span = tracing::info_span!("job", job_id = %job.id, tenant = %job.tenant, attempt);
        async move {
            info!("job started");
            #[cfg(any(test, feature = "test-support"))]
            self.cfg.failpoint.abort_if(Failpoint::AbortAfterClaim);
            let ch = self.hub.open(&job.id);
            let started = Instant::now();
            let end = match self.load(&job, attempt).await {
                Loaded::Ready(bytes, case_params) => {
                    self.execute(&job, attempt, bytes, case_params, &ch).await
                }
                Loaded::Failed(p) => Some(RunEnd::Failed(p)),
                Loaded::StoreAway => {
                    // The database went away between the claim and the read: not the job's
                    // fault. Handed back, it runs again once the store answers.
                    match self.store.release(&job.id, attempt).await {
                        Ok(_) => info!("store unavailable while loading the case; job handed back"),
                        Err(e) => warn!(error = %e, "store unavailable while loading the case; the lease will expire"),
                    }
                    None
                }
            };
            let outcome = match end {
                None => None,
                Some(RunEnd::Done(result)) => Some(("succeeded", Outcome::Succeeded(result))),
                Some(RunEnd::Failed(p)) => Some((
                    "failed",
                    Outcome::Failed(serde_json::to_value(&p).expect("problem serialises")),
                )),
                Some(RunEnd::Cancelled) => match ch.stop_reason() {
                    StopReason::Client => Some(("canceled", Outcome::Canceled)),
                    StopReason::Shutdown => {
                        match self.store.release(&job.id, attempt).await {
                            Ok(true) => info!("job handed back to the queue"),
                            Ok(false) => warn!("job was no longer ours to hand back"),
                            Err(e) => warn!(error = %e, "hand-back failed; the lease will expire"),
                        }
                        None
                    }
                    StopReason::LeaseLost => None,
                    StopReason::None => Some((
                        "failed",
                        Outcome::Failed(
                            serde_json::to_value(Problem::internal()).expect("problem serialises"),
                        ),
                    )),
                },
            };
            let Some((label, outcome)) = outcome else {
                // Handed back or taken over: no terminal event; streams fall back to the store.
                self.hub.remove(&job.id, &ch);
                return;
            };
            self.metrics
                .observe_job(label, started.elapsed().as_secs_f64());
            #[cfg(any(test, feature = "test-support"))]
            self.cfg.failpoint.abort_if(Failpoint::AbortBeforeFinish);
            if self.finish(&job.id, attempt, outcome, label).await {
                ch.finish();
            } else {
                self.hub.remove(&job.id, &ch);
                return;
            }
            self.webhook_wake.notify_one();
            self.dicom_wake.notify_one();
            // Late SSE subscribers still find the log for a while.
            let rt = self.clone();
            let id = job.id.clone();
            tokio::spawn(async move {
                tokio::time::sleep(Duration::from_secs(60)).await;
                rt.hub.remove(&id, &ch);
            });
        }
        .instrument(span)
        .await
    }

    /// Write the outcome, retrying store errors while the database is away (up to
    /// [`FINISH_PATIENCE`], or a few tries once shutting down): a result computed during an
    /// outage is written when the database returns, if the lease is still this attempt's (the
    /// write is fenced by the attempt). True when it was written.
    async fn finish(&self, job_id: &str, attempt: i64, outcome: Outcome, label: &str) -> bool {
        let since = Instant::now();
        for try_no in 0u32.. {
            if try_no > 0 {
                let delay_ms = [200u64, 1000, 2000].get(try_no as usize - 1).copied();
                tokio::time::sleep(Duration::from_millis(delay_ms.unwrap_or(5000))).await;
                if since.elapsed() > FINISH_PATIENCE || (try_no >= 4 && self.is_draining()) {
                    break;
                }
            }
            match self.store.finish(job_id, attempt, outcome.clone()).await {
                Ok(true) => {
                    // The process's peak so far: with concurrent jobs it bounds this job's
                    // share from above (also on /metrics as a gauge).
                    let peak = crate::metrics::memory().map(|m| m.peak / (1024 * 1024));
                    info!(
                        status = label,
                        process_peak_memory_mib = peak,
                        "job finished"
                    );
                    return true;
                }
                Ok(false) => {
                    warn!(
                        "lease lost before the outcome was written; another attempt owns the job"
                    );
                    return false;
                }
                Err(e) => warn!(error = %e, "writing the outcome failed; retrying"),
            }
        }
        error!("could not write the outcome; the lease will expire and the job will run again");
        false
    }

    /// Read the job's case, riding out a short store outage (a few tries over about
    /// [`LOAD_PATIENCE`], well inside the lease, which is not yet heartbeated here).
    async fn load(&self, job: &JobRecord, attempt: i64) -> Loaded {
        let since = Instant::now();
        let patience = LOAD_PATIENCE.min(self.cfg.lease / 3);
        let mut delay = Duration::from_millis(200);
        loop {
            match self.try_load(job).await {
                Ok(Some((bytes, params))) => return Loaded::Ready(bytes, params),
                Ok(None) => {
                    return Loaded::Failed(Problem::new(
                        StatusCode::CONFLICT,
                        "case-gone",
                        "The case is gone",
                        format!("case `{}` was deleted before the job ran", job.case_id),
                    ));
                }
                Err(StoreError::Busy) => {
                    if since.elapsed() + delay > patience || self.is_draining() {
                        return Loaded::StoreAway;
                    }
                    warn!(attempt, "store busy while loading the case; retrying");
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(2));
                }
                Err(e) => return Loaded::Failed(e.into()),
            }
        }
    }

    async fn try_load(
        &self,
        job: &JobRecord,
    ) -> Result<Option<(CaseBytes, serde_json::Value)>, StoreError> {
        let Some(case) = self.store.get_case(&job.tenant, &job.case_id).await? else {
            return Ok(None);
        };
        let bytes = self.store.read_case(&case).await?;
        Ok(Some((bytes, case.parameters)))
    }

    /// Run request-side engine work (an interactive adjustment) on the engine pool from a
    /// blocking thread, so requests share the pool's threads with reconstructions rather than
    /// adding threads of their own; a panic is logged and answered `500`.
    pub fn run_blocking_on_pool<T: Send>(
        &self,
        f: impl FnOnce() -> T + Send,
    ) -> Result<T, Problem> {
        self.pool
            .install(|| std::panic::catch_unwind(AssertUnwindSafe(f)))
            .map_err(|_| {
                error!("the engine panicked on a request");
                Problem::internal()
            })
    }

    /// Run the engine on the pool while renewing the lease; `None` when the lease was lost.
    async fn execute(
        &self,
        job: &JobRecord,
        attempt: i64,
        bytes: CaseBytes,
        case_params: serde_json::Value,
        ch: &Arc<JobChannel>,
    ) -> Option<RunEnd> {
        let (tx, mut rx) = tokio::sync::oneshot::channel();
        let run_ch = ch.clone();
        let case_id = job.case_id.clone();
        let job_params = job.parameters.clone();
        let limits = self.cfg.limits;
        #[cfg(any(test, feature = "test-support"))]
        let fp = self.cfg.failpoint;
        self.pool.spawn(move || {
            let sink = Sink {
                channel: run_ch,
                #[cfg(any(test, feature = "test-support"))]
                pause: fp.progress_pause(),
            };
            let r = std::panic::catch_unwind(AssertUnwindSafe(|| {
                #[cfg(any(test, feature = "test-support"))]
                if !fp.before_engine(&sink.channel.cancel) {
                    return RunEnd::Cancelled;
                }
                engine_run(&bytes, &case_id, &case_params, &job_params, &limits, &sink)
            }));
            let _ = tx.send(r);
        });
        let mut beat = tokio::time::interval(self.cfg.lease / 3);
        beat.tick().await;
        let r = loop {
            tokio::select! {
                r = &mut rx => break r,
                _ = beat.tick() => {
                    let step = ch.last_step();
                    let (p, stage) = step.map(|s| (s.progress, Some(s.stage))).unwrap_or((0.0, None));
                    match self.store.heartbeat(&job.id, attempt, p, stage, self.cfg.lease).await {
                        Ok(Heartbeat::Renewed { cancel_requested: true }) => ch.stop(StopReason::Client),
                        Ok(Heartbeat::Renewed { .. }) => {}
                        Ok(Heartbeat::Lost) => {
                            warn!("lease lost; stopping the run");
                            ch.stop(StopReason::LeaseLost);
                        }
                        Err(e) => warn!(error = %e, "heartbeat failed"),
                    }
                }
            }
        };
        if ch.stop_reason() == StopReason::LeaseLost {
            return None;
        }
        Some(match r {
            Ok(Ok(end)) => end,
            Ok(Err(panic)) => {
                let msg = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_default();
                error!(panic = %msg, "the engine panicked; the job fails");
                RunEnd::Failed(Problem::new(
                    StatusCode::INTERNAL_SERVER_ERROR,
                    "engine-failure",
                    "The reconstruction stopped on an internal error",
                    "the engine failed on this case; the failure has been logged for the developers. Retrying will not help until it is fixed",
                ))
            }
            Err(_) => RunEnd::Failed(Problem::internal()),
        })
    }
}

/// Raise the nice value of the calling thread by `increment` (at most to 19), Linux only.
///
/// On Linux the nice value belongs to each thread (`setpriority(PRIO_PROCESS, tid)` with the
/// thread id), so the engine pool's threads run below the async runtime's without touching
/// the rest of the process. Raising one's own nice value needs no privilege; the change is
/// logged once per thread when it fails. Elsewhere this does nothing.
pub fn lower_thread_priority(increment: i32) {
    if increment <= 0 {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid, getpriority and setpriority only read or set the scheduling
        // attributes of the calling thread; no memory is shared with the kernel.
        let r = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            // getpriority can return -1 legitimately: clear errno to tell it from an error.
            *libc::__errno_location() = 0;
            let now = libc::getpriority(libc::PRIO_PROCESS, tid);
            if now == -1 && *libc::__errno_location() != 0 {
                -1
            } else {
                libc::setpriority(libc::PRIO_PROCESS, tid, (now + increment).min(19))
            }
        };
        if r != 0 {
            warn!(
                error = %std::io::Error::last_os_error(),
                "cannot lower the engine thread's priority; requests may slow down under load"
            );
        }
    }
}

/// Parse the case and reconstruct it: the CPU part of a run, on the engine pool.
fn engine_run(
    bytes: &CaseBytes,
    case_id: &str,
    case_params: &serde_json::Value,
    job_params: &serde_json::Value,
    limits: &boneset_io::Limits,
    sink: &Sink,
) -> RunEnd {
    let (mut case, frame) = match crate::cases::build(bytes, limits) {
        Ok(c) => {
            let frame = c.frame();
            (c.case, frame)
        }
        Err(p) => return RunEnd::Failed(p),
    };
    case.id = case_id.to_string();
    let params = match Params::default()
        .with_overrides(case_params)
        .and_then(|p| p.with_overrides(job_params))
    {
        Ok(p) => p,
        Err(e) => return RunEnd::Failed(Problem::invalid("parameters", e)),
    };
    match boneset_engine::reconstruct(&case, &params, sink, &sink.channel.cancel) {
        Ok(mut r) => {
            // The engine knows meshes only; which frame they are in is the case's to say.
            r.frame = Some(frame);
            RunEnd::Done(serde_json::to_string(&r).expect("the result serialises"))
        }
        Err(EngineError::Cancelled) => RunEnd::Cancelled,
        Err(e) => RunEnd::Failed(engine_problem(&e)),
    }
}

/// The problem document of a reconstruction that could not be done.
pub fn engine_problem(e: &EngineError) -> Problem {
    let p = Problem::new(
        StatusCode::UNPROCESSABLE_ENTITY,
        "reconstruction-failed",
        "The case cannot be reconstructed",
        e.to_string(),
    );
    match e {
        EngineError::BadFragment { fragment, .. } => p
            .with("fragment", fragment.as_str())
            .with("reason", "bad_fragment"),
        EngineError::TooFewFragments(_) => p.with("reason", "too_few_fragments"),
        EngineError::TooManyFragments(_) => p.with("reason", "too_many_fragments"),
        EngineError::NoMatch(_) => p.with("reason", "no_match"),
        // The engine may grow variants; they keep the generic problem.
        _ => p,
    }
}
