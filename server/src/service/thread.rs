//! How front ends ask a service thread (the arbiter's, the learner's): a job on
//! a bounded queue and an answer on a oneshot, each waited for at most a timeout.

use std::time::Duration;

use tokio::sync::{mpsc, oneshot};

use crate::error::{Result, ServiceError};

/// Jobs that may wait in a service thread's queue; a full queue makes callers
/// wait (async) or refuses them (zenoh's callback, which must not block).
pub const QUEUE_DEPTH: usize = 64;

/// Starts the thread `name` running `body`.
///
/// # Errors
/// [`ServiceError::Internal`] when the OS refuses a thread.
pub(crate) fn spawn(name: &str, body: impl FnOnce() + Send + 'static) -> Result<()> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(body)
        .map(|_| ())
        .map_err(|e| ServiceError::Internal(format!("spawning thread {name}: {e}")))
}

/// Queues `job` for the thread serving `who`, waiting at most `timeout` for a slot.
///
/// # Errors
/// [`ServiceError::DeadlineExceeded`] when the queue stays full;
/// [`ServiceError::Unavailable`] when the thread is gone.
///
/// # Cancel safety
/// Cancel safe: nothing is queued unless the send completes.
pub(crate) async fn send<J>(
    queue: &mpsc::Sender<J>,
    job: J,
    timeout: Duration,
    who: &str,
) -> Result<()> {
    match tokio::time::timeout(timeout, queue.send(job)).await {
        Err(_) => Err(ServiceError::DeadlineExceeded(format!("{who} queue full"))),
        Ok(Err(_)) => Err(ServiceError::Unavailable(format!("{who} stopped"))),
        Ok(Ok(())) => Ok(()),
    }
}

/// Queues `job` for the thread serving `who` and waits for its answer on `reply`.
///
/// # Errors
/// As [`send`]; [`ServiceError::DeadlineExceeded`] when the answer is late.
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
    send(queue, job, timeout, who).await?;
    match tokio::time::timeout(timeout, reply).await {
        Err(_) => Err(ServiceError::DeadlineExceeded(format!(
            "{who} did not answer in time"
        ))),
        Ok(Err(_)) => Err(ServiceError::Unavailable(format!("{who} stopped"))),
        Ok(Ok(v)) => Ok(v),
    }
}
