//! The one assembly of a run's roles: build each role from the config,
//! restore it from its checkpoint, put it on its thread, expose it (zenoh
//! loop, gRPC) and hand back what to wait for. `ts2c train` starts every role
//! here in one process; `ts2c arbiter|learner|worker` start one each.

use std::collections::BTreeSet;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use super::config::{ARBITER_TIMEOUT, LEARNER_TIMEOUT, TrainConfig};
use super::dir_lock;
use super::learner::STORED_QUEUE;
use super::recorder::{Progress, check_fresh_run_dir};
use crate::error::{Result, ServiceError};
use crate::grpc::{self, Services};
use crate::roles::checkpoint::{self, RoleCheckpoint};
use crate::roles::learner::Learner;
use crate::roles::worker::WorkerCounters;
use crate::service::{
    AckJournal, ArbiterHandle, LearnerHandle, Replayed, TeacherLink, learner_limits,
};
use crate::stop::Stop;

/// A role's loop, running on the runtime.
pub type RoleTask<T = ()> = JoinHandle<Result<T>>;

/// The arbiter, started: its handle (for gRPC) and its zenoh loop.
pub struct ArbiterRole {
    /// The service handle.
    pub handle: ArbiterHandle,
    /// The loop serving `decide` and the stored transitions, until `stop`.
    pub task: RoleTask,
}

/// The learner, started.
pub struct LearnerRole {
    /// The service handle.
    pub handle: LearnerHandle,
    /// The loop storing, acking and publishing, until `stop`.
    pub task: RoleTask,
    /// It continued from its checkpoint.
    pub resumed: bool,
}

/// Builds the arbiter of `cfg` (restored from its checkpoint when `resume` and
/// one is there), with a [`TeacherLink`] external teachers can dial into, and
/// starts its loop on `session`.
///
/// # Errors
/// Config and checkpoint errors; a checkpoint directory another process holds;
/// thread start failures.
pub fn start_arbiter(
    session: &zenoh::Session,
    cfg: &TrainConfig,
    resume: bool,
    stop: &Stop,
    progress: &mut impl FnMut(Progress<'_>),
) -> Result<ArbiterRole> {
    let mut arbiter = cfg.arbiter()?;
    let dir = cfg.arbiter_checkpoint_dir();
    dir_lock::hold(&dir, "arbiter")?;
    checkpoint::check_writable(&dir)?;
    if resume && arbiter.restore_if_present(&dir)? {
        let c = arbiter.counters();
        progress(Progress::Line(&format!(
            "resumed the arbiter from {} ({} states decided, {} ensemble updates)",
            dir.display(),
            c.decided,
            c.ensemble_updates
        )));
    }
    let handle = ArbiterHandle::spawn(arbiter, ARBITER_TIMEOUT)?
        .with_external_teacher(TeacherLink::default(), cfg.external_teacher())?;
    let task = {
        let (session, handle, stop) = (session.clone(), handle.clone(), stop.clone());
        tokio::spawn(async move {
            super::arbiter::serve_arbiter(&session, handle, &dir, stop.wait()).await
        })
    };
    Ok(ArbiterRole { handle, task })
}

/// Builds the learner of `cfg` (restored from its checkpoint when `resume` and
/// one is there; a fresh learner refuses a run directory that holds a run) and
/// starts its loop on `session`.
///
/// # Errors
/// Config and checkpoint errors; an occupied run directory (one holding a run, or
/// one another process's learner holds); thread start failures.
pub fn start_learner(
    session: &zenoh::Session,
    cfg: &TrainConfig,
    resume: bool,
    stop: &Stop,
    progress: &mut impl FnMut(Progress<'_>),
) -> Result<LearnerRole> {
    let mut learner = cfg.learner()?;
    let dir = cfg.learner_checkpoint_dir();
    dir_lock::hold(&dir, "learner")?;
    checkpoint::check_writable(&dir)?;
    let restored = resume && learner.restore_if_present(&dir)?;
    let (mut journal, replayed) =
        AckJournal::open(&dir, &cfg.name, learner_limits(learner.config()))?;
    if !resume {
        // A fresh run: nothing acknowledged before counts.
        journal.clear()?;
    }
    let resumed = resume && (restored || !replayed.batches.is_empty());
    if resumed {
        let again = replay_journal(&mut learner, replayed, journal.path())?;
        let c = learner.counters();
        let from = if restored {
            format!("resumed the learner from {}", dir.display())
        } else {
            format!("resumed the learner from its journal in {}", dir.display())
        };
        progress(Progress::Line(&format!(
            "{from} ({} env steps, {} updates; {again} acknowledged transitions stored again from {})",
            c.accepted,
            c.updates,
            journal.path().display()
        )));
    } else if resume && cfg.run_dir().join("metrics.csv").exists() {
        return Err(ServiceError::InvalidArgument(format!(
            "{} holds a run but no learner checkpoint in {}: nothing to resume from; \
             move it away to start afresh",
            cfg.run_dir().display(),
            dir.display()
        )));
    } else {
        check_fresh_run_dir(&cfg.run_dir())?;
    }
    let (stored_tx, stored_rx) = mpsc::channel(STORED_QUEUE);
    let handle = LearnerHandle::spawn(learner, LEARNER_TIMEOUT, Some(stored_tx), Some(journal))?;
    let task = {
        let (session, handle, stop, cfg) =
            (session.clone(), handle.clone(), stop.clone(), cfg.clone());
        tokio::spawn(async move {
            super::learner::serve_learner(&session, handle, stored_rx, &cfg, stop.wait()).await
        })
    };
    Ok(LearnerRole {
        handle,
        task,
        resumed,
    })
}

/// Stores again what the journal holds (what the checkpoint already has is
/// dropped by its seqs); returns how many transitions were new.
fn replay_journal(
    learner: &mut Learner,
    replayed: Replayed,
    path: &std::path::Path,
) -> Result<u64> {
    if replayed.torn_bytes > 0 {
        tracing::warn!(
            bytes = replayed.torn_bytes,
            journal = %path.display(),
            "a record cut short by a crash (never acknowledged) is dropped"
        );
    }
    let mut again = 0;
    for batch in replayed.batches {
        again += learner.push(batch)?.stored.len() as u64;
    }
    Ok(again)
}

/// Starts worker `index` of `cfg` on `session`; it runs its share of the steps,
/// started again after a transient failure ([`WORKER_RESTARTS`]: a started-again
/// worker takes only the rest of its slot's share). Its slot stays held across
/// the restarts, so no spare takes it in between. `failed`, when given, hears the
/// error (or panic) it stops with in the end, so that a run does not wait for it.
pub fn start_worker(
    session: &zenoh::Session,
    cfg: &TrainConfig,
    index: usize,
    failed: Option<mpsc::Sender<String>>,
) -> RoleTask<WorkerCounters> {
    let (session, cfg) = (session.clone(), cfg.clone());
    let supervised = async move {
        // Held while the worker runs: the learner sees the slot taken (and free when we die).
        let _slot = super::slots::hold_slot(&session, &cfg, index).await?;
        restarted(&format!("worker {index}"), WORKER_RESTARTS, || {
            super::worker::run_worker(&session, &cfg, index)
        })
        .await
    };
    tokio::spawn(async move {
        // On a task of its own so that a panic comes back here as an error; aborting
        // this task aborts that one too.
        let inner = tokio::spawn(supervised);
        let _abort = AbortOnDrop(inner.abort_handle());
        let result = match inner.await {
            Ok(result) => result,
            Err(e) => Err(ServiceError::Internal(format!("its task: {e}"))),
        };
        if let (Err(e), Some(failed)) = (&result, failed) {
            let _ = failed.send(format!("worker {index}: {e}")).await;
        }
        result
    })
}

/// Aborts a task when dropped (its owner was aborted or is done with it).
struct AbortOnDrop(tokio::task::AbortHandle);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// How a role that failed with a transient error is started again: after
/// `first_wait`, doubling up to `max_wait`, at most `max` times in a row; an
/// incarnation that ran `healthy` or longer before it failed starts the count
/// (and the wait) afresh, so one incident in a long run does not use up another's.
#[derive(Clone, Copy, Debug)]
pub struct Restarts {
    /// Restarts in a row allowed.
    pub max: usize,
    /// How long an incarnation must have run for its failure to start a new count.
    pub healthy: Duration,
    /// The wait before the first restart of an incident.
    pub first_wait: Duration,
    /// The longest wait between restarts.
    pub max_wait: Duration,
}

/// A worker's restarts: five in a row, from one second to half a minute apart.
/// A worker that finds no peer fails after about two minutes (`PEER_WAIT`), so
/// `healthy` is longer than that: such failures count, and the worker gives up
/// after about 12 minutes.
pub const WORKER_RESTARTS: Restarts = Restarts {
    max: 5,
    healthy: Duration::from_secs(300),
    first_wait: Duration::from_secs(1),
    max_wait: Duration::from_secs(30),
};

/// Runs the role `start` makes until it ends, starting it again on a transient
/// error as `policy` allows; returns its result, or the error it last failed with.
///
/// # Errors
/// The role's error when it is not transient, or when `policy`'s restarts are spent.
pub async fn restarted<T, F, Fut>(role: &str, policy: Restarts, mut start: F) -> Result<T>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T>>,
{
    let mut restarts = 0;
    let mut wait = policy.first_wait;
    loop {
        let started = tokio::time::Instant::now();
        let error = match start().await {
            Err(e) if e.is_transient() => e,
            done => return done,
        };
        if started.elapsed() >= policy.healthy {
            restarts = 0;
            wait = policy.first_wait;
        }
        if restarts >= policy.max {
            tracing::error!(%error, restarts, "{role} failed again; giving up");
            return Err(error);
        }
        restarts += 1;
        tracing::warn!(%error, retry_in = ?wait, "{role} failed; starting it again");
        tokio::time::sleep(wait).await;
        wait = (wait * 2).min(policy.max_wait);
    }
}

/// Serves `services` over gRPC on `addr` until `stop`, with the TLS and token
/// of `cfg.security`; returns the bound address.
///
/// # Errors
/// [`ServiceError::Transport`] when `addr` cannot be bound; the security's
/// errors when its files or variable cannot be read.
pub async fn start_grpc(
    addr: SocketAddr,
    services: Services,
    cfg: &TrainConfig,
    stop: &Stop,
) -> Result<(SocketAddr, RoleTask)> {
    let security = grpc::GrpcSecurity::load(&cfg.security)?;
    let (listener, local) = grpc::bind(addr).await?;
    let stop = stop.clone();
    let task = tokio::spawn(async move {
        grpc::serve_secured(services, &security, listener, stop.wait()).await
    });
    Ok((local, task))
}

/// The gRPC address of the embedded run, when it has one (`grpc = ""`: none).
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for an address that does not parse.
pub fn grpc_address(cfg: &TrainConfig) -> Result<Option<SocketAddr>> {
    if cfg.grpc.is_empty() {
        return Ok(None);
    }
    cfg.grpc
        .parse()
        .map(Some)
        .map_err(|e| ServiceError::InvalidArgument(format!("grpc address {:?}: {e}", cfg.grpc)))
}

/// Serves `/metrics` for the roles in `sources` on `addr` (see [`super::prometheus`]).
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for an address that does not parse;
/// [`ServiceError::Transport`] when it cannot be bound.
pub async fn start_metrics(
    addr: &str,
    session: &zenoh::Session,
    sources: super::prometheus::MetricsSources,
    stop: &Stop,
) -> Result<(SocketAddr, RoleTask)> {
    let addr: SocketAddr = addr
        .parse()
        .map_err(|e| ServiceError::InvalidArgument(format!("metrics address {addr:?}: {e}")))?;
    super::prometheus::start_metrics(addr, session, sources, stop).await
}

/// Serves the web page of run `cfg` (see [`crate::web`]) on `addr` until `stop`,
/// with the arbiter's external teacher slot when this process hosts it (a
/// person at the page may teach); returns the bound address.
///
/// The task ends once `stop` fires and the page's server has written the
/// episodes its viewers were watching: await it before the process exits.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for an address that does not parse;
/// [`ServiceError::Transport`] when it cannot be bound.
pub async fn start_web(
    addr: &str,
    session: &zenoh::Session,
    cfg: &TrainConfig,
    teacher: Option<crate::web::teach::TeacherSlot>,
    stop: &Stop,
) -> Result<(SocketAddr, tokio::task::JoinHandle<()>)> {
    let addr: SocketAddr = addr
        .parse()
        .map_err(|e| ServiceError::InvalidArgument(format!("web address {addr:?}: {e}")))?;
    let (listener, local) = crate::web::bind(addr).await?;
    let (session, cfg, stop) = (session.clone(), cfg.clone(), stop.clone());
    let recordings = Some(crate::web::default_recordings(&cfg.run_dir()));
    let task = tokio::spawn(async move {
        if let Err(e) =
            crate::web::serve_web(&session, &cfg, listener, teacher, recordings, stop).await
        {
            tracing::warn!(error = %e, "the web page stopped");
        }
    });
    Ok((local, task))
}

/// How long a finished learner process stays up for workers that have not
/// reported their share done (their acks may have been lost in a network cut:
/// it acks their re-sent batches, stored already, so they can end).
pub const LINGER_FOR_WORKERS: Duration = Duration::from_secs(30);

/// The worker slots that reported their share done (`metrics`, kind `worker`,
/// `done`), heard from now on, filled by a task of its own.
///
/// # Errors
/// [`ServiceError::Transport`] when the subscriber cannot be declared.
pub async fn watch_workers_done(
    session: &zenoh::Session,
    cfg: &TrainConfig,
) -> Result<Arc<Mutex<BTreeSet<usize>>>> {
    let metrics = session
        .declare_subscriber(crate::zenoh::Keys::new(&cfg.name).metrics())
        .await
        .map_err(|e| {
            ServiceError::Transport(format!("subscribing to the workers' counters: {e}"))
        })?;
    let done = Arc::new(Mutex::new(BTreeSet::new()));
    let (heard, workers) = (done.clone(), cfg.workers);
    tokio::spawn(async move {
        while let Ok(sample) = metrics.recv_async().await {
            let Ok(m) =
                <ts2c_proto::v1::Metrics as prost::Message>::decode(&*sample.payload().to_bytes())
            else {
                continue;
            };
            if m.kind != crate::wire::metrics::KIND_WORKER
                || !crate::wire::metrics::worker_counters(&m).done
            {
                continue;
            }
            if let Some(slot) =
                (0..workers).find(|i| m.source.starts_with(&super::config::worker_slot(*i)))
                && let Ok(mut d) = heard.lock()
            {
                d.insert(slot);
            }
        }
    });
    Ok(done)
}

/// Waits until every one of `workers` slots is in `done`, or `limit`.
pub async fn linger_for_workers(done: &Mutex<BTreeSet<usize>>, workers: usize, limit: Duration) {
    let until = tokio::time::Instant::now() + limit;
    while done.lock().map_or(0, |d| d.len()) < workers && tokio::time::Instant::now() < until {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Waits for the loop of `role`, which ends only when told to stop: when it
/// ends first, it failed (a full disk, a failed update); why, as an error.
pub async fn stopped_early(task: &mut RoleTask, role: &str) -> ServiceError {
    let why = match task.await {
        Ok(Err(e)) => e.to_string(),
        Ok(Ok(())) => "its loop ended".to_string(),
        Err(e) => format!("its task: {e}"),
    };
    ServiceError::Unavailable(format!("the {role} stopped before the run's end: {why}"))
}

/// Waits for a role's task; a cancelled task (an aborted worker) is no error.
///
/// # Errors
/// The role's error; [`ServiceError::Internal`] when its task panicked.
pub async fn joined<T>(task: RoleTask<T>) -> Result<Option<T>> {
    match task.await {
        Ok(r) => r.map(Some),
        Err(e) if e.is_cancelled() => Ok(None),
        Err(e) => Err(ServiceError::Internal(format!("role task: {e}"))),
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};

    use super::*;

    const QUICK: Restarts = Restarts {
        max: 2,
        healthy: Duration::from_secs(60),
        first_wait: Duration::from_millis(1),
        max_wait: Duration::from_millis(4),
    };

    /// A role that fails with `errors[k]` on its k-th start and succeeds after.
    async fn run(
        policy: Restarts,
        errors: Vec<ServiceError>,
        lasts: Duration,
    ) -> (Result<usize>, usize) {
        let starts = AtomicUsize::new(0);
        let errors = Mutex::new(errors.into_iter());
        let result = restarted("test role", policy, || async {
            let k = starts.fetch_add(1, Ordering::SeqCst);
            tokio::time::sleep(lasts).await;
            match errors.lock().expect("not poisoned").next() {
                Some(e) => Err(e),
                None => Ok(k),
            }
        })
        .await;
        (result, starts.load(Ordering::SeqCst))
    }

    fn unavailable() -> ServiceError {
        ServiceError::Unavailable("no arbiter answered".into())
    }

    #[tokio::test]
    async fn a_role_failing_transiently_is_started_again_until_it_ends() {
        let (result, starts) = run(QUICK, vec![unavailable(), unavailable()], Duration::ZERO).await;
        assert_eq!((result.expect("it ends well"), starts), (2, 3));
    }

    #[tokio::test]
    async fn bad_input_or_a_bug_is_not_retried() {
        let bug = ServiceError::InvalidArgument("a refused batch".into());
        let (result, starts) = run(QUICK, vec![bug, unavailable()], Duration::ZERO).await;
        assert!(
            matches!(result, Err(ServiceError::InvalidArgument(_))),
            "{result:?}"
        );
        assert_eq!(starts, 1);
    }

    #[tokio::test]
    async fn restarts_in_a_row_are_limited() {
        let (result, starts) = run(
            QUICK,
            (0..5).map(|_| unavailable()).collect(),
            Duration::ZERO,
        )
        .await;
        assert!(
            matches!(result, Err(ServiceError::Unavailable(_))),
            "{result:?}"
        );
        assert_eq!(starts, 3, "the first start and two restarts");
    }

    #[tokio::test]
    async fn a_failure_after_a_healthy_run_starts_the_count_afresh() {
        let patient = Restarts {
            healthy: Duration::from_millis(5),
            ..QUICK
        };
        // Each incarnation runs 20 ms before it fails: longer than `healthy`.
        let errors = (0..5).map(|_| unavailable()).collect();
        let (result, starts) = run(patient, errors, Duration::from_millis(20)).await;
        assert_eq!((result.expect("it ends well"), starts), (5, 6));
    }
}
