//! The embedded run (`ts2c train`): arbiter, learner, workers and recorder in
//! one process on one zenoh session, so the code path is the distributed one;
//! gRPC on 127.0.0.1 (arbiter, learner, `Teacher.Connect`) for remote clients
//! and external teachers.

use std::time::Duration;

use super::assembly::{self, RoleTask, joined};
use super::config::{Method, TrainConfig};
use super::recorder::{self, Progress};
use super::report::RunReport;
use crate::error::{Result, ServiceError};
use crate::grpc::Services;
use crate::roles::worker::WorkerCounters;
use crate::service::EvalDue;
use crate::zenoh::open_session;

/// How long a worker may take to stop once the run is over.
const WORKER_STOP_WAIT: Duration = Duration::from_secs(30);
/// How long the end of a run waits for its web page to write its recordings.
const WEB_FINISH: Duration = Duration::from_secs(10);

/// Runs all roles in this process until the learner has `total_steps` and has
/// trained on them, writing the run directory, or until `shutdown` resolves
/// (then the learner and the arbiter write their checkpoints). With `resume`,
/// both continue from the run's checkpoints when there are some; without it,
/// a run directory that already holds a run is refused.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for a bad config or an occupied run
/// directory; the first error of any role.
///
/// # Cancel safety
/// Cancelling stops the run; what the recorder and the last checkpoint wrote remains.
pub async fn train(
    cfg: &TrainConfig,
    resume: bool,
    shutdown: impl std::future::Future<Output = ()>,
    mut progress: impl FnMut(Progress<'_>),
) -> Result<RunReport> {
    cfg.validate()?;
    if cfg.method != Method::Guarded {
        return unguarded(cfg, resume, shutdown, progress).await;
    }
    let session = open_session(&[], &[]).await?;
    let (stop_all, stop) = crate::stop::stop_signal();
    let arbiter = assembly::start_arbiter(&session, cfg, resume, &stop, &mut progress)?;
    let learner = assembly::start_learner(&session, cfg, resume, &stop, &mut progress)?;
    let mut env_sessions = None;
    let grpc = match assembly::grpc_address(cfg)? {
        None => None,
        Some(addr) => {
            let env =
                super::remote_envs::start(&session, cfg, arbiter.handle.clone(), &stop).await?;
            env_sessions = Some(env.clone());
            let services = Services {
                learner: Some(learner.handle.clone()),
                env: Some(env),
                ..Services::arbiter(arbiter.handle.clone())
            };
            let (local, task) = assembly::start_grpc(addr, services, cfg, &stop).await?;
            progress(Progress::Line(&format!(
                "gRPC on {local}: Arbiter, Learner, Teacher.Connect, Env.Run"
            )));
            Some(task)
        }
    };
    if !cfg.metrics.is_empty() {
        let sources = super::prometheus::MetricsSources {
            run: cfg.name.clone(),
            arbiter: Some(arbiter.handle.clone()),
            learner: Some(learner.handle.clone()),
        };
        let (local, _task) =
            assembly::start_metrics(&cfg.metrics, &session, sources, &stop).await?;
        progress(Progress::Line(&format!(
            "metrics on http://{local}/metrics"
        )));
    }
    let mut web = None;
    if !cfg.web.is_empty() {
        let teacher = arbiter
            .handle
            .teacher_link()
            .cloned()
            .map(crate::web::teach::TeacherSlot::Local);
        let (local, task) = assembly::start_web(&cfg.web, &session, cfg, teacher, &stop).await?;
        progress(Progress::Line(&format!(
            "web page on http://{local}/ (live view, dashboard)"
        )));
        web = Some(task);
    }
    // A worker that stops with an error (after its restarts) stops a run that waits
    // for missing workers: its slot would wait for it for ever. A run that finishes
    // without them (`on_missing_worker = "finish"`) goes on to its report.
    let waits = cfg.on_missing_worker == super::config::MissingWorker::Wait;
    let (worker_failed, mut worker_failures) = tokio::sync::mpsc::channel(cfg.workers.max(1));
    let workers: Vec<_> = (0..cfg.workers)
        .map(|i| assembly::start_worker(&session, cfg, i, waits.then(|| worker_failed.clone())))
        .collect();
    drop(worker_failed);
    // The learner's loop ends only when told to: if it ends first, it failed (a full
    // disk, a failed update), and the run stops with its error instead of waiting.
    let mut learner_task = learner.task;
    let mut learner_failed = false;
    let recorded = tokio::select! {
        r = recorder::run_recorder(&session, cfg, learner.resumed, &mut progress) => r,
        e = assembly::stopped_early(&mut learner_task, "learner") => {
            learner_failed = true;
            Err(e)
        }
        Some(e) = worker_failures.recv() => Err(ServiceError::Unavailable(format!(
            "the run stops: {e}"
        ))),
        () = shutdown => Err(ServiceError::Unavailable(format!(
            "interrupted; the learner checkpoints into {}",
            cfg.learner_checkpoint_dir().display()
        ))),
    };
    // A remote task's clients learn from their next answer that the run is
    // finished; the ones still stepping it get that answer before the server goes.
    if let (Some(env), Ok(_)) = (&env_sessions, &recorded) {
        env.set_eval(EvalDue {
            run_finished: true,
            ..EvalDue::default()
        });
        // The recorder is this process's: its word is in already.
        env.serve_to_the_end(std::future::pending()).await;
    }
    stop_all.stop();
    let learner_task = (!learner_failed).then_some(learner_task);
    let first_error =
        join_roles(workers, arbiter.task, learner_task, grpc, recorded.is_err()).await;
    // The page's server writes the episodes being watched as it stops (a page
    // left open keeps its socket: the wait is bounded).
    if let Some(web) = web
        && tokio::time::timeout(WEB_FINISH, web).await.is_err()
    {
        tracing::warn!("the web page did not stop within {WEB_FINISH:?}");
    }
    let _ = session.close().await;
    match (recorded, first_error) {
        (Ok(report), None) => Ok(report),
        (Err(e), _) => Err(e),
        (Ok(_), Some(e)) => Err(ServiceError::Internal(e)),
    }
}

/// Progress of a run on another thread.
enum OwnedProgress {
    Steps(u64, u64),
    Line(String),
}

/// A method without a guard ([`super::baseline`]) on a blocking thread; its
/// progress comes back here, and `shutdown` asks it to stop at its next evaluation.
async fn unguarded(
    cfg: &TrainConfig,
    resume: bool,
    shutdown: impl std::future::Future<Output = ()>,
    mut progress: impl FnMut(Progress<'_>),
) -> Result<RunReport> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (tx, mut rx) = tokio::sync::mpsc::channel(64);
    let (cfg, flag) = (cfg.clone(), stop.clone());
    let mut run = tokio::task::spawn_blocking(move || {
        super::baseline::train_unguarded(&cfg, resume, &flag, &mut |p| {
            // Steps are frequent and only for display: dropped when the queue is full;
            // lines wait for room (a closed queue means the run is being dropped).
            let _ = match p {
                Progress::Steps(done, total) => tx
                    .try_send(OwnedProgress::Steps(done, total))
                    .map_err(|_| ()),
                Progress::Line(l) => tx
                    .blocking_send(OwnedProgress::Line(l.to_string()))
                    .map_err(|_| ()),
            };
        })
    });
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            joined = &mut run => {
                while let Ok(p) = rx.try_recv() {
                    show(&mut progress, p);
                }
                return joined.map_err(|e| ServiceError::Internal(e.to_string()))?;
            }
            Some(p) = rx.recv() => show(&mut progress, p),
            () = &mut shutdown, if !stop.load(std::sync::atomic::Ordering::Relaxed) => {
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
                progress(Progress::Line("stopping at the next evaluation"));
            }
        }
    }
}

fn show(progress: &mut impl FnMut(Progress<'_>), p: OwnedProgress) {
    match p {
        OwnedProgress::Steps(done, total) => progress(Progress::Steps(done, total)),
        OwnedProgress::Line(l) => progress(Progress::Line(&l)),
    }
}

/// Waits for every role of the run to stop (aborting the workers when the run
/// failed); returns the first error any of them reported.
async fn join_roles(
    workers: Vec<RoleTask<WorkerCounters>>,
    arbiter: RoleTask,
    learner: Option<RoleTask>,
    grpc: Option<RoleTask>,
    failed: bool,
) -> Option<String> {
    let mut first_error = None;
    for w in workers {
        if failed {
            w.abort();
        }
        let stopped = tokio::time::timeout(WORKER_STOP_WAIT, joined(w)).await;
        let error = match stopped {
            Ok(r) => r.err().map(|e| format!("worker: {e}")),
            Err(_) => Some(format!("a worker did not stop within {WORKER_STOP_WAIT:?}")),
        };
        if let Some(e) = error {
            first_error.get_or_insert(e);
        }
    }
    for (name, task) in [("arbiter", Some(arbiter)), ("learner", learner)] {
        let Some(task) = task else { continue };
        if let Err(e) = joined(task).await {
            first_error.get_or_insert(format!("{name}: {e}"));
        }
    }
    if let Some(task) = grpc {
        let _ = joined(task).await;
    }
    first_error
}
