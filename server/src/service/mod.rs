//! Each role on its own thread behind a bounded queue, so that transports
//! (gRPC, zenoh) share one instance and never block it: [`ArbiterHandle`],
//! [`LearnerHandle`], the [`TeacherLink`] an external teacher answers through
//! (a deadline per query, a fallback when it is late or gone), the
//! [`EnvSessions`] of remote clients' envs, and the counters of refused requests.
//!
//! Handles take and return domain types (`roles`); decoding and checking
//! what comes from outside is the `wire` layer's job, and nothing here knows
//! a transport.

mod arbiter;
mod env_sessions;
mod eval_episodes;
pub(crate) mod journal;
mod learner;
pub(crate) mod teacher_link;
pub(crate) mod thread;

use std::sync::atomic::{AtomicU64, Ordering};

pub use arbiter::{
    ArbiterHandle, ArbiterStatus, DecideOutcome, ExternalTeacherConfig, OUTSIDE_SHARE, ReplyFn,
};
pub use env_sessions::{
    EnvSessions, EnvSessionsConfig, EvalDue, OpenedSession, Publication, SessionOpen,
    StudentPolicy, TickReply,
};
pub use journal::{AckJournal, JOURNAL_FILE, Replayed};
pub use learner::{LearnerHandle, LearnerStatus, PushAck, limits as learner_limits};
pub use teacher_link::{TeacherAnswer, TeacherAsk, TeacherCounters, TeacherLink};
pub use thread::QUEUE_DEPTH;

use crate::error::ServiceError;

/// What a handle's requests must fit: the run's dimensions and the largest batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Observation width of the run.
    pub obs_dim: usize,
    /// Action width of the run.
    pub act_dim: usize,
    /// Largest batch accepted.
    pub max_batch: usize,
}

/// Counts of refused requests, by gRPC code.
#[derive(Debug, Default)]
pub struct Refusals {
    /// INVALID_ARGUMENT answers.
    pub invalid_argument: AtomicU64,
    /// RESOURCE_EXHAUSTED answers.
    pub resource_exhausted: AtomicU64,
    /// NOT_FOUND answers.
    pub not_found: AtomicU64,
}

impl Refusals {
    /// Counts `e` when it refuses bad input (see [`ServiceError::is_refusal`]).
    pub fn count(&self, e: &ServiceError) {
        let c = match e {
            ServiceError::InvalidArgument(_) => &self.invalid_argument,
            ServiceError::ResourceExhausted(_) => &self.resource_exhausted,
            ServiceError::NotFound(_) => &self.not_found,
            _ => return,
        };
        c.fetch_add(1, Ordering::Relaxed);
    }

    /// Total refused requests.
    pub fn total(&self) -> u64 {
        [
            &self.invalid_argument,
            &self.resource_exhausted,
            &self.not_found,
        ]
        .iter()
        .map(|c| c.load(Ordering::Relaxed))
        .sum()
    }
}
