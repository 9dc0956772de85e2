//! Live progress of the jobs running in this process, for Server-Sent Events.
//!
//! Each running job has a [`JobChannel`]: an append-only log of events numbered from 1 (the
//! SSE `id`), so a client that reconnects with `Last-Event-ID` gets every step it missed, and
//! a subscriber never sees steps collapsed. Jobs running elsewhere (another replica) are
//! followed by polling the store instead.

use crate::util::lock;
use boneset_engine::{CancelToken, ProgressSink, Stage};
use serde::Serialize;
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::Notify;

/// Events kept per job; older ones are dropped (a reconnect that far behind gets the
/// snapshot and what is left).
const MAX_EVENTS: usize = 100_000;

/// One progress step, as sent in a `progress` event.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Step {
    /// Work units done.
    pub done: u64,
    /// Work units in all.
    pub total: u64,
    /// Engine stage.
    pub stage: &'static str,
    /// `done / total`, 0.0-1.0.
    pub progress: f64,
}

/// An event in a job's log.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The engine advanced.
    Progress(Step),
    /// The job reached a terminal status; the store already says so.
    Terminal,
}

/// Why a run's cancel token was set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum StopReason {
    /// Not asked to stop.
    None = 0,
    /// The client canceled the job.
    Client = 1,
    /// The process is shutting down: hand the job back.
    Shutdown = 2,
    /// The lease was lost: another worker owns the job now.
    LeaseLost = 3,
}

#[derive(Debug, Default)]
struct Log {
    first_seq: u64,
    events: VecDeque<Event>,
    last: Option<Step>,
    finished: bool,
}

/// The live state of one job running in this process.
#[derive(Debug)]
pub struct JobChannel {
    log: Mutex<Log>,
    notify: Notify,
    /// The engine's cancel token for this run.
    pub cancel: CancelToken,
    stop: AtomicU8,
}

impl JobChannel {
    fn new() -> Self {
        JobChannel {
            log: Mutex::new(Log {
                first_seq: 1,
                ..Log::default()
            }),
            notify: Notify::new(),
            cancel: CancelToken::new(),
            stop: AtomicU8::new(StopReason::None as u8),
        }
    }

    fn push(&self, e: Event) {
        let mut log = lock(&self.log);
        if log.finished {
            return;
        }
        if let Event::Progress(s) = &e {
            log.last = Some(s.clone());
        }
        if matches!(e, Event::Terminal) {
            log.finished = true;
        }
        log.events.push_back(e);
        if log.events.len() > MAX_EVENTS {
            log.events.pop_front();
            log.first_seq += 1;
        }
        drop(log);
        self.notify.notify_waiters();
    }

    /// Record a progress step (called from the engine's threads).
    pub fn progress(&self, done: u64, total: u64, stage: Stage) {
        let progress = if total == 0 {
            0.0
        } else {
            (done as f64 / total as f64).clamp(0.0, 1.0)
        };
        self.push(Event::Progress(Step {
            done,
            total,
            stage: stage.as_str(),
            progress,
        }));
    }

    /// Mark the job terminal; subscribers end their streams.
    pub fn finish(&self) {
        self.push(Event::Terminal);
    }

    /// The sequence number of the last event (0: none yet).
    pub fn last_seq(&self) -> u64 {
        let log = lock(&self.log);
        log.first_seq + log.events.len() as u64 - 1
    }

    /// The latest step, if any.
    pub fn last_step(&self) -> Option<Step> {
        lock(&self.log).last.clone()
    }

    /// Events after `seq`, with their numbers.
    pub fn events_after(&self, seq: u64) -> Vec<(u64, Event)> {
        let log = lock(&self.log);
        let start = seq.saturating_add(1).max(log.first_seq);
        log.events
            .iter()
            .enumerate()
            .map(|(i, e)| (log.first_seq + i as u64, e))
            .filter(|(s, _)| *s >= start)
            .map(|(s, e)| (s, e.clone()))
            .collect()
    }

    /// Wait until an event after `seq` exists, or `timeout` passes.
    pub async fn wait_after(&self, seq: u64, timeout: Duration) {
        let notified = self.notify.notified();
        tokio::pin!(notified);
        notified.as_mut().enable();
        if self.last_seq() > seq {
            return;
        }
        let _ = tokio::time::timeout(timeout, notified).await;
    }

    /// Ask the run to stop, remembering why (the first reason wins).
    pub fn stop(&self, reason: StopReason) {
        let _ = self.stop.compare_exchange(
            StopReason::None as u8,
            reason as u8,
            Ordering::SeqCst,
            Ordering::SeqCst,
        );
        self.cancel.cancel();
    }

    /// Why the run was asked to stop.
    pub fn stop_reason(&self) -> StopReason {
        match self.stop.load(Ordering::SeqCst) {
            1 => StopReason::Client,
            2 => StopReason::Shutdown,
            3 => StopReason::LeaseLost,
            _ => StopReason::None,
        }
    }
}

/// Adapts a [`JobChannel`] to the engine's [`ProgressSink`].
pub struct Sink {
    /// Where the steps go.
    pub channel: Arc<JobChannel>,
    /// Pause after each step (the `slow_progress` failpoint; tests only).
    #[cfg(any(test, feature = "test-support"))]
    pub pause: Duration,
}

impl ProgressSink for Sink {
    fn start(&self, total: u64) {
        self.channel.progress(0, total, Stage::ScaleSpace);
    }
    fn advance(&self, done: u64, total: u64, stage: Stage) {
        self.channel.progress(done, total, stage);
        #[cfg(any(test, feature = "test-support"))]
        if !self.pause.is_zero() {
            std::thread::sleep(self.pause);
        }
    }
}

/// The channels of the jobs running (or recently finished) in this process.
#[derive(Debug, Default)]
pub struct Hub {
    jobs: Mutex<HashMap<String, Arc<JobChannel>>>,
}

impl Hub {
    /// A fresh channel for a run of `job_id` (a re-run starts a new log).
    pub fn open(&self, job_id: &str) -> Arc<JobChannel> {
        let ch = Arc::new(JobChannel::new());
        lock(&self.jobs).insert(job_id.to_string(), ch.clone());
        ch
    }

    /// The channel of a job, if it runs (or ran recently) here.
    pub fn get(&self, job_id: &str) -> Option<Arc<JobChannel>> {
        lock(&self.jobs).get(job_id).cloned()
    }

    /// Forget a job's channel (some time after it finished, so late subscribers still catch up).
    pub fn remove(&self, job_id: &str, ch: &Arc<JobChannel>) {
        let mut jobs = lock(&self.jobs);
        if jobs.get(job_id).is_some_and(|c| Arc::ptr_eq(c, ch)) {
            jobs.remove(job_id);
        }
    }

    /// Channels of jobs still running.
    pub fn running(&self) -> Vec<(String, Arc<JobChannel>)> {
        lock(&self.jobs)
            .iter()
            .filter(|(_, c)| !lock(&c.log).finished)
            .map(|(k, c)| (k.clone(), c.clone()))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A panic while a job's log or the hub is locked does not end every stream: the log
    /// goes on taking steps and the hub still finds the job.
    #[test]
    fn the_hub_survives_a_panic_while_locked() {
        let hub = Hub::default();
        let ch = hub.open("job_1");
        ch.progress(1, 4, Stage::Search);
        let r = std::panic::catch_unwind(|| {
            let _jobs = hub.jobs.lock().unwrap();
            let _log = ch.log.lock().unwrap();
            panic!("a panic while the hub is locked");
        });
        assert!(r.is_err() && hub.jobs.is_poisoned() && ch.log.is_poisoned());
        ch.progress(2, 4, Stage::Search);
        assert_eq!(ch.last_seq(), 2);
        assert_eq!(ch.last_step().map(|s| s.done), Some(2));
        assert_eq!(hub.running().len(), 1);
        assert!(hub.get("job_1").is_some());
    }

    #[test]
    fn log_keeps_every_step_in_order_and_ends_once() {
        let ch = JobChannel::new();
        assert_eq!(ch.last_seq(), 0);
        for i in 1..=5 {
            ch.progress(i, 5, Stage::Search);
        }
        ch.finish();
        ch.progress(6, 5, Stage::Search);
        let ev = ch.events_after(2);
        assert_eq!(ev.iter().map(|e| e.0).collect::<Vec<_>>(), vec![3, 4, 5, 6]);
        assert_eq!(ev.last().unwrap().1, Event::Terminal);
        assert_eq!(ch.last_step().unwrap().done, 5);
    }

    #[test]
    fn first_stop_reason_wins() {
        let ch = JobChannel::new();
        ch.stop(StopReason::Client);
        ch.stop(StopReason::Shutdown);
        assert_eq!(ch.stop_reason(), StopReason::Client);
        assert!(ch.cancel.is_cancelled());
    }
}
