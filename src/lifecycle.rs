//! The job lifecycle, decided in one place: from what the store knows of a job (its status,
//! whether the client asked it to stop, the leases it lost) and what happened (a claim, a
//! heartbeat, the end of a run, a hand-back, a cancel request, an expired lease), the next
//! state and everything that goes with it: status, cancel request, lost leases, the lease
//! (taken, renewed, cleared), the progress (raised by a heartbeat, complete on success) and
//! why a job was given up. Pure: the stores persist what [`next`] decides (fenced by the
//! attempt number, in one transaction), all of it and through one function for both backends
//! (`store::sql::push_transition`), and decide nothing themselves. Which statuses are
//! finished ([`JobStatus::is_terminal`]) is said here too; retention and case deletion ask.
//!
//! A domain module below the stores ([`crate::store`] persists its decisions) and the job
//! runner ([`crate::jobs`], which sees them through the store), depending on nothing of the
//! service: it has its own [`JobStatus`] (re-exported as `store::JobStatus`) and says why it
//! gave a job up as a [`GivenUp`], which the store writes as the job's problem document.
//! No SQL, no HTTP.
//!
//! ```text
//! queued --claim--> running --finish--> succeeded | failed | canceled
//!   |                 |  \--hand back--> queued (canceled if a cancel was requested)
//!   |                 \--lease expired--> queued, canceled (cancel requested) or
//!   |                                     failed (the max_lost-th lost lease)
//!   \--cancel--> canceled        running --cancel--> running, cancel requested
//! ```

use serde::{Deserialize, Serialize};

/// The lifecycle of a job: `queued -> running -> succeeded | failed | canceled`, and
/// `running -> queued` when a lease expires or a worker hands the job back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    /// Waiting for a worker.
    Queued,
    /// Claimed by a worker holding a lease.
    Running,
    /// Finished with a result.
    Succeeded,
    /// Finished with an error (a problem document).
    Failed,
    /// Canceled by the client.
    Canceled,
}

impl JobStatus {
    /// All statuses, in lifecycle order.
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Succeeded,
        JobStatus::Failed,
        JobStatus::Canceled,
    ];

    /// The stable lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Canceled => "canceled",
        }
    }

    /// Parse the stable name.
    pub fn parse(s: &str) -> Option<JobStatus> {
        JobStatus::ALL.into_iter().find(|st| st.as_str() == s)
    }

    /// Whether the job will not change any more.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Canceled
        )
    }
}

/// What the lifecycle needs to know of a stored job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JobState {
    /// Where the job is.
    pub status: JobStatus,
    /// The client asked the running job to stop.
    pub cancel_requested: bool,
    /// Leases lost so far (crashes, kills).
    pub lost_leases: i64,
}

impl JobState {
    /// A queued job: what the claim of the oldest queued job knows of it (the claim changes
    /// nothing else, and a queued job has no pending cancel request).
    pub const QUEUED: JobState = JobState {
        status: JobStatus::Queued,
        cancel_requested: false,
        lost_leases: 0,
    };
    /// A running job, for the events of its lease holder whose outcome depends on nothing
    /// else (a heartbeat, the end of the run).
    pub const RUNNING: JobState = JobState {
        status: JobStatus::Running,
        cancel_requested: false,
        lost_leases: 0,
    };
}

/// How the worker says a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// With a result.
    Succeeded,
    /// With a problem document.
    Failed,
    /// Stopped on the client's request.
    Canceled,
}

/// What happens to a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// A worker claims it.
    Claim,
    /// The lease holder renews its lease (and reports progress).
    Heartbeat,
    /// The lease holder ends the run.
    Finish(Ending),
    /// The lease holder gives the job back (it is shutting down).
    HandBack,
    /// The client asks to cancel.
    Cancel,
    /// Its lease expired without a heartbeat; a job fails at its `max_lost`-th lost lease.
    LeaseExpired {
        /// `--max-lost-leases`.
        max_lost: i64,
    },
}

/// What becomes of the lease.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lease {
    /// Unchanged.
    Keep,
    /// A new lease for the claiming worker: `attempt + 1` (the fencing token), until now +
    /// the lease time; `started_at` set at the first claim.
    Take,
    /// Extended to now + the lease time.
    Renew,
    /// Nobody holds the job any more.
    Clear,
}

/// What becomes of the job's progress (0.0-1.0, what clients are shown).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// Unchanged.
    Keep,
    /// Raised to what the worker reports, never lowered (a heartbeat that arrives late
    /// does not move the bar back).
    Raise,
    /// Complete: 1.0 (a job that succeeded, whatever its last heartbeat said).
    Complete,
}

/// The decision: what the store writes for an event that applies. A store writes all of it
/// (`store::sql::push_transition` turns it into SQL for both backends), and only if the job
/// is still in the status the decision was made on.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// The next status.
    pub status: JobStatus,
    /// The next value of the cancel request.
    pub cancel_requested: bool,
    /// The next count of lost leases.
    pub lost_leases: i64,
    /// The lease.
    pub lease: Lease,
    /// The progress.
    pub progress: Progress,
    /// Why the job was given up (it fails with this as its error), if it was.
    pub error: Option<GivenUp>,
}

impl Transition {
    /// The job reached a terminal status now: `finished_at` is set and the completion
    /// webhook, if the job has one, is queued.
    pub fn finishes(&self) -> bool {
        self.status.is_terminal()
    }

    /// A running job went back to the queue: the workers should be woken.
    pub fn requeues(&self, from: JobStatus) -> bool {
        from == JobStatus::Running && self.status == JobStatus::Queued
    }

    fn keeping(state: JobState, status: JobStatus, lease: Lease) -> Transition {
        Transition {
            status,
            cancel_requested: state.cancel_requested,
            lost_leases: state.lost_leases,
            lease,
            progress: Progress::Keep,
            error: None,
        }
    }
}

/// Why the lifecycle gave a job up; the store writes it as the job's error document.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GivenUp {
    /// Its worker stopped (crash, restart) this many times without finishing it.
    WorkerLost {
        /// Leases lost.
        times: i64,
    },
}

/// Why an event does not apply to the job; the store writes nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refused {
    /// The job has finished: nothing changes it any more.
    Finished,
    /// The event is for a running job (the lease holder's, or an expired lease) and the job
    /// is not running: the lease was lost meanwhile.
    NotRunning,
    /// Only a queued job can be claimed.
    NotQueued,
}

/// The next state of a job in `state` on `event`.
pub fn next(state: JobState, event: Event) -> Result<Transition, Refused> {
    use JobStatus::{Canceled, Failed, Queued, Running, Succeeded};
    if state.status.is_terminal() {
        return Err(Refused::Finished);
    }
    let running = state.status == Running;
    match event {
        Event::Claim if state.status == Queued => {
            Ok(Transition::keeping(state, Running, Lease::Take))
        }
        Event::Claim => Err(Refused::NotQueued),
        Event::Cancel if running => Ok(Transition {
            cancel_requested: true,
            ..Transition::keeping(state, Running, Lease::Keep)
        }),
        Event::Cancel => Ok(Transition::keeping(state, Canceled, Lease::Keep)),
        _ if !running => Err(Refused::NotRunning),
        Event::Heartbeat => Ok(Transition {
            progress: Progress::Raise,
            ..Transition::keeping(state, Running, Lease::Renew)
        }),
        Event::Finish(ending) => {
            let (status, progress) = match ending {
                Ending::Succeeded => (Succeeded, Progress::Complete),
                Ending::Failed => (Failed, Progress::Keep),
                Ending::Canceled => (Canceled, Progress::Keep),
            };
            Ok(Transition {
                progress,
                ..Transition::keeping(state, status, Lease::Clear)
            })
        }
        // Handed back with a cancel request pending: nobody would run it for the client.
        Event::HandBack if state.cancel_requested => {
            Ok(Transition::keeping(state, Canceled, Lease::Clear))
        }
        Event::HandBack => Ok(Transition::keeping(state, Queued, Lease::Clear)),
        Event::LeaseExpired { max_lost } => {
            let lost = state.lost_leases + 1;
            let (status, error) = if state.cancel_requested {
                (Canceled, None)
            } else if lost >= max_lost {
                (Failed, Some(GivenUp::WorkerLost { times: lost }))
            } else {
                (Queued, None)
            };
            Ok(Transition {
                status,
                lost_leases: lost,
                error,
                ..Transition::keeping(state, status, Lease::Clear)
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use JobStatus::{Canceled, Failed, Queued, Running, Succeeded};

    const MAX_LOST: i64 = 3;

    fn st(status: JobStatus, cancel_requested: bool, lost_leases: i64) -> JobState {
        JobState {
            status,
            cancel_requested,
            lost_leases,
        }
    }

    /// What the table expects: refused, or (status, cancel requested, lost leases, lease,
    /// progress, given up with worker-lost).
    type Want = Result<(JobStatus, bool, i64, Lease, Progress, bool), Refused>;

    /// Every status, with and without a cancel request, with no lost lease and one short of
    /// the limit, against every event: the whole lifecycle as a table.
    #[test]
    fn every_state_and_event() {
        use Lease::{Clear, Keep, Renew, Take};
        use Progress::{Complete, Keep as Same, Raise};
        use Refused::{Finished, NotQueued, NotRunning};
        let events = [
            Event::Claim,
            Event::Heartbeat,
            Event::Finish(Ending::Succeeded),
            Event::Finish(Ending::Failed),
            Event::Finish(Ending::Canceled),
            Event::HandBack,
            Event::Cancel,
            Event::LeaseExpired { max_lost: MAX_LOST },
        ];
        let mut checked = 0;
        for status in JobStatus::ALL {
            for cancel in [false, true] {
                for lost in [0, MAX_LOST - 1] {
                    let s = st(status, cancel, lost);
                    for event in events {
                        let want: Want = match (status, event) {
                            (Succeeded | Failed | Canceled, _) => Err(Finished),
                            (Queued, Event::Claim) => {
                                Ok((Running, cancel, lost, Take, Same, false))
                            }
                            (Running, Event::Claim) => Err(NotQueued),
                            (Queued, Event::Cancel) => {
                                Ok((Canceled, cancel, lost, Keep, Same, false))
                            }
                            (Running, Event::Cancel) => {
                                Ok((Running, true, lost, Keep, Same, false))
                            }
                            (Queued, _) => Err(NotRunning),
                            (Running, Event::Heartbeat) => {
                                Ok((Running, cancel, lost, Renew, Raise, false))
                            }
                            (Running, Event::Finish(Ending::Succeeded)) => {
                                Ok((Succeeded, cancel, lost, Clear, Complete, false))
                            }
                            (Running, Event::Finish(Ending::Failed)) => {
                                Ok((Failed, cancel, lost, Clear, Same, false))
                            }
                            (Running, Event::Finish(Ending::Canceled)) => {
                                Ok((Canceled, cancel, lost, Clear, Same, false))
                            }
                            (Running, Event::HandBack) if cancel => {
                                Ok((Canceled, cancel, lost, Clear, Same, false))
                            }
                            (Running, Event::HandBack) => {
                                Ok((Queued, cancel, lost, Clear, Same, false))
                            }
                            (Running, Event::LeaseExpired { .. }) if cancel => {
                                Ok((Canceled, cancel, lost + 1, Clear, Same, false))
                            }
                            (Running, Event::LeaseExpired { .. }) if lost + 1 >= MAX_LOST => {
                                Ok((Failed, cancel, lost + 1, Clear, Same, true))
                            }
                            (Running, Event::LeaseExpired { .. }) => {
                                Ok((Queued, cancel, lost + 1, Clear, Same, false))
                            }
                        };
                        let got = next(s, event).map(|t| {
                            (
                                t.status,
                                t.cancel_requested,
                                t.lost_leases,
                                t.lease,
                                t.progress,
                                t.error.is_some(),
                            )
                        });
                        assert_eq!(got, want, "{s:?} on {event:?}");
                        checked += 1;
                    }
                }
            }
        }
        assert_eq!(checked, 5 * 2 * 2 * events.len());
    }

    #[test]
    fn terminal_transitions_finish_and_a_hand_back_requeues() {
        let running = st(Running, false, 0);
        for ending in [Ending::Succeeded, Ending::Failed, Ending::Canceled] {
            assert!(next(running, Event::Finish(ending)).unwrap().finishes());
        }
        let back = next(running, Event::HandBack).unwrap();
        assert!(!back.finishes() && back.requeues(Running));
        assert!(next(st(Running, true, 0), Event::HandBack)
            .unwrap()
            .finishes());
        let canceled = next(JobState::QUEUED, Event::Cancel).unwrap();
        assert!(canceled.finishes() && !canceled.requeues(Queued));
        let requested = next(running, Event::Cancel).unwrap();
        assert!(!requested.finishes() && !requested.requeues(Running));
        let claimed = next(JobState::QUEUED, Event::Claim).unwrap();
        assert!(!claimed.finishes() && !claimed.requeues(Queued));
    }

    /// The lost-lease count decides: below the limit the job runs again, at it the job is
    /// given up with the worker-lost problem, whatever the limit; a cancel request wins.
    #[test]
    fn lost_leases_up_to_the_limit() {
        for max_lost in 1..=5 {
            let mut s = st(Running, false, 0);
            for k in 1..=max_lost {
                let t = next(s, Event::LeaseExpired { max_lost }).unwrap();
                assert_eq!(t.lost_leases, k);
                if k < max_lost {
                    assert_eq!((t.status, t.error.is_none()), (Queued, true));
                    assert!(t.requeues(Running));
                    let claimed = next(
                        JobState {
                            status: t.status,
                            cancel_requested: t.cancel_requested,
                            lost_leases: t.lost_leases,
                        },
                        Event::Claim,
                    )
                    .unwrap();
                    s = st(
                        claimed.status,
                        claimed.cancel_requested,
                        claimed.lost_leases,
                    );
                } else {
                    assert_eq!(t.status, Failed);
                    assert!(t.finishes());
                    assert_eq!(t.error, Some(GivenUp::WorkerLost { times: k }));
                }
            }
            let t = next(
                st(Running, true, max_lost - 1),
                Event::LeaseExpired { max_lost },
            );
            assert_eq!(t.unwrap().status, Canceled);
        }
    }
}
