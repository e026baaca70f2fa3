//! Put and subscribe helpers over a run's keys: puts that block rather than
//! drop under congestion, subscribers that keep every sample (bounded) or
//! only the newest, and the learner's policy fetched by query.

use std::time::{Duration, Instant};

use prost::Message;
use ts2c_proto::v1 as pb;
use zenoh::handlers::{FifoChannel, FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

use super::keys::Keys;
use crate::error::{Result, ServiceError};

/// Samples a subscriber that must see every sample queues before publishers wait.
pub const SAMPLE_QUEUE: usize = 256;

/// How long a role waits for its peers to appear (the arbiter's decide, the learner's policy).
pub const PEER_WAIT: Duration = Duration::from_secs(120);

/// A subscriber that keeps only the newest sample.
pub type LatestSubscriber = Subscriber<RingChannelHandler<Sample>>;
/// A subscriber that queues every sample, in order.
pub type AllSubscriber = Subscriber<FifoChannelHandler<Sample>>;

pub(crate) fn transport(what: &str) -> impl FnOnce(zenoh::Error) -> ServiceError + '_ {
    move |e| ServiceError::Transport(format!("{what}: {e}"))
}

/// Publishes `msg` on `key`, blocking (not dropping) when the network is congested.
///
/// # Errors
/// [`ServiceError::Transport`] when the session refuses the put.
pub async fn publish(session: &zenoh::Session, key: &str, msg: &impl Message) -> Result<()> {
    put_bytes(session, key, msg.encode_to_vec().into()).await
}

/// Puts `bytes` on `key`, blocking (not dropping) when the network is congested.
///
/// # Errors
/// [`ServiceError::Transport`] when the session refuses the put.
pub async fn put_bytes(
    session: &zenoh::Session,
    key: &str,
    bytes: zenoh::bytes::ZBytes,
) -> Result<()> {
    session
        .put(key, bytes)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(transport(key))
}

/// A subscriber that keeps only the newest sample on `key` (status, policy versions).
///
/// # Errors
/// [`ServiceError::Transport`] when the subscriber cannot be declared.
pub async fn subscribe_latest(session: &zenoh::Session, key: &str) -> Result<LatestSubscriber> {
    session
        .declare_subscriber(key)
        .with(RingChannel::new(1))
        .await
        .map_err(transport(key))
}

/// A subscriber that queues every sample on `key`, in order, up to `depth`
/// (a full queue makes publishers wait: nothing is dropped).
///
/// # Errors
/// [`ServiceError::Transport`] when the subscriber cannot be declared.
pub async fn subscribe_all(
    session: &zenoh::Session,
    key: &str,
    depth: usize,
) -> Result<AllSubscriber> {
    session
        .declare_subscriber(key)
        .with(FifoChannel::new(depth))
        .await
        .map_err(transport(key))
}

/// Decodes a sample's payload as a `what`.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] when it is not one.
pub fn decode<M: Message + Default>(sample: &Sample, what: &str) -> Result<M> {
    crate::wire::decode(&sample.payload().to_bytes(), what)
}

/// Asks the learner for its current policy until one answers (at most [`PEER_WAIT`]).
///
/// # Errors
/// [`ServiceError::Unavailable`] when no learner answers in time.
pub async fn fetch_policy(session: &zenoh::Session, keys: &Keys) -> Result<pb::Policy> {
    let deadline = Instant::now() + PEER_WAIT;
    let req = pb::GetPolicyRequest::default().encode_to_vec();
    loop {
        let replies = session
            .get(keys.policy())
            .payload(req.clone())
            .timeout(Duration::from_secs(5))
            .await
            .map_err(transport("policy query"))?;
        if let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => return decode(sample, "Policy"),
                Err(e) => tracing::warn!(
                    error = %e.payload().try_to_string().unwrap_or_default(),
                    "policy query refused"
                ),
            }
        }
        if Instant::now() > deadline {
            return Err(ServiceError::Unavailable(format!(
                "no learner answered on {} within {PEER_WAIT:?}",
                keys.policy()
            )));
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}
