//! Fault injection at named points, for the failure tests (`BONESET_FAILPOINT`, a hidden
//! setting). Each point is one `if` on a value parsed at start-up.
//!
//! Compiled only for tests: this module, the setting and every call site are behind
//! `cfg(any(test, feature = "test-support"))`. The integration tests get the feature through
//! the crate's dev-dependency on itself; `cargo build` and the container image never have it,
//! so the service binary knows no `--failpoint` and holds none of this code.
//!
//! - `abort_after_claim`: the process dies (as with `kill -9`) right after claiming a job;
//! - `abort_before_finish`: the process dies after the engine returned, before the result
//!   is written;
//! - `panic_in_engine`: the engine's thread panics (the panic must be caught);
//! - `delay_engine=MS`: the run waits MS ms before the engine, honouring cancellation like
//!   an engine checkpoint (for cancel and shutdown tests that need a run to last);
//! - `slow_progress=MS`: the engine pauses MS ms after each progress step (for SSE
//!   reconnection tests that need a run in progress).

use std::time::{Duration, Instant};

/// The configured fault, if any.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Failpoint {
    /// No fault.
    #[default]
    None,
    /// Abort after a claim.
    AbortAfterClaim,
    /// Abort before writing the outcome.
    AbortBeforeFinish,
    /// Panic on the engine's thread.
    PanicInEngine,
    /// Delay the engine by this many ms.
    DelayEngine(u64),
    /// Pause this many ms after each progress step.
    SlowProgress(u64),
}

impl Failpoint {
    /// Parse `NAME` or `NAME=ARG`.
    pub fn parse(s: Option<&str>) -> Result<Failpoint, String> {
        let Some(s) = s.map(str::trim).filter(|s| !s.is_empty()) else {
            return Ok(Failpoint::None);
        };
        let (name, arg) = s.split_once('=').unwrap_or((s, ""));
        Ok(match name {
            "abort_after_claim" => Failpoint::AbortAfterClaim,
            "abort_before_finish" => Failpoint::AbortBeforeFinish,
            "panic_in_engine" => Failpoint::PanicInEngine,
            "slow_progress" => Failpoint::SlowProgress(
                arg.parse()
                    .map_err(|_| format!("failpoint slow_progress needs ms, got `{arg}`"))?,
            ),
            "delay_engine" => Failpoint::DelayEngine(
                arg.parse()
                    .map_err(|_| format!("failpoint delay_engine needs ms, got `{arg}`"))?,
            ),
            _ => return Err(format!("unknown failpoint `{name}`")),
        })
    }

    /// Die like `kill -9` if this is the configured point.
    pub fn abort_if(self, point: Failpoint) {
        if self == point {
            tracing::warn!(failpoint = ?point, "failpoint: aborting the process");
            std::process::abort();
        }
    }

    /// The points on the engine's thread before the case is parsed: `panic_in_engine`
    /// panics; `delay_engine` waits, looking at `cancel` like an engine checkpoint. False
    /// when the run was cancelled meanwhile.
    pub fn before_engine(self, cancel: &boneset_engine::CancelToken) -> bool {
        if self == Failpoint::PanicInEngine {
            panic!("failpoint panic_in_engine");
        }
        if let Failpoint::DelayEngine(ms) = self {
            let until = Instant::now() + Duration::from_millis(ms);
            while Instant::now() < until {
                if cancel.is_cancelled() {
                    return false;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        true
    }

    /// The pause after each progress step: `slow_progress`'s, else zero.
    pub fn progress_pause(self) -> Duration {
        match self {
            Failpoint::SlowProgress(ms) => Duration::from_millis(ms),
            _ => Duration::ZERO,
        }
    }
}
