//! The arbiter as a service: its domain object on a dedicated thread behind a
//! bounded queue, shared by the gRPC and zenoh front ends.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};
use ts2c_proto::v1 as pb;

use crate::arbiter::{Arbiter, DecideQuery};
use crate::convert::{self, Limits};
use crate::error::{Result, ServiceError};
use crate::teacher_link::TeacherLink;

/// Hands a decision to whoever asked, on the arbiter thread (e.g. a zenoh reply).
pub type ReplyFn = Box<dyn FnOnce(Result<pb::DecideResponse>) + Send>;

/// Requests the arbiter thread serves.
enum Job {
    DecideThen(DecideQuery, ReplyFn),
    Observe(Vec<crate::learner::OwnedTransition>),
    Checkpoint(std::path::PathBuf, oneshot::Sender<Result<()>>),
}

/// Counts of refused requests, by gRPC code.
#[derive(Debug, Default)]
pub struct RejectCounters {
    /// INVALID_ARGUMENT answers.
    pub invalid_argument: AtomicU64,
    /// RESOURCE_EXHAUSTED answers.
    pub resource_exhausted: AtomicU64,
    /// NOT_FOUND answers.
    pub not_found: AtomicU64,
}

impl RejectCounters {
    fn count(&self, e: &ServiceError) {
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

/// A cloneable handle to a running arbiter.
#[derive(Clone)]
pub struct ArbiterHandle {
    tx: mpsc::Sender<Job>,
    run_id: Arc<str>,
    limits: Limits,
    timeout: Duration,
    /// Refused requests.
    pub rejects: Arc<RejectCounters>,
    external: Option<ExternalTeacher>,
    /// The runtime the handle was made on (asks to an external teacher run there).
    runtime: Option<tokio::runtime::Handle>,
    /// The ensemble still learns from transitions (warmup, or `train_after_warmup`).
    learning: Arc<AtomicBool>,
}

/// An external teacher and what drives when it cannot.
#[derive(Clone)]
struct ExternalTeacher {
    link: TeacherLink,
    deadline: Duration,
    /// Action per item when the teacher is late or gone (e.g. braking);
    /// `None`: the arbiter's hosted teacher answers.
    fallback: Option<Vec<f32>>,
}

/// Queue depth between the front ends and the arbiter thread.
pub const QUEUE_DEPTH: usize = 64;

impl ArbiterHandle {
    /// Moves `arbiter` onto its own thread; requests queue (at most
    /// [`QUEUE_DEPTH`]) and each waits at most `timeout` for its answer.
    pub fn spawn(arbiter: Arbiter, timeout: Duration) -> Self {
        let cfg = arbiter.config();
        let run_id: Arc<str> = cfg.run_id.as_str().into();
        let limits = Limits {
            obs_dim: cfg.obs_dim,
            act_dim: cfg.act_dim,
            max_batch: cfg.max_batch,
        };
        let (tx, mut rx) = mpsc::channel::<Job>(QUEUE_DEPTH);
        let thread_run = run_id.clone();
        let learning = Arc::new(AtomicBool::new(
            arbiter.in_warmup() || cfg.train_after_warmup,
        ));
        let thread_learning = learning.clone();
        std::thread::Builder::new()
            .name("ts2c-arbiter".into())
            .spawn(move || {
                let mut arbiter = arbiter;
                while let Some(job) = rx.blocking_recv() {
                    match job {
                        Job::DecideThen(q, reply) => {
                            let span =
                                tracing::debug_span!("decide", run = %thread_run, items = q.batch);
                            let _enter = span.enter();
                            reply(decide(&mut arbiter, &q));
                        }
                        Job::Checkpoint(dir, reply) => {
                            let _ = reply.send(arbiter.save(&dir));
                        }
                        Job::Observe(batch) => {
                            for t in &batch {
                                if let Err(e) = arbiter.observe(&t.as_transition()) {
                                    tracing::warn!(error = %e, "transition refused by the arbiter");
                                }
                            }
                        }
                    }
                    let learning = arbiter.in_warmup() || arbiter.config().train_after_warmup;
                    thread_learning.store(learning, Ordering::Relaxed);
                }
            })
            .expect("spawning the arbiter thread");
        Self {
            tx,
            run_id,
            limits,
            timeout,
            rejects: Arc::default(),
            external: None,
            runtime: tokio::runtime::Handle::try_current().ok(),
            learning,
        }
    }

    /// Asks the teacher connected to `link` for items that carry no teacher
    /// action; when it does not answer within `deadline`, `fallback` (one
    /// action, used for every item) drives, or the hosted teacher when `None`.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the fallback has the wrong length or leaves [-1, 1].
    pub fn with_external_teacher(
        mut self,
        link: TeacherLink,
        deadline: Duration,
        fallback: Option<Vec<f32>>,
    ) -> Result<Self> {
        if let Some(f) = &fallback
            && (f.len() != self.limits.act_dim || f.iter().any(|a| !a.is_finite() || a.abs() > 1.0))
        {
            return Err(ServiceError::InvalidArgument(format!(
                "fallback action {f:?} must have {} values in [-1, 1]",
                self.limits.act_dim
            )));
        }
        self.external = Some(ExternalTeacher {
            link,
            deadline,
            fallback,
        });
        Ok(self)
    }

    /// The external teacher's link, when one is configured.
    pub fn teacher_link(&self) -> Option<&TeacherLink> {
        self.external.as_ref().map(|e| &e.link)
    }

    /// Feeds transitions to the ensemble's store (it trains on them during warmup).
    ///
    /// # Errors
    /// [`ServiceError::DeadlineExceeded`] when the queue stays full; [`ServiceError::Unavailable`] after shutdown.
    ///
    /// # Cancel safety
    /// Cancel safe: nothing is queued unless the send completes.
    pub async fn observe(&self, batch: Vec<crate::learner::OwnedTransition>) -> Result<()> {
        match tokio::time::timeout(self.timeout, self.tx.send(Job::Observe(batch))).await {
            Err(_) => Err(ServiceError::DeadlineExceeded("arbiter queue full".into())),
            Ok(Err(_)) => Err(ServiceError::Unavailable("arbiter stopped".into())),
            Ok(Ok(())) => Ok(()),
        }
    }

    /// Checks transitions from the wire (as the learner does) and feeds them to the ensemble's store.
    ///
    /// # Errors
    /// Refusals as [`convert::transitions`] (counted); as [`ArbiterHandle::observe`].
    ///
    /// # Cancel safety
    /// As [`ArbiterHandle::observe`].
    pub async fn observe_wire(&self, req: &pb::PushTransitionsRequest) -> Result<()> {
        let limits = Limits {
            max_batch: usize::MAX,
            ..self.limits
        };
        let batch = convert::transitions(req, &self.run_id, limits, usize::MAX)
            .inspect_err(|e| self.rejects.count(e))?;
        self.observe(batch).await
    }

    /// Writes the arbiter's checkpoint into `dir` (see [`Arbiter::save`]), between two jobs.
    ///
    /// # Errors
    /// I/O errors; [`ServiceError::DeadlineExceeded`] or [`ServiceError::Unavailable`].
    ///
    /// # Cancel safety
    /// Cancelling drops the answer; the checkpoint may still be written.
    pub async fn checkpoint(&self, dir: &std::path::Path) -> Result<()> {
        let (tx, rx) = oneshot::channel();
        self.call(Job::Checkpoint(dir.into(), tx), rx).await
    }

    /// Whether the ensemble still learns from observed transitions; after warmup
    /// (unless `train_after_warmup`) front ends need not send them.
    pub fn ensemble_learning(&self) -> bool {
        self.learning.load(Ordering::Relaxed)
    }

    /// Queues `job` and waits for its answer on `rx`, each within the timeout.
    async fn call<T>(&self, job: Job, rx: oneshot::Receiver<Result<T>>) -> Result<T> {
        crate::service_thread::call(&self.tx, job, rx, self.timeout, "arbiter").await?
    }

    /// Checks a request from outside (refusals are counted) before it takes a queue slot.
    fn query(&self, req: &pb::DecideRequest) -> Result<DecideQuery> {
        convert::decide_query(req, &self.run_id, self.limits).inspect_err(|e| {
            self.rejects.count(e);
            tracing::warn!(error = %e, worker = %req.worker_id, "decide refused");
        })
    }

    /// Run id served.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// Decides `req` and calls `reply` with the answer, without waiting: the
    /// arbiter thread calls it right after deciding (no async hop; zenoh replies
    /// this way). Refusals, a full queue ([`ServiceError::ResourceExhausted`])
    /// and a stopped arbiter call `reply` at once with the error. A batch that
    /// needs the external teacher goes through [`ArbiterHandle::decide`] on a task.
    pub fn decide_then(&self, req: &pb::DecideRequest, reply: ReplyFn) {
        let q = match self.query(req) {
            Ok(q) => q,
            Err(e) => return reply(Err(e)),
        };
        if q.teacher_action.is_none() && self.external.is_some() {
            let handle = self.clone();
            match self
                .runtime
                .clone()
                .or_else(|| tokio::runtime::Handle::try_current().ok())
            {
                Some(rt) => {
                    rt.spawn(async move { reply(handle.decide_checked(q).await) });
                }
                None => reply(Err(ServiceError::Unavailable(
                    "no runtime to ask the external teacher from".into(),
                ))),
            }
            return;
        }
        match self.tx.try_send(Job::DecideThen(q, reply)) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(Job::DecideThen(_, reply))) => {
                reply(Err(ServiceError::ResourceExhausted(format!(
                    "arbiter queue full ({QUEUE_DEPTH} requests)"
                ))))
            }
            Err(mpsc::error::TrySendError::Closed(Job::DecideThen(_, reply))) => {
                reply(Err(ServiceError::Unavailable("arbiter stopped".into())));
            }
            Err(_) => {}
        }
    }

    /// Decides a batch.
    ///
    /// # Errors
    /// Refusals as [`convert::decide_query`]; [`ServiceError::DeadlineExceeded`]
    /// when the queue or the arbiter does not answer within the timeout;
    /// [`ServiceError::Unavailable`] when the arbiter thread is gone.
    ///
    /// # Cancel safety
    /// Cancelling drops the reply; the arbiter still decides the batch.
    pub async fn decide(&self, req: &pb::DecideRequest) -> Result<pb::DecideResponse> {
        self.decide_checked(self.query(req)?).await
    }

    /// Decides a checked query, asking the external teacher first where it must.
    async fn decide_checked(&self, mut q: DecideQuery) -> Result<pb::DecideResponse> {
        if let (None, Some(ext)) = (&q.teacher_action, &self.external) {
            let ad = self.limits.act_dim;
            q.teacher_action = match ext.link.ask(&q.obs, q.batch, ad, ext.deadline).await {
                Some(actions) => Some(actions),
                None => ext.fallback.as_ref().map(|f| f.repeat(q.batch)),
            };
        }
        let (tx, rx) = oneshot::channel();
        let reply: ReplyFn = Box::new(move |r| {
            let _ = tx.send(r);
        });
        self.call(Job::DecideThen(q, reply), rx).await
    }
}

fn decide(arbiter: &mut Arbiter, q: &DecideQuery) -> Result<pb::DecideResponse> {
    let warmup = arbiter.in_warmup();
    let decisions = arbiter.decide(q)?;
    Ok(convert::decide_response(
        decisions,
        warmup,
        arbiter.counters().ensemble_updates,
    ))
}
