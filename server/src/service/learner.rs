//! The learner as a service: its domain object on a dedicated thread that
//! trains whenever updates are owed and serves pushes, policy and stats
//! between updates.
//!
//! Back-pressure: a push is acknowledged only once training is no more than
//! `max_ahead` steps behind, so workers that wait for their acks never run
//! further ahead than that. Every stored transition, whatever path brought it,
//! is handed on to the `stored` channel: the arbiter's ensemble learns from it.
//!
//! Durability: with an [`AckJournal`], what a push stored is in the journal and
//! synced before it is acknowledged (one sync for all the pushes the thread
//! took in one go), and a checkpoint empties the journal. A journal that
//! cannot be written stops the learner: what it holds in memory is then ahead
//! of what survives a crash, and a resent batch would be acknowledged as a
//! duplicate without ever being durable.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};
use ts2c_core::SacStats;

use super::journal::AckJournal;
use super::thread::{self, QUEUE_DEPTH};
use super::{Limits, Refusals};
use crate::error::Result;
use crate::roles::checkpoint::RoleCheckpoint;
use crate::roles::learner::{Learner, LearnerCounters};
use crate::roles::transition::OwnedTransition;

/// The answer to a push, once it is stored and training is close enough behind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PushAck {
    /// Transitions stored.
    pub accepted: u64,
    /// Transitions dropped as already stored.
    pub duplicates: u64,
}

/// The learner's counters and last losses, as a stats call reports them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LearnerStatus {
    /// Domain counters (stored, duplicates, updates, policy version, penalised).
    pub counters: LearnerCounters,
    /// Transitions held in the replay store.
    pub replay_len: u64,
    /// Statistics of the last update.
    pub last: SacStats,
    /// Updates still owed to reach the update-to-data ratio.
    pub updates_owed: u64,
    /// Requests refused as bad input.
    pub refused: u64,
    /// Transitions stored per worker id ([`Learner::stored_by_worker`]).
    pub stored_by_worker: std::collections::BTreeMap<String, u64>,
}

enum Job {
    Push(Vec<OwnedTransition>, oneshot::Sender<Result<PushAck>>),
    Policy(oneshot::Sender<Result<(u64, Vec<u8>)>>),
    Status(oneshot::Sender<LearnerStatus>),
    Checkpoint(PathBuf, oneshot::Sender<Result<()>>),
}

/// What pushes to a learner of `cfg` must fit (and the records of its journal).
pub fn limits(cfg: &crate::roles::learner::LearnerConfig) -> Limits {
    Limits {
        obs_dim: cfg.obs_dim,
        act_dim: cfg.act_dim,
        max_batch: cfg.max_push,
    }
}

/// A cloneable handle to a running learner.
#[derive(Clone)]
pub struct LearnerHandle {
    tx: mpsc::Sender<Job>,
    run_id: Arc<str>,
    limits: Limits,
    timeout: Duration,
    refusals: Arc<Refusals>,
}

impl LearnerHandle {
    /// Moves `learner` onto its own thread. Each request waits at most
    /// `timeout` (a push: including the back-pressure wait). Every batch it
    /// stores goes to `stored`, when given (a full channel makes the thread
    /// wait), and into `journal`, when given, before it is acknowledged.
    ///
    /// # Errors
    /// [`ServiceError::Internal`] when the thread cannot start.
    pub fn spawn(
        learner: Learner,
        timeout: Duration,
        stored: Option<mpsc::Sender<Vec<OwnedTransition>>>,
        journal: Option<AckJournal>,
    ) -> Result<Self> {
        let cfg = learner.config();
        let run_id: Arc<str> = cfg.run_id.as_str().into();
        let limits = limits(cfg);
        let (tx, rx) = mpsc::channel::<Job>(QUEUE_DEPTH);
        let refusals = Arc::new(Refusals::default());
        let counted = refusals.clone();
        thread::spawn("ts2c-learner", move || {
            serve(learner, rx, &counted, stored, journal);
        })?;
        Ok(Self {
            tx,
            run_id,
            limits,
            timeout,
            refusals,
        })
    }

    /// Requests waiting in the learner's queue (of [`QUEUE_DEPTH`]), for operators.
    pub fn queue_depth(&self) -> usize {
        self.tx.max_capacity() - self.tx.capacity()
    }

    /// Run id served.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// What a push must fit (`max_batch` is the largest push).
    pub fn limits(&self) -> Limits {
        self.limits
    }

    /// Refused requests (the wire layer counts them here).
    pub fn refusals(&self) -> &Refusals {
        &self.refusals
    }

    async fn call<T>(&self, job: Job, reply: oneshot::Receiver<T>) -> Result<T> {
        thread::call(&self.tx, job, reply, self.timeout, "learner").await
    }

    /// Stores checked transitions, acknowledged under back-pressure.
    ///
    /// # Errors
    /// [`ServiceError::OutOfOrder`] on a gap in seqs; deadline or shutdown errors.
    ///
    /// # Cancel safety
    /// Cancelling drops the acknowledgement; the transitions may still be stored.
    pub async fn push(&self, batch: Vec<OwnedTransition>) -> Result<PushAck> {
        let (tx, rx) = oneshot::channel();
        self.call(Job::Push(batch, tx), rx).await?
    }

    /// The current policy's version and safetensors bytes.
    ///
    /// # Errors
    /// Deadline or shutdown errors.
    ///
    /// # Cancel safety
    /// Cancel safe.
    pub async fn policy(&self) -> Result<(u64, Vec<u8>)> {
        let (tx, rx) = oneshot::channel();
        self.call(Job::Policy(tx), rx).await?
    }

    /// Counters and the last losses.
    ///
    /// # Errors
    /// Deadline or shutdown errors.
    ///
    /// # Cancel safety
    /// Cancel safe.
    pub async fn status(&self) -> Result<LearnerStatus> {
        let (tx, rx) = oneshot::channel();
        let mut status = self.call(Job::Status(tx), rx).await?;
        status.refused = self.refusals.total();
        Ok(status)
    }

    /// Writes the learner's checkpoint (student, optimisers, counters, seqs, replay) into `dir`,
    /// between two updates.
    ///
    /// # Errors
    /// I/O errors; deadline or shutdown errors.
    ///
    /// # Cancel safety
    /// Cancelling drops the answer; the checkpoint may still be written.
    pub async fn checkpoint(&self, dir: &Path) -> Result<()> {
        let (tx, rx) = oneshot::channel();
        self.call(Job::Checkpoint(dir.to_path_buf(), tx), rx)
            .await?
    }
}

fn status(learner: &Learner) -> LearnerStatus {
    LearnerStatus {
        counters: learner.counters(),
        replay_len: learner.replay_len() as u64,
        last: learner.last_stats(),
        updates_owed: learner.updates_owed(),
        refused: 0,
        stored_by_worker: learner.stored_by_worker(),
    }
}

/// An acknowledgement held back until training catches up.
type HeldAck = (oneshot::Sender<Result<PushAck>>, PushAck);

/// The learner thread: trains while updates are owed, looking at the queue
/// between updates; stops when every handle is gone, an update fails (a bug:
/// handles then get UNAVAILABLE instead of a learner that spins) or the
/// journal cannot be written.
fn serve(
    mut learner: Learner,
    mut rx: mpsc::Receiver<Job>,
    refusals: &Refusals,
    stored: Option<mpsc::Sender<Vec<OwnedTransition>>>,
    mut journal: Option<AckJournal>,
) {
    let mut held: Vec<HeldAck> = Vec::new();
    // A job taken off the queue while gathering pushes for one journal sync.
    let mut next: Option<Job> = None;
    loop {
        let job = if let Some(job) = next.take() {
            Some(job)
        } else if learner.updates_owed() > 0 {
            match rx.try_recv() {
                Ok(job) => Some(job),
                Err(mpsc::error::TryRecvError::Empty) => None,
                Err(mpsc::error::TryRecvError::Disconnected) => break,
            }
        } else {
            match rx.blocking_recv() {
                Some(job) => Some(job),
                None => break,
            }
        };
        match job {
            Some(Job::Push(batch, reply)) => {
                let mut answers = vec![(
                    reply,
                    push(&mut learner, batch, stored.as_ref(), journal.as_mut()),
                )];
                // Group commit: every push already queued shares the one sync.
                while let Ok(job) = rx.try_recv() {
                    match job {
                        Job::Push(batch, reply) => answers.push((
                            reply,
                            push(&mut learner, batch, stored.as_ref(), journal.as_mut()),
                        )),
                        other => {
                            next = Some(other);
                            break;
                        }
                    }
                }
                let synced = journal.as_mut().map_or(Ok(()), AckJournal::sync);
                let failed = synced.as_ref().err().map(ToString::to_string).or_else(|| {
                    answers.iter().find_map(|(_, a)| match a {
                        Err(e @ crate::error::ServiceError::Io { .. }) => Some(e.to_string()),
                        _ => None,
                    })
                });
                if let Some(error) = failed {
                    tracing::error!(%error, "the journal of acknowledged transitions cannot be written; the learner stops");
                    for (reply, _) in answers {
                        let _ = reply.send(Err(crate::error::ServiceError::Unavailable(format!(
                            "the learner stopped: {error}"
                        ))));
                    }
                    break;
                }
                for (reply, ack) in answers {
                    match ack {
                        Ok(ack) if learner.too_far_ahead() => held.push((reply, ack)),
                        other => {
                            if let Err(e) = &other {
                                refusals.count(e);
                            }
                            let _ = reply.send(other);
                        }
                    }
                }
            }
            Some(Job::Policy(reply)) => {
                let _ = reply.send(learner.policy());
            }
            Some(Job::Checkpoint(dir, reply)) => {
                let saved = learner
                    .save(&dir)
                    .and_then(|()| journal.as_mut().map_or(Ok(()), AckJournal::clear));
                let _ = reply.send(saved);
            }
            Some(Job::Status(reply)) => {
                let _ = reply.send(status(&learner));
            }
            None => {
                let span = tracing::trace_span!("update");
                let _enter = span.enter();
                if let Err(e) = learner.update() {
                    tracing::error!(error = %e, "student update failed; the learner stops");
                    break;
                }
                if !learner.too_far_ahead() {
                    for (reply, ack) in held.drain(..) {
                        let _ = reply.send(Ok(ack));
                    }
                }
            }
        }
    }
}

/// Stores `batch`, writes what was new to `journal` (not yet synced) and hands it to `stored`.
fn push(
    learner: &mut Learner,
    batch: Vec<OwnedTransition>,
    stored: Option<&mpsc::Sender<Vec<OwnedTransition>>>,
    journal: Option<&mut AckJournal>,
) -> Result<PushAck> {
    let pushed = learner.push(batch)?;
    let ack = PushAck {
        accepted: pushed.stored.len() as u64,
        duplicates: pushed.duplicates,
    };
    if let Some(journal) = journal
        && !pushed.stored.is_empty()
    {
        journal.append(&pushed.stored)?;
    }
    if let Some(tx) = stored
        && !pushed.stored.is_empty()
        && tx.blocking_send(pushed.stored).is_err()
    {
        tracing::debug!("nobody takes stored transitions any more");
    }
    Ok(ack)
}
