//! Progress reporting and cooperative cancellation, the engine's only link to its caller.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Receives progress from a running reconstruction. Called from worker threads.
pub trait ProgressSink: Sync {
    /// Called once, before any work, with the total number of work units.
    fn start(&self, total: u64);
    /// Called after each unit of work with the number of units done so far and the stage.
    fn advance(&self, done: u64, total: u64, stage: Stage);
}

/// The stage a progress step belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Fracture line resampling, orientation and scale space, per fragment.
    ScaleSpace,
    /// Pairwise reductions and merges for one subset of fragments (or one merge order).
    Search,
    /// Final refinement and scoring of the ranked solutions.
    Refine,
}

impl Stage {
    /// Stable lower-case name, as used in progress events.
    pub fn as_str(self) -> &'static str {
        match self {
            Stage::ScaleSpace => "scale_space",
            Stage::Search => "search",
            Stage::Refine => "refine",
        }
    }
}

/// A sink that ignores progress.
pub struct NoProgress;

impl ProgressSink for NoProgress {
    fn start(&self, _total: u64) {}
    fn advance(&self, _done: u64, _total: u64, _stage: Stage) {}
}

/// A cheap, cloneable cancellation flag, checked by the engine at checkpoints.
#[derive(Debug, Clone, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    /// A fresh, not-cancelled token.
    pub fn new() -> Self {
        Self::default()
    }
    /// Ask the engine to stop at its next checkpoint.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::SeqCst);
    }
    /// Whether cancellation was requested.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}
