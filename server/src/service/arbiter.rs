//! The arbiter as a service: its domain object on a dedicated thread behind a
//! bounded queue, shared by the gRPC and zenoh front ends, with an optional
//! external teacher that answers within a deadline or is replaced by a fallback.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};

use super::teacher_link::{TeacherAnswer, TeacherAsk, TeacherCounters, TeacherLink};
use super::thread::{self, QUEUE_DEPTH};
use super::{Limits, Refusals};
use crate::error::{Result, ServiceError};
use crate::roles::arbiter::{
    Arbiter, ArbiterCounters, ArbiterDecision, DecideQuery, copy_rows_where,
};
use crate::roles::checkpoint::RoleCheckpoint;
use crate::roles::transition::OwnedTransition;

/// The arbiter's answer to one query.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DecideOutcome {
    /// One decision per state, in order.
    pub decisions: Vec<ArbiterDecision>,
    /// Decided in warmup.
    pub warmup: bool,
    /// Ensemble updates so far.
    pub ensemble_updates: u64,
    /// The TS2C thresholds `(eps1, eps2)` the rule decides with (none for other rules).
    pub thresholds: Option<(f64, f64)>,
}

/// Hands a decision to whoever asked, on the arbiter thread (e.g. a zenoh reply).
pub type ReplyFn = Box<dyn FnOnce(Result<DecideOutcome>) + Send>;

/// What an arbiter reports from outside: its counters, the refusals, the external teacher's.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ArbiterStatus {
    /// The domain counters (decided, takeovers, ensemble updates, fallbacks).
    pub counters: ArbiterCounters,
    /// Refused with INVALID_ARGUMENT.
    pub refused_invalid_argument: u64,
    /// Refused with RESOURCE_EXHAUSTED.
    pub refused_resource_exhausted: u64,
    /// Refused with NOT_FOUND.
    pub refused_not_found: u64,
    /// The external teacher's counters (all zero without one).
    pub teacher: TeacherCounters,
}

/// How the arbiter uses an external teacher.
#[derive(Clone, Debug, PartialEq)]
pub struct ExternalTeacherConfig {
    /// How long one query may wait for the teacher's answer.
    pub deadline: Duration,
    /// Action per item when the teacher is late or gone (e.g. braking);
    /// `None`: the arbiter's hosted teacher answers.
    pub fallback: Option<Vec<f32>>,
}

/// Where a decision goes: a callback run on the arbiter thread (a zenoh
/// query's, whose asker waits until `expires` and then asks again), or a
/// caller waiting on a oneshot; either may have given up before its turn.
enum Reply {
    Call { reply: ReplyFn, expires: Instant },
    Waiting(oneshot::Sender<Result<DecideOutcome>>),
}

impl Reply {
    /// Its caller stopped waiting: the decision would go nowhere, and making it
    /// would count a state twice when the caller asks again (a tick refused as
    /// late is sent again, a sim worker's query past its timeout too), so it is not made.
    fn abandoned(&self) -> bool {
        match self {
            Self::Call { expires, .. } => Instant::now() >= *expires,
            Self::Waiting(tx) => tx.is_closed(),
        }
    }

    fn send(self, outcome: Result<DecideOutcome>) {
        match self {
            Self::Call { reply, .. } => reply(outcome),
            Self::Waiting(tx) => {
                let _ = tx.send(outcome);
            }
        }
    }
}

/// Requests the arbiter thread serves.
enum Job {
    Decide(Box<DecideQuery>, Reply, Lane),
    Observe(Vec<OwnedTransition>),
    Checkpoint(PathBuf, oneshot::Sender<Result<()>>),
    Counters(oneshot::Sender<ArbiterCounters>),
}

/// Whose decision a job is: the run's own envs' (workers, env sessions, remote
/// envs stepping the run) go first; outside calls (probes, other programs) are
/// served when none of those waits, and only [`OUTSIDE_SHARE`] at a time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Lane {
    Run,
    Outside,
}

/// Outside decisions (`Decide` with `env_steps = false`) in flight at once;
/// beyond them a call is refused with RESOURCE_EXHAUSTED at once, so outside
/// traffic neither queues without bound nor crowds out the run's own envs.
pub const OUTSIDE_SHARE: usize = 16;

/// A cloneable handle to a running arbiter.
#[derive(Clone)]
pub struct ArbiterHandle {
    tx: mpsc::Sender<Job>,
    run_id: Arc<str>,
    limits: Limits,
    timeout: Duration,
    refusals: Arc<Refusals>,
    external: Option<(TeacherLink, ExternalTeacherConfig)>,
    /// The runtime the handle was made on (asks to an external teacher run there).
    runtime: Option<tokio::runtime::Handle>,
    /// The ensemble still learns from transitions (warmup, or `train_after_warmup`).
    learning: Arc<AtomicBool>,
    /// The arbiter hosts a teacher of its own.
    hosted: bool,
    /// Permits of outside decisions in flight ([`OUTSIDE_SHARE`]).
    outside: Arc<tokio::sync::Semaphore>,
}

impl ArbiterHandle {
    /// Moves `arbiter` onto its own thread; requests queue (at most
    /// [`QUEUE_DEPTH`]) and each waits at most `timeout` for its answer.
    ///
    /// # Errors
    /// [`ServiceError::Internal`] when the thread cannot start.
    pub fn spawn(arbiter: Arbiter, timeout: Duration) -> Result<Self> {
        let cfg = arbiter.config();
        let run_id: Arc<str> = cfg.run_id.as_str().into();
        let limits = Limits {
            obs_dim: cfg.obs_dim,
            act_dim: cfg.act_dim,
            max_batch: cfg.max_batch,
        };
        let (tx, rx) = mpsc::channel::<Job>(QUEUE_DEPTH);
        let learning = Arc::new(AtomicBool::new(arbiter.ensemble_learning()));
        let hosted = arbiter.hosts_teacher();
        let (thread_run, thread_learning) = (run_id.clone(), learning.clone());
        thread::spawn("ts2c-arbiter", move || {
            serve(arbiter, rx, &thread_run, &thread_learning);
        })?;
        Ok(Self {
            tx,
            run_id,
            limits,
            timeout,
            refusals: Arc::default(),
            external: None,
            runtime: tokio::runtime::Handle::try_current().ok(),
            learning,
            hosted,
            outside: Arc::new(tokio::sync::Semaphore::new(OUTSIDE_SHARE)),
        })
    }

    /// Asks the teacher connected to `link` for queries that carry no teacher
    /// action, as `config` says. While none is connected, a hosted teacher
    /// answers (that is no fallback); without one, the fallback drives.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the fallback has the wrong length or leaves [-1, 1].
    pub fn with_external_teacher(
        mut self,
        link: TeacherLink,
        config: ExternalTeacherConfig,
    ) -> Result<Self> {
        if let Some(f) = &config.fallback
            && (f.len() != self.limits.act_dim || f.iter().any(|a| !a.is_finite() || a.abs() > 1.0))
        {
            return Err(ServiceError::InvalidArgument(format!(
                "fallback action {f:?} must have {} values in [-1, 1]",
                self.limits.act_dim
            )));
        }
        self.external = Some((link, config));
        Ok(self)
    }

    /// The external teacher's link, when one is configured.
    pub fn teacher_link(&self) -> Option<&TeacherLink> {
        self.external.as_ref().map(|(link, _)| link)
    }

    /// Requests waiting in the arbiter's queue (of [`QUEUE_DEPTH`]), for operators.
    pub fn queue_depth(&self) -> usize {
        self.tx.max_capacity() - self.tx.capacity()
    }

    /// Run id served.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// What a query must fit.
    pub fn limits(&self) -> Limits {
        self.limits
    }

    /// Refused requests (the wire layer counts them here).
    pub fn refusals(&self) -> &Refusals {
        &self.refusals
    }

    /// Feeds transitions to the ensemble's store (it trains on them during warmup).
    ///
    /// # Errors
    /// [`ServiceError::DeadlineExceeded`] when the queue stays full; [`ServiceError::Unavailable`] after shutdown.
    ///
    /// # Cancel safety
    /// Cancel safe: nothing is queued unless the send completes.
    pub async fn observe(&self, batch: Vec<OwnedTransition>) -> Result<()> {
        thread::send(&self.tx, Job::Observe(batch), self.timeout, "arbiter").await
    }

    /// Writes the arbiter's checkpoint into `dir` (see [`Arbiter`]'s [`RoleCheckpoint`]), between two jobs.
    ///
    /// # Errors
    /// I/O errors; [`ServiceError::DeadlineExceeded`] or [`ServiceError::Unavailable`].
    ///
    /// # Cancel safety
    /// Cancelling drops the answer; the checkpoint may still be written.
    pub async fn checkpoint(&self, dir: &Path) -> Result<()> {
        let (tx, rx) = oneshot::channel();
        self.call(Job::Checkpoint(dir.into(), tx), rx).await?
    }

    /// Counters, refusals and the external teacher's counters.
    ///
    /// # Errors
    /// [`ServiceError::DeadlineExceeded`] or [`ServiceError::Unavailable`].
    ///
    /// # Cancel safety
    /// Cancel safe.
    pub async fn status(&self) -> Result<ArbiterStatus> {
        let (tx, rx) = oneshot::channel();
        let counters = self.call(Job::Counters(tx), rx).await?;
        let load = |c: &std::sync::atomic::AtomicU64| c.load(Ordering::Relaxed);
        Ok(ArbiterStatus {
            counters,
            refused_invalid_argument: load(&self.refusals.invalid_argument),
            refused_resource_exhausted: load(&self.refusals.resource_exhausted),
            refused_not_found: load(&self.refusals.not_found),
            teacher: self
                .teacher_link()
                .map(TeacherLink::counters)
                .unwrap_or_default(),
        })
    }

    /// Whether the ensemble still learns from observed transitions: until it
    /// has been fed the warmup's (unless `train_after_warmup`); after that front
    /// ends need not send them.
    pub fn ensemble_learning(&self) -> bool {
        self.learning.load(Ordering::Relaxed)
    }

    /// Queues `job` and waits for its answer on `rx`, each within the timeout.
    async fn call<T>(&self, job: Job, rx: oneshot::Receiver<T>) -> Result<T> {
        thread::call(&self.tx, job, rx, self.timeout, "arbiter").await
    }

    /// Decides `q` and calls `reply` with the answer, without waiting: the
    /// arbiter thread calls it right after deciding (no async hop; zenoh replies
    /// this way). A full queue ([`ServiceError::ResourceExhausted`]) and a
    /// stopped arbiter call `reply` at once with the error. A batch that needs
    /// the external teacher goes through [`ArbiterHandle::decide`] on a task.
    /// One still queued after this handle's timeout is dropped undecided (its
    /// asker, waiting as long, has given up and asks again), as a gone caller's is.
    pub fn decide_then(&self, q: DecideQuery, reply: ReplyFn) {
        if self.asks_external(&q) {
            let handle = self.clone();
            match self
                .runtime
                .clone()
                .or_else(|| tokio::runtime::Handle::try_current().ok())
            {
                Some(rt) => {
                    rt.spawn(async move { reply(handle.decide(q).await) });
                }
                None => reply(Err(ServiceError::Unavailable(
                    "no runtime to ask the external teacher from".into(),
                ))),
            }
            return;
        }
        // The asker (a sim worker's zenoh query) waits as long as this handle's callers.
        let reply = Reply::Call {
            reply,
            expires: Instant::now() + self.timeout,
        };
        let job = Job::Decide(Box::new(q), reply, Lane::Run);
        let refused = match self.tx.try_send(job) {
            Ok(()) => return,
            Err(mpsc::error::TrySendError::Full(job)) => (
                job,
                ServiceError::ResourceExhausted(format!(
                    "arbiter queue full ({QUEUE_DEPTH} requests)"
                )),
            ),
            Err(mpsc::error::TrySendError::Closed(job)) => {
                (job, ServiceError::Unavailable("arbiter stopped".into()))
            }
        };
        if let (Job::Decide(_, reply, _), e) = refused {
            reply.send(Err(e));
        }
    }

    /// Decides a checked query, asking the external teacher first where it must.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when no teacher answers for a state;
    /// [`ServiceError::DeadlineExceeded`] when the queue or the arbiter does not
    /// answer within the timeout; [`ServiceError::Unavailable`] when the arbiter thread is gone.
    ///
    /// # Cancel safety
    /// Cancelling drops the reply; the arbiter still decides the batch.
    pub async fn decide(&self, q: DecideQuery) -> Result<DecideOutcome> {
        self.decide_in(q, Lane::Run).await
    }

    /// Decides a query from outside the run (not one of its env steps): served
    /// after the run's own decisions, at most [`OUTSIDE_SHARE`] at a time.
    ///
    /// # Errors
    /// [`ServiceError::ResourceExhausted`] at once when [`OUTSIDE_SHARE`] outside
    /// calls are in flight; otherwise as [`ArbiterHandle::decide`].
    ///
    /// # Cancel safety
    /// As [`ArbiterHandle::decide`].
    pub async fn decide_outside(&self, q: DecideQuery) -> Result<DecideOutcome> {
        let Ok(_permit) = self.outside.try_acquire() else {
            return Err(ServiceError::ResourceExhausted(format!(
                "arbiter busy: {OUTSIDE_SHARE} outside Decide calls in flight (the run's own \
                 envs go first); retry later"
            )));
        };
        self.decide_in(q, Lane::Outside).await
    }

    async fn decide_in(&self, mut q: DecideQuery, lane: Lane) -> Result<DecideOutcome> {
        if let Some((link, cfg)) = &self.external
            && self.asks_external(&q)
        {
            let ask = TeacherAsk {
                query_id: 0,
                obs: q.obs.clone(),
                batch: q.batch,
                deadline: cfg.deadline,
                worker_id: q.source.clone(),
                env_ids: q.env_ids.clone(),
            };
            let answer = link.ask(ask, self.limits.act_dim).await;
            self.take_answer(&mut q, answer, cfg);
        }
        let (tx, rx) = oneshot::channel();
        self.call(Job::Decide(Box::new(q), Reply::Waiting(tx), lane), rx)
            .await?
    }
}

impl ArbiterHandle {
    /// Whether `q` goes to the external teacher: one is connected (it answers
    /// before the teacher that runs with the envs or in the arbiter), or
    /// nobody else can answer.
    fn asks_external(&self, q: &DecideQuery) -> bool {
        self.external.as_ref().is_some_and(|(link, _)| {
            link.connected() || (q.teacher_action.is_none() && !self.hosted)
        })
    }

    /// Puts the external teacher's answer into `q`. Where it abstains (a
    /// teacher of some envs only), or when it is late or gone, the teacher
    /// actions the query brought stand, else the hosted teacher's; with
    /// neither, the fallback drives.
    fn take_answer(
        &self,
        q: &mut DecideQuery,
        answer: Option<TeacherAnswer>,
        cfg: &ExternalTeacherConfig,
    ) {
        let ad = self.limits.act_dim;
        let Some(answer) = answer else {
            // Late or gone: counted as the fallback driving wherever the teacher drives.
            q.fallback = true;
            if q.teacher_action.is_none() {
                q.teacher_action = cfg.fallback.as_ref().map(|f| f.repeat(q.batch));
            }
            return;
        };
        let answered: Vec<bool> = (0..q.batch).map(|i| answer.answers(i)).collect();
        if answer.human {
            q.human.clone_from(&answered);
        }
        if answer.takeover.iter().any(|t| *t) {
            q.forced = (0..q.batch)
                .map(|i| answered[i] && answer.takeover.get(i).copied().unwrap_or(false))
                .collect();
        }
        if answered.iter().all(|a| *a) {
            q.teacher_action = Some(answer.action);
            q.teacher_given.clear();
            return;
        }
        match &mut q.teacher_action {
            // The envs' own teacher answers where the external one abstains.
            Some(own) => copy_rows_where(own, &answer.action, ad, &answered),
            // The hosted teacher does (the arbiter thread fills those states).
            None if self.hosted => {
                q.teacher_action = Some(answer.action);
                q.teacher_given = answered;
            }
            None => {
                let fallback = cfg.fallback.clone().unwrap_or_else(|| vec![0.0; ad]);
                let mut actions = answer.action;
                for (i, _) in answered.iter().enumerate().filter(|(_, a)| !**a) {
                    actions[i * ad..(i + 1) * ad].copy_from_slice(&fallback);
                }
                q.fallback = true;
                q.teacher_action = Some(actions);
            }
        }
    }
}

/// The next job for the arbiter thread: the first of the run's own jobs queued
/// now; else the oldest outside decision held back; else the next to arrive.
/// Outside decisions found on the way are held in `outside` (at most
/// [`OUTSIDE_SHARE`]: their callers hold permits). `None` once every handle is gone.
fn next_job(rx: &mut mpsc::Receiver<Job>, outside: &mut VecDeque<Job>) -> Option<Job> {
    loop {
        match rx.try_recv() {
            Ok(job @ Job::Decide(_, _, Lane::Outside)) => outside.push_back(job),
            Ok(job) => return Some(job),
            Err(mpsc::error::TryRecvError::Empty) => break,
            Err(mpsc::error::TryRecvError::Disconnected) => return outside.pop_front(),
        }
    }
    outside.pop_front().or_else(|| rx.blocking_recv())
}

/// The arbiter thread: serves jobs until every handle is gone, the run's own first.
fn serve(mut arbiter: Arbiter, mut rx: mpsc::Receiver<Job>, run: &str, learning: &AtomicBool) {
    let mut outside = VecDeque::with_capacity(OUTSIDE_SHARE);
    while let Some(job) = next_job(&mut rx, &mut outside) {
        match job {
            Job::Decide(q, reply, _) if reply.abandoned() => {
                tracing::debug!(run = %run, items = q.batch, "a decision whose caller gave up is not made");
            }
            Job::Decide(q, reply, lane) => {
                let span = tracing::debug_span!("decide", run = %run, items = q.batch, outside = lane == Lane::Outside);
                let _enter = span.enter();
                let warmup = arbiter.in_warmup();
                let outcome = arbiter.decide(&q).map(|decisions| DecideOutcome {
                    decisions,
                    warmup,
                    ensemble_updates: arbiter.counters().ensemble_updates,
                    thresholds: arbiter.thresholds(),
                });
                reply.send(outcome);
            }
            Job::Checkpoint(dir, reply) => {
                let _ = reply.send(arbiter.save(&dir));
            }
            Job::Counters(reply) => {
                let _ = reply.send(arbiter.counters());
            }
            Job::Observe(batch) => {
                for t in &batch {
                    if let Err(e) = arbiter.observe(&t.as_transition()) {
                        tracing::warn!(error = %e, "transition refused by the arbiter");
                    }
                }
            }
        }
        learning.store(arbiter.ensemble_learning(), Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::roles::arbiter::ArbiterConfig;

    fn query() -> DecideQuery {
        DecideQuery {
            batch: 1,
            obs: vec![0.1, -0.2, 0.3],
            student_action: vec![0.5],
            episode_step: vec![0],
            teacher_action: Some(vec![-0.5]),
            env_steps: true,
            ..DecideQuery::default()
        }
    }

    #[test]
    fn a_decision_whose_caller_gave_up_is_not_made() {
        let arbiter = Arbiter::new(
            ArbiterConfig {
                run_id: "gone".into(),
                obs_dim: 3,
                act_dim: 1,
                warmup_steps: 100,
                ..ArbiterConfig::default()
            },
            None,
        )
        .unwrap();
        let (jobs, queue) = mpsc::channel(8);
        // The first caller timed out (its receiver is gone), and so did the
        // second (a zenoh query past its asker's timeout); the third waits.
        let (gone, _) = oneshot::channel();
        let (waiting, answer) = oneshot::channel();
        let (counters_tx, counters) = oneshot::channel();
        let expired = Reply::Call {
            reply: Box::new(|_| panic!("an expired query is not answered")),
            expires: Instant::now(),
        };
        for job in [
            Job::Decide(Box::new(query()), Reply::Waiting(gone), Lane::Run),
            Job::Decide(Box::new(query()), expired, Lane::Run),
            Job::Decide(Box::new(query()), Reply::Waiting(waiting), Lane::Run),
            Job::Counters(counters_tx),
        ] {
            assert!(jobs.try_send(job).is_ok());
        }
        drop(jobs);
        serve(arbiter, queue, "gone", &AtomicBool::new(true));
        assert!(answer.blocking_recv().unwrap().is_ok());
        let c = counters.blocking_recv().unwrap();
        assert_eq!(
            (c.decided, c.env_steps),
            (1, 1),
            "the abandoned state is not counted"
        );
    }
}
