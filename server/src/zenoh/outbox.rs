//! A worker's outbox: transition batches published on `ts2c/<run>/transitions`,
//! numbered, kept until the learner acknowledges them, and published again
//! when no ack comes (a restarted learner drops what it already has).

use std::collections::VecDeque;
use std::time::Duration;

use prost::Message;
use ts2c_proto::v1 as pb;

use super::pubsub::{AllSubscriber, decode, put_bytes};
use crate::error::{Result, ServiceError};

/// Transition batches a worker may have published without an ack.
pub const MAX_UNACKED_BATCHES: usize = 4;
/// Longest wait between re-publications of unacked batches (the first wait is
/// the config's `resend_after_s`; each silent wait doubles it).
pub const MAX_RESEND_AFTER: Duration = Duration::from_secs(300);

/// A worker's published, not yet acknowledged transition batches.
pub struct Outbox {
    key: String,
    next_batch: u64,
    unacked: VecDeque<(u64, zenoh::bytes::ZBytes)>,
    first_resend_after: Duration,
    resend_after: Duration,
    resent: u64,
}

impl Outbox {
    /// An outbox publishing on `key` that re-publishes after `resend_after`
    /// without an ack (doubling up to [`MAX_RESEND_AFTER`]).
    pub fn new(key: String, resend_after: Duration) -> Self {
        Self {
            key,
            next_batch: 0,
            unacked: VecDeque::new(),
            first_resend_after: resend_after,
            resend_after,
            resent: 0,
        }
    }

    /// Batches published again so far.
    pub fn resent(&self) -> u64 {
        self.resent
    }

    /// Numbers `req` and publishes it; it stays here until acknowledged.
    ///
    /// # Errors
    /// [`ServiceError::Transport`] when the put fails.
    pub async fn publish(
        &mut self,
        session: &zenoh::Session,
        mut req: pb::PushTransitionsRequest,
    ) -> Result<()> {
        req.batch = self.next_batch;
        self.next_batch += 1;
        let bytes: zenoh::bytes::ZBytes = req.encode_to_vec().into();
        put_bytes(session, &self.key, bytes.clone()).await?;
        self.unacked.push_back((req.batch, bytes));
        Ok(())
    }

    /// Waits for acks until at most `max_unacked` batches are outstanding,
    /// re-publishing them when the learner stays silent.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the learner refuses a batch (a bug:
    /// workers only send what they produced); transport errors.
    pub async fn drain_to(
        &mut self,
        session: &zenoh::Session,
        acks: &AllSubscriber,
        max_unacked: usize,
    ) -> Result<()> {
        while self.unacked.len() > max_unacked {
            match tokio::time::timeout(self.resend_after, acks.recv_async()).await {
                Ok(Ok(sample)) => {
                    let ack: pb::TransitionsAck = match decode(&sample, "TransitionsAck") {
                        Ok(ack) => ack,
                        Err(e) => {
                            tracing::warn!(error = %e, "ignoring a malformed ack");
                            continue;
                        }
                    };
                    if !ack.error.is_empty() {
                        return Err(ServiceError::InvalidArgument(format!(
                            "the learner refused batch {}: {}",
                            ack.batch, ack.error
                        )));
                    }
                    self.unacked.retain(|(b, _)| *b != ack.batch);
                    self.resend_after = self.first_resend_after;
                }
                Ok(Err(_)) => {
                    return Err(ServiceError::Unavailable("ack subscriber closed".into()));
                }
                Err(_) => {
                    tracing::warn!(
                        batches = self.unacked.len(),
                        waited = ?self.resend_after,
                        "no ack from the learner; publishing the unacked batches again"
                    );
                    for (_, bytes) in &self.unacked {
                        put_bytes(session, &self.key, bytes.clone()).await?;
                        self.resent += 1;
                    }
                    self.resend_after =
                        (self.resend_after * 2).min(MAX_RESEND_AFTER.max(self.first_resend_after));
                }
            }
        }
        Ok(())
    }
}
