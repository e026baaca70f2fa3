//! The `ts2c/<run>/decide` queryable and its client. A refused query is
//! answered with an error reply `CODE: message` (gRPC code names), which the
//! client turns back into the same [`ServiceError`].

use std::time::Duration;

use prost::Message;
use ts2c_proto::v1 as pb;
use zenoh::Wait;

use super::keys::Keys;
use crate::error::{Result, ServiceError};
use crate::service::ArbiterHandle;
use crate::wire;

fn refuse(query: &zenoh::query::Query, e: &ServiceError) {
    if !e.is_refusal() {
        tracing::warn!(error = %e, "decide over zenoh failed");
    }
    if let Err(err) = query.reply_err(e.to_reply()).wait() {
        tracing::debug!(error = %err, "decide refusal not delivered");
    }
}

/// Answers one decide query: checked and decoded here (on zenoh's thread;
/// refusals are counted at the arbiter), decided and replied to on the arbiter thread.
fn answer(handle: &ArbiterHandle, query: zenoh::query::Query) {
    let q = match query_of(handle, &query) {
        Ok(q) => q,
        Err(e) => return refuse(&query, &e),
    };
    handle.decide_then(
        q,
        Box::new(move |result| match result {
            Ok(outcome) => {
                let bytes = wire::decide::response(outcome).encode_to_vec();
                if let Err(e) = query.reply(query.key_expr().clone(), bytes).wait() {
                    tracing::debug!(error = %e, "decide reply not delivered");
                }
            }
            Err(e) => refuse(&query, &e),
        }),
    );
}

/// The checked query a decide query carries.
fn query_of(
    handle: &ArbiterHandle,
    query: &zenoh::query::Query,
) -> Result<crate::roles::arbiter::DecideQuery> {
    let counted = |e: ServiceError| {
        handle.refusals().count(&e);
        e
    };
    let bytes = query
        .payload()
        .ok_or_else(|| ServiceError::InvalidArgument("decide query without payload".into()))
        .map_err(counted)?
        .to_bytes();
    wire::check_size(bytes.len()).map_err(counted)?;
    let req: pb::DecideRequest = wire::decode(&bytes, "DecideRequest").map_err(counted)?;
    wire::decide::checked_query(&req, handle)
}

/// Serves `ts2c/<run>/decide` on `session` until `shutdown` resolves. Each
/// query is decoded on zenoh's thread and queued at the arbiter (a full queue
/// is refused with RESOURCE_EXHAUSTED), whose thread replies.
///
/// # Errors
/// [`ServiceError::Transport`] when the queryable cannot be declared.
///
/// # Cancel safety
/// Not cancel safe: resolve `shutdown` to undeclare the queryable cleanly.
pub async fn serve_decide(
    session: &zenoh::Session,
    handle: ArbiterHandle,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<()> {
    let key = Keys::new(handle.run_id()).decide();
    let queryable = session
        .declare_queryable(&key)
        .callback(move |query| answer(&handle, query))
        .await
        .map_err(|e| ServiceError::Transport(format!("declaring {key}: {e}")))?;
    shutdown.await;
    queryable
        .undeclare()
        .await
        .map_err(|e| ServiceError::Transport(format!("undeclaring {key}: {e}")))
}

/// Sends decide queries for one run over a zenoh session.
pub struct DecideClient {
    session: zenoh::Session,
    key: String,
    timeout: Duration,
}

impl DecideClient {
    /// A client for `run_id`'s arbiter; each query waits at most `timeout`.
    pub fn new(session: zenoh::Session, run_id: &str, timeout: Duration) -> Self {
        Self {
            session,
            key: Keys::new(run_id).decide(),
            timeout,
        }
    }

    /// Sends `req` until an arbiter answers (peers may still be connecting),
    /// trying `tries` times 50 ms apart; returns the first answer.
    ///
    /// # Errors
    /// The last error when no arbiter answered.
    ///
    /// # Cancel safety
    /// As [`DecideClient::decide`].
    pub async fn decide_when_ready(
        &self,
        req: &pb::DecideRequest,
        tries: usize,
    ) -> Result<pb::DecideResponse> {
        let mut last = ServiceError::Unavailable(format!("no try on {}", self.key));
        for _ in 0..tries.max(1) {
            match self.decide(req).await {
                Ok(reply) => return Ok(reply),
                Err(e) => last = e,
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        Err(last)
    }

    /// Decides one batch.
    ///
    /// # Errors
    /// The arbiter's refusal as the same [`ServiceError`];
    /// [`ServiceError::Unavailable`] when no arbiter answers in time.
    ///
    /// # Cancel safety
    /// Cancelling abandons the query; the arbiter may still decide it.
    pub async fn decide(&self, req: &pb::DecideRequest) -> Result<pb::DecideResponse> {
        let replies = self
            .session
            .get(&self.key)
            .payload(req.encode_to_vec())
            .timeout(self.timeout)
            .await
            .map_err(|e| ServiceError::Transport(format!("query {}: {e}", self.key)))?;
        let reply = replies.recv_async().await.map_err(|_| {
            ServiceError::Unavailable(format!(
                "no arbiter answered on {} within {:?}",
                self.key, self.timeout
            ))
        })?;
        match reply.result() {
            Ok(sample) => pb::DecideResponse::decode(&*sample.payload().to_bytes())
                .map_err(|e| ServiceError::Transport(format!("bad DecideResponse: {e}"))),
            Err(err) => Err(ServiceError::from_reply(
                &err.payload().try_to_string().unwrap_or_default(),
            )),
        }
    }
}
