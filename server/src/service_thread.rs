//! How front ends ask a service thread (the arbiter's, the learner's): a job on
//! a bounded queue and an answer on a oneshot, each waited for at most a timeout.

use std::time::Duration;

use tokio::sync::{mpsc, oneshot};

use crate::error::{Result, ServiceError};

/// Queues `job` for the thread serving `who` and waits for its answer on `reply`.
///
/// # Errors
/// [`ServiceError::DeadlineExceeded`] when the queue stays full or the answer is late;
/// [`ServiceError::Unavailable`] when the thread is gone.
///
/// # Cancel safety
/// Cancelling drops the answer; a queued job still runs.
pub(crate) async fn call<J, T>(
    queue: &mpsc::Sender<J>,
    job: J,
    reply: oneshot::Receiver<T>,
    timeout: Duration,
    who: &str,
) -> Result<T> {
    match tokio::time::timeout(timeout, queue.send(job)).await {
        Err(_) => return Err(ServiceError::DeadlineExceeded(format!("{who} queue full"))),
        Ok(Err(_)) => return Err(ServiceError::Unavailable(format!("{who} stopped"))),
        Ok(Ok(())) => {}
    }
    match tokio::time::timeout(timeout, reply).await {
        Err(_) => Err(ServiceError::DeadlineExceeded(format!(
            "{who} did not answer in time"
        ))),
        Ok(Err(_)) => Err(ServiceError::Unavailable(format!("{who} stopped"))),
        Ok(Ok(v)) => Ok(v),
    }
}
