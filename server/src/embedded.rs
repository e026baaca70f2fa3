//! The embedded run (`ts2c train`): arbiter, learner, workers and recorder in
//! one process on one zenoh session, so the code path is the distributed one;
//! gRPC on 127.0.0.1 for remote clients and external teachers.

use std::time::Duration;

use crate::config::{ARBITER_TIMEOUT, LEARNER_TIMEOUT};
use crate::error::{Result, ServiceError};
use crate::learner_service::LearnerHandle;
use crate::service::ArbiterHandle;
use crate::{bus, recorder, zenoh_io};

pub use crate::config::{Task, TrainConfig};
pub use crate::recorder::{Progress, RunReport, Score};

/// The result of a role's task; a cancelled task (an aborted worker) is no error.
fn joined<T>(r: std::result::Result<Result<T>, tokio::task::JoinError>) -> Result<()> {
    match r {
        Ok(r) => r.map(|_| ()),
        Err(e) if e.is_cancelled() => Ok(()),
        Err(e) => Err(ServiceError::Transport(format!("role task: {e}"))),
    }
}

/// Runs all roles in this process until the learner has `total_steps` and has
/// trained on them, writing the run directory, or until `shutdown` resolves
/// (then the learner writes its checkpoint). With `resume`, the learner
/// continues from the run's checkpoint when there is one.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for a bad config; the first error of any role.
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
    let session = zenoh_io::open_session(&[], &[]).await?;
    let mut arbiter = cfg.arbiter()?;
    let arbiter_ckpt = cfg.arbiter_checkpoint_dir();
    if resume && arbiter.restore_if_present(&arbiter_ckpt)? {
        progress(Progress::Line(&format!(
            "resumed the arbiter from {} ({} states decided)",
            arbiter_ckpt.display(),
            arbiter.counters().decided
        )));
    }
    let arbiter = ArbiterHandle::spawn(arbiter, ARBITER_TIMEOUT);
    let mut learner = cfg.learner()?;
    let ckpt = cfg.learner_checkpoint_dir();
    let resumed = resume && learner.restore_if_present(&ckpt)?;
    if resumed {
        progress(Progress::Line(&format!(
            "resumed the learner from {} ({} env steps)",
            ckpt.display(),
            learner.counters().accepted
        )));
    }
    let learner = LearnerHandle::spawn(learner, LEARNER_TIMEOUT);
    let (stop_tx, stop) = crate::stop::stop_signal();

    let grpc = if cfg.grpc.is_empty() {
        None
    } else {
        let addr: std::net::SocketAddr = cfg.grpc.parse().map_err(|e| {
            ServiceError::InvalidArgument(format!("grpc address {:?}: {e}", cfg.grpc))
        })?;
        let (listener, local) = crate::grpc::bind(addr).await?;
        progress(Progress::Line(&format!(
            "gRPC arbiter and learner on {local}"
        )));
        let services = crate::grpc::Services {
            arbiter: Some(arbiter.clone()),
            learner: Some(learner.clone()),
            teacher: None,
        };
        Some(tokio::spawn(crate::grpc::serve(
            services,
            listener,
            stop.clone().wait(),
        )))
    };
    let arbiter_task = {
        let (s, stop) = (session.clone(), stop.clone());
        tokio::spawn(
            async move { bus::serve_arbiter(&s, arbiter, &arbiter_ckpt, stop.wait()).await },
        )
    };
    let learner_task = {
        let (s, stop, c) = (session.clone(), stop.clone(), cfg.clone());
        tokio::spawn(async move { bus::serve_learner(&s, learner, &c, stop.wait()).await })
    };
    let worker_tasks: Vec<_> = (0..cfg.workers)
        .map(|i| {
            let (s, c) = (session.clone(), cfg.clone());
            tokio::spawn(async move { bus::run_worker(&s, &c, i).await })
        })
        .collect();
    let recorded = tokio::select! {
        r = recorder::run_recorder(&session, cfg, resumed, &mut progress) => r,
        () = shutdown => Err(ServiceError::Unavailable(format!(
            "interrupted; the learner checkpoints into {}",
            ckpt.display()
        ))),
    };

    stop_tx.stop();
    let mut first_error = recorded.as_ref().err().map(ToString::to_string);
    for w in worker_tasks {
        if recorded.is_err() {
            w.abort();
        }
        match tokio::time::timeout(Duration::from_secs(30), w).await {
            Ok(r) => {
                if let Err(e) = joined(r) {
                    first_error.get_or_insert(format!("worker: {e}"));
                }
            }
            Err(_) => {
                first_error.get_or_insert("a worker did not stop within 30 s".into());
            }
        }
    }
    for (name, task) in [("arbiter", arbiter_task), ("learner", learner_task)] {
        if let Err(e) = joined(task.await) {
            first_error.get_or_insert(format!("{name}: {e}"));
        }
    }
    if let Some(task) = grpc {
        let _ = task.await;
    }
    let _ = session.close().await;
    match (recorded, first_error) {
        (Ok(report), None) => Ok(report),
        (Err(e), _) => Err(e),
        (Ok(_), Some(e)) => Err(ServiceError::Transport(e)),
    }
}
