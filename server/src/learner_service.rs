//! The learner as a service: its domain object on a dedicated thread that
//! trains whenever updates are owed and serves pushes, policy and stats
//! between updates.
//!
//! Back-pressure: a push is acknowledged only once training is no more than
//! `max_ahead` steps behind, so workers that wait for their acks never run
//! further ahead than that.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};
use ts2c_proto::v1 as pb;

use crate::convert::{self, Limits};
use crate::error::Result;
use crate::learner::{Learner, OwnedTransition};

enum Job {
    Push(
        Vec<OwnedTransition>,
        oneshot::Sender<Result<pb::PushTransitionsResponse>>,
    ),
    Policy(u64, oneshot::Sender<Result<pb::Policy>>),
    Stats(oneshot::Sender<pb::LearnerStats>),
    Checkpoint(std::path::PathBuf, oneshot::Sender<Result<()>>),
}

/// A cloneable handle to a running learner.
#[derive(Clone)]
pub struct LearnerHandle {
    tx: mpsc::Sender<Job>,
    run_id: Arc<str>,
    limits: Limits,
    max_push: usize,
    timeout: Duration,
    /// Requests refused as bad input.
    pub rejected: Arc<AtomicU64>,
}

/// Queue depth between the front ends and the learner thread.
pub const QUEUE_DEPTH: usize = 64;

impl LearnerHandle {
    /// Moves `learner` onto its own thread. Each request waits at most
    /// `timeout` (a push: including the back-pressure wait).
    pub fn spawn(learner: Learner, timeout: Duration) -> Self {
        let cfg = learner.config();
        let run_id: Arc<str> = cfg.run_id.as_str().into();
        let limits = Limits {
            obs_dim: cfg.obs_dim,
            act_dim: cfg.act_dim,
            max_batch: usize::MAX,
        };
        let max_push = cfg.max_push;
        let (tx, rx) = mpsc::channel::<Job>(QUEUE_DEPTH);
        let rejected = Arc::new(AtomicU64::new(0));
        let counted = rejected.clone();
        std::thread::Builder::new()
            .name("ts2c-learner".into())
            .spawn(move || serve(learner, rx, counted))
            .expect("spawning the learner thread");
        Self {
            tx,
            run_id,
            limits,
            max_push,
            timeout,
            rejected,
        }
    }

    /// Run id served.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    async fn call<T>(&self, job: Job, reply: oneshot::Receiver<T>) -> Result<T> {
        crate::service_thread::call(&self.tx, job, reply, self.timeout, "learner").await
    }

    /// Stores transitions (all or none), acknowledged under back-pressure.
    ///
    /// # Errors
    /// Refusals as [`convert::transitions`] (counted); deadline or shutdown errors.
    ///
    /// # Cancel safety
    /// Cancelling drops the acknowledgement; the transitions may still be stored.
    pub async fn push(
        &self,
        req: &pb::PushTransitionsRequest,
    ) -> Result<pb::PushTransitionsResponse> {
        let batch = convert::transitions(req, &self.run_id, self.limits, self.max_push)
            .inspect_err(|e| {
                self.rejected.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(error = %e, "push refused");
            })?;
        let (tx, rx) = oneshot::channel();
        self.call(Job::Push(batch, tx), rx).await?
    }

    /// The current policy; its bytes are empty when its version is not above `newer_than`
    /// (`newer_than = 0` always gets the bytes).
    ///
    /// # Errors
    /// Deadline or shutdown errors.
    ///
    /// # Cancel safety
    /// Cancel safe.
    pub async fn policy(&self, newer_than: u64) -> Result<pb::Policy> {
        let (tx, rx) = oneshot::channel();
        self.call(Job::Policy(newer_than, tx), rx).await?
    }

    /// Counters and the last losses.
    ///
    /// # Errors
    /// Deadline or shutdown errors.
    ///
    /// # Cancel safety
    /// Cancel safe.
    pub async fn stats(&self) -> Result<pb::LearnerStats> {
        let (tx, rx) = oneshot::channel();
        self.call(Job::Stats(tx), rx).await
    }
}

impl LearnerHandle {
    /// Writes the learner's checkpoint (student, optimisers, counters, seqs, replay) into `dir`,
    /// between two updates.
    ///
    /// # Errors
    /// I/O errors; deadline or shutdown errors.
    ///
    /// # Cancel safety
    /// Cancelling drops the answer; the checkpoint may still be written.
    pub async fn checkpoint(&self, dir: &std::path::Path) -> Result<()> {
        let (tx, rx) = oneshot::channel();
        self.call(Job::Checkpoint(dir.to_path_buf(), tx), rx)
            .await?
    }
}

fn stats(learner: &Learner, rejected: u64) -> pb::LearnerStats {
    let c = learner.counters();
    let s = learner.last_stats();
    pb::LearnerStats {
        updates: c.updates,
        env_steps: c.accepted,
        replay_len: learner.replay_len() as u64,
        critic_loss: s.critic_loss,
        actor_loss: s.actor_loss,
        alpha: s.alpha,
        rejected,
        takeover_next: c.takeover_next,
        policy_version: c.policy_version,
        updates_owed: learner.updates_owed(),
        finished: false,
    }
}

fn serve(mut learner: Learner, mut rx: mpsc::Receiver<Job>, rejected: Arc<AtomicU64>) {
    type Ack = (
        oneshot::Sender<Result<pb::PushTransitionsResponse>>,
        pb::PushTransitionsResponse,
    );
    let mut waiting: Vec<Ack> = Vec::new();
    loop {
        // Train while updates are owed, looking at the queue between updates.
        let job = if learner.updates_owed() > 0 {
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
            Some(Job::Push(batch, reply)) => match learner.push(&batch) {
                Ok((accepted, duplicates)) => {
                    let ack = pb::PushTransitionsResponse {
                        accepted,
                        duplicates,
                    };
                    if learner.too_far_ahead() {
                        waiting.push((reply, ack));
                    } else {
                        let _ = reply.send(Ok(ack));
                    }
                }
                Err(e) => {
                    rejected.fetch_add(1, Ordering::Relaxed);
                    let _ = reply.send(Err(e));
                }
            },
            Some(Job::Policy(newer_than, reply)) => {
                let policy = learner.policy().map(|(version, bytes)| pb::Policy {
                    version,
                    safetensors: if newer_than == 0 || version > newer_than {
                        bytes
                    } else {
                        Vec::new()
                    },
                });
                let _ = reply.send(policy);
            }
            Some(Job::Checkpoint(dir, reply)) => {
                let _ = reply.send(learner.save(&dir));
            }
            Some(Job::Stats(reply)) => {
                let _ = reply.send(stats(&learner, rejected.load(Ordering::Relaxed)));
            }
            None => {
                let span = tracing::trace_span!("update");
                let _enter = span.enter();
                if let Err(e) = learner.update() {
                    tracing::error!(error = %e, "update failed");
                }
                if !learner.too_far_ahead() {
                    for (reply, ack) in waiting.drain(..) {
                        let _ = reply.send(Ok(ack));
                    }
                }
            }
        }
    }
}
