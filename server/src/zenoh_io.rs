//! zenoh front end: the `ts2c/<run>/decide` queryable and its client, over
//! sessions that never scout by multicast and only use explicit endpoints.
//!
//! Payloads are the prost-encoded `ts2c.v1` messages, so gRPC and zenoh share
//! one schema. A refused query is answered with an error reply
//! `CODE: message`, with the gRPC code names, which the client turns back into
//! the same [`ServiceError`].

use std::time::Duration;

use prost::Message;
use ts2c_proto::v1 as pb;
use zenoh::Wait;

use crate::error::{Result, ServiceError};
use crate::service::ArbiterHandle;

/// The key of a run's decide queryable.
pub fn decide_key(run_id: &str) -> String {
    format!("ts2c/{run_id}/decide")
}

/// A peer-mode session config with multicast scouting off, listening on and
/// connecting to the given endpoints (`tcp/127.0.0.1:PORT`).
///
/// # Errors
/// [`ServiceError::Transport`] when an endpoint is malformed.
pub fn session_config(listen: &[String], connect: &[String]) -> Result<zenoh::Config> {
    let mut config = zenoh::Config::default();
    let set = |config: &mut zenoh::Config, key: &str, value: String| {
        config
            .insert_json5(key, &value)
            .map_err(|e| ServiceError::Transport(format!("zenoh config {key} = {value}: {e}")))
    };
    set(&mut config, "mode", "\"peer\"".into())?;
    set(&mut config, "scouting/multicast/enabled", "false".into())?;
    set(&mut config, "scouting/gossip/enabled", "false".into())?;
    let list = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    set(&mut config, "listen/endpoints", list(listen))?;
    set(&mut config, "connect/endpoints", list(connect))?;
    Ok(config)
}

/// Opens a session with [`session_config`].
///
/// # Errors
/// [`ServiceError::Transport`] when the session cannot be opened (e.g. the port is taken).
pub async fn open_session(listen: &[String], connect: &[String]) -> Result<zenoh::Session> {
    let config = session_config(listen, connect)?;
    zenoh::open(config)
        .await
        .map_err(|e| ServiceError::Transport(format!("opening zenoh session: {e}")))
}

fn error_code(e: &ServiceError) -> &'static str {
    match e {
        ServiceError::InvalidArgument(_) => "INVALID_ARGUMENT",
        ServiceError::ResourceExhausted(_) => "RESOURCE_EXHAUSTED",
        ServiceError::NotFound(_) => "NOT_FOUND",
        ServiceError::Unavailable(_) => "UNAVAILABLE",
        ServiceError::DeadlineExceeded(_) => "DEADLINE_EXCEEDED",
        ServiceError::OutOfOrder(_) => "ABORTED",
        ServiceError::Core(_) | ServiceError::Transport(_) => "INTERNAL",
    }
}

fn error_from_reply(text: &str) -> ServiceError {
    let (code, msg) = text.split_once(": ").unwrap_or(("INTERNAL", text));
    let msg = msg.to_string();
    match code {
        "INVALID_ARGUMENT" => ServiceError::InvalidArgument(msg),
        "RESOURCE_EXHAUSTED" => ServiceError::ResourceExhausted(msg),
        "NOT_FOUND" => ServiceError::NotFound(msg),
        "UNAVAILABLE" => ServiceError::Unavailable(msg),
        "DEADLINE_EXCEEDED" => ServiceError::DeadlineExceeded(msg),
        "ABORTED" => ServiceError::OutOfOrder(msg),
        _ => ServiceError::Transport(text.to_string()),
    }
}

/// Largest decide payload accepted over zenoh (same as gRPC).
const MAX_PAYLOAD_BYTES: usize = crate::grpc::MAX_MESSAGE_BYTES;

fn refuse(query: &zenoh::query::Query, e: &ServiceError) {
    if !matches!(
        e,
        ServiceError::InvalidArgument(_)
            | ServiceError::ResourceExhausted(_)
            | ServiceError::NotFound(_)
    ) {
        tracing::warn!(error = %e, "decide over zenoh failed");
    }
    if let Err(err) = query.reply_err(format!("{}: {e}", error_code(e))).wait() {
        tracing::debug!(error = %err, "decide refusal not delivered");
    }
}

/// Answers one decide query: checked and decoded here (on zenoh's thread),
/// decided and replied to on the arbiter thread.
fn answer(handle: &ArbiterHandle, query: zenoh::query::Query) {
    let bytes = match query.payload() {
        None => {
            return refuse(
                &query,
                &ServiceError::InvalidArgument("decide query without payload".into()),
            );
        }
        Some(p) => p.to_bytes(),
    };
    if bytes.len() > MAX_PAYLOAD_BYTES {
        return refuse(
            &query,
            &ServiceError::ResourceExhausted(format!(
                "payload of {} bytes exceeds the limit of {MAX_PAYLOAD_BYTES}",
                bytes.len()
            )),
        );
    }
    let req = match pb::DecideRequest::decode(&*bytes) {
        Ok(req) => req,
        Err(e) => {
            return refuse(
                &query,
                &ServiceError::InvalidArgument(format!("not a DecideRequest: {e}")),
            );
        }
    };
    handle.decide_then(
        &req,
        Box::new(move |result| match result {
            Ok(resp) => {
                if let Err(e) = query
                    .reply(query.key_expr().clone(), resp.encode_to_vec())
                    .wait()
                {
                    tracing::debug!(error = %e, "decide reply not delivered");
                }
            }
            Err(e) => refuse(&query, &e),
        }),
    );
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
    let key = decide_key(handle.run_id());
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
            key: decide_key(run_id),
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
            Err(err) => Err(error_from_reply(
                &err.payload().try_to_string().unwrap_or_default(),
            )),
        }
    }
}

/// Two peer sessions on TCP loopback: the first listens on a free port, the
/// second connects to it (an arbiter and a worker in tests and benchmarks).
///
/// # Errors
/// [`ServiceError::Transport`] when no port is free or a session cannot open.
pub async fn open_loopback_pair() -> Result<(zenoh::Session, zenoh::Session)> {
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port()?);
    let listener = open_session(std::slice::from_ref(&endpoint), &[]).await?;
    let connector = open_session(&[], std::slice::from_ref(&endpoint)).await?;
    Ok((listener, connector))
}

/// A free TCP port on 127.0.0.1, for an explicit zenoh endpoint in tests and benchmarks.
///
/// # Errors
/// [`ServiceError::Transport`] when no port can be bound.
pub fn free_loopback_port() -> Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")
        .map_err(|e| ServiceError::Transport(e.to_string()))?;
    l.local_addr()
        .map(|a| a.port())
        .map_err(|e| ServiceError::Transport(e.to_string()))
}
