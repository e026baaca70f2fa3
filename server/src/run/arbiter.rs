//! The arbiter's loop in a run: serves the decide queryable, feeds the
//! transitions the learner stored to the ensemble while it learns, checkpoints
//! every [`CHECKPOINT_PERIOD`] and on the way out, and stops when the learner
//! reports the run finished.

use std::path::Path;
use std::time::Duration;

use ts2c_proto::v1 as pb;

use crate::error::Result;
use crate::service::ArbiterHandle;
use crate::wire;
use crate::zenoh::pubsub::{SAMPLE_QUEUE, decode, subscribe_all, subscribe_latest};
use crate::zenoh::{Keys, serve_decide};

/// How often the arbiter checkpoints its ensemble and counters.
pub const CHECKPOINT_PERIOD: Duration = Duration::from_secs(60);

/// Serves the arbiter's side of a run until `shutdown` resolves or the
/// learner reports the run finished, then checkpoints into `checkpoint_dir`.
///
/// # Errors
/// [`crate::ServiceError::Transport`] when a key cannot be declared; checkpoint errors.
///
/// # Cancel safety
/// Not cancel safe: resolve `shutdown` to undeclare cleanly and checkpoint.
pub async fn serve_arbiter(
    session: &zenoh::Session,
    handle: ArbiterHandle,
    checkpoint_dir: &Path,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<()> {
    let keys = Keys::new(handle.run_id());
    let stored = subscribe_all(session, &keys.stored(), SAMPLE_QUEUE).await?;
    let status = subscribe_latest(session, &keys.learner_status()).await?;
    let (stop_decide, decide_stopped) = tokio::sync::oneshot::channel::<()>();
    let decide = serve_decide(session, handle.clone(), async {
        let _ = decide_stopped.await;
    });
    tokio::pin!(decide, shutdown);
    let mut checkpoints = tokio::time::interval(CHECKPOINT_PERIOD);
    checkpoints.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    checkpoints.reset();
    let result = loop {
        tokio::select! {
            r = &mut decide => break r,
            () = &mut shutdown => break Ok(()),
            _ = checkpoints.tick() => {
                if let Err(e) = handle.checkpoint(checkpoint_dir).await {
                    break Err(e);
                }
            }
            sample = stored.recv_async() => {
                let Ok(sample) = sample else { break Ok(()) };
                // After warmup the ensemble no longer learns: nothing to decode or queue.
                if handle.ensemble_learning()
                    && let Err(e) = observe(&handle, &sample).await
                {
                    tracing::warn!(error = %e, "stored transitions not observed by the arbiter");
                }
            }
            sample = status.recv_async() => {
                let Ok(sample) = sample else { break Ok(()) };
                if decode::<pb::LearnerStats>(&sample, "LearnerStats").is_ok_and(|s| s.finished) {
                    tracing::info!("the learner reports the run finished");
                    break Ok(());
                }
            }
        }
    };
    let _ = stop_decide.send(());
    decide.await?;
    let saved = handle.checkpoint(checkpoint_dir).await;
    if saved.is_ok() {
        tracing::info!(dir = %checkpoint_dir.display(), "arbiter checkpoint");
    }
    result.and(saved)
}

/// Feeds one `stored` sample to the ensemble.
async fn observe(handle: &ArbiterHandle, sample: &zenoh::sample::Sample) -> Result<()> {
    let req: pb::PushTransitionsRequest = decode(sample, "PushTransitionsRequest")?;
    let limits = crate::service::Limits {
        max_batch: usize::MAX,
        ..handle.limits()
    };
    let batch = wire::transitions::transitions(&req, handle.run_id(), limits)?;
    handle.observe(batch).await
}
