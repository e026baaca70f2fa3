//! Client SDK for ts2c services over gRPC.
//!
//! [`RemoteEnv`] is for environments that run elsewhere (any simulator, a
//! robot): it sends state/action pairs to the arbiter (`Arbiter.Decide`) and
//! transitions to the learner (`Learner.PushTransitions`). [`ExternalTeacher`]
//! dials into the arbiter (`Teacher.Connect`, so it works from behind NAT) and
//! answers the states it is sent, reconnecting with backoff when the link drops.
//! Depends only on the wire types, never on the learning core.

use std::time::Duration;

use tokio_stream::StreamExt;
use tonic::transport::{Channel, Endpoint};
use ts2c_proto::v1 as pb;
use ts2c_proto::v1::arbiter_client::ArbiterClient;
use ts2c_proto::v1::learner_client::LearnerClient;
use ts2c_proto::v1::teacher_client::TeacherClient;

/// What a client call can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The address is malformed or the connection failed.
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The service answered with an error status (INVALID_ARGUMENT, ...).
    #[error("{}: {}", .0.code(), .0.message())]
    Status(#[from] tonic::Status),
    /// The address is not a valid URI.
    #[error("bad address {0:?}")]
    BadAddress(String),
}

/// Result alias for the client.
pub type Result<T, E = ClientError> = std::result::Result<T, E>;

/// Connects a channel to `url` (`http://127.0.0.1:50051`) with a connect timeout.
///
/// # Errors
/// [`ClientError::BadAddress`] or [`ClientError::Transport`].
///
/// # Cancel safety
/// Cancel safe.
pub async fn connect(url: &str, timeout: Duration) -> Result<Channel> {
    connect_secured(url, timeout, &ClientSecurity::default()).await
}

/// What a client presents to a server configured with `[security]`: the CA
/// that signed the server's certificate (TLS, for `https://` URLs), its own
/// certificate when the server checks clients, and the bearer token.
#[derive(Clone, Default)]
pub struct ClientSecurity {
    /// PEM CA bundle that signed the server's certificate.
    pub ca_pem: Option<Vec<u8>>,
    /// PEM certificate and key of this client (mutual TLS).
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    /// Name the server's certificate must carry, when not the URL's host.
    pub domain: Option<String>,
    /// Bearer token sent with every call.
    pub token: Option<String>,
}

impl std::fmt::Debug for ClientSecurity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientSecurity")
            .field("ca", &self.ca_pem.is_some())
            .field("identity", &self.identity.is_some())
            .field("domain", &self.domain)
            .field("token", &self.token.as_ref().map(|_| "<set>"))
            .finish()
    }
}

impl ClientSecurity {
    /// `msg` as a request carrying the token, when there is one.
    ///
    /// # Errors
    /// [`ClientError::BadAddress`] never; [`ClientError::Status`] (INVALID_ARGUMENT)
    /// for a token that cannot be a header value.
    pub fn request<T>(&self, msg: T) -> Result<tonic::Request<T>> {
        let mut req = tonic::Request::new(msg);
        if let Some(token) = &self.token {
            let value = format!("Bearer {token}").parse().map_err(|_| {
                tonic::Status::invalid_argument("the token is not a valid header value")
            })?;
            req.metadata_mut().insert("authorization", value);
        }
        Ok(req)
    }
}

/// Connects a channel to `url` with `security`'s TLS settings (an `https://`
/// URL, or any URL once a CA or an identity is given).
///
/// # Errors
/// [`ClientError::BadAddress`] or [`ClientError::Transport`] (a certificate the CA did not sign among them).
///
/// # Cancel safety
/// Cancel safe.
pub async fn connect_secured(
    url: &str,
    timeout: Duration,
    security: &ClientSecurity,
) -> Result<Channel> {
    let mut endpoint = Endpoint::from_shared(url.to_string())
        .map_err(|_| ClientError::BadAddress(url.to_string()))?
        .connect_timeout(timeout)
        .tcp_nodelay(true);
    if security.ca_pem.is_some() || security.identity.is_some() || url.starts_with("https://") {
        let mut tls = tonic::transport::ClientTlsConfig::new();
        if let Some(ca) = &security.ca_pem {
            tls = tls.ca_certificate(tonic::transport::Certificate::from_pem(ca));
        }
        if let Some((cert, key)) = &security.identity {
            tls = tls.identity(tonic::transport::Identity::from_pem(cert, key));
        }
        if let Some(domain) = &security.domain {
            tls = tls.domain_name(domain.clone());
        }
        endpoint = endpoint.tls_config(tls)?;
    }
    Ok(endpoint.connect().await?)
}

/// An environment running outside ts2c, talking to the arbiter and the learner.
#[derive(Clone)]
pub struct RemoteEnv {
    run_id: String,
    worker_id: String,
    arbiter: ArbiterClient<Channel>,
    learner: Option<LearnerClient<Channel>>,
    security: ClientSecurity,
}

impl RemoteEnv {
    /// A client for `run_id` over `arbiter` (and `learner`, when transitions are pushed).
    pub fn new(run_id: &str, worker_id: &str, arbiter: Channel, learner: Option<Channel>) -> Self {
        Self {
            run_id: run_id.into(),
            worker_id: worker_id.into(),
            arbiter: ArbiterClient::new(arbiter),
            learner: learner.map(LearnerClient::new),
            security: ClientSecurity::default(),
        }
    }

    /// Sends `security`'s token with every call (the channels carry its TLS).
    #[must_use]
    pub fn with_security(mut self, security: ClientSecurity) -> Self {
        self.security = security;
        self
    }

    /// Decides one batch of `(obs, student_action)` pairs (teacher actions optional),
    /// states this environment is about to step: they count toward the run's warmup.
    ///
    /// # Errors
    /// [`ClientError::Status`] with the arbiter's refusal.
    ///
    /// # Cancel safety
    /// Cancel safe (the arbiter may still decide the batch).
    pub async fn decide(&mut self, items: Vec<pb::DecideItem>) -> Result<pb::DecideResponse> {
        let req = pb::DecideRequest {
            run_id: self.run_id.clone(),
            worker_id: self.worker_id.clone(),
            items,
            env_steps: true,
        };
        Ok(self
            .arbiter
            .decide(self.security.request(req)?)
            .await?
            .into_inner())
    }

    /// Pushes transitions (tagged with this client's worker id) to the learner.
    /// Each env's `seq` starts at 0 and goes up by one; a push with a gap is
    /// refused with `ABORTED` (send the missing transitions first).
    ///
    /// # Errors
    /// [`ClientError::Status`] with the learner's refusal, or
    /// `FAILED_PRECONDITION` when no learner channel was given.
    ///
    /// # Cancel safety
    /// Cancel safe; an unacknowledged push may be resent (duplicates are dropped by seq).
    pub async fn push(
        &mut self,
        mut transitions: Vec<pb::Transition>,
    ) -> Result<pb::PushTransitionsResponse> {
        let req = self.security.request(())?;
        let Some(learner) = self.learner.as_mut() else {
            return Err(tonic::Status::failed_precondition("no learner channel").into());
        };
        for t in &mut transitions {
            t.worker_id.clone_from(&self.worker_id);
        }
        let req = req.map(|()| pb::PushTransitionsRequest {
            run_id: self.run_id.clone(),
            transitions,
            ..Default::default()
        });
        Ok(learner.push_transitions(req).await?.into_inner())
    }
}

/// One `Teacher.Connect` stream over `channel`, introduced as `name`: each of
/// the arbiter's queries is answered with `reply(query)` (the whole reply: a
/// teacher of some envs only abstains for the others), until the arbiter
/// closes the stream or `stop` resolves.
///
/// # Errors
/// [`ClientError::Status`] when the stream fails.
///
/// # Cancel safety
/// Cancel safe: the arbiter falls back for queries left unanswered.
pub async fn serve_teacher_stream(
    channel: Channel,
    security: &ClientSecurity,
    name: &str,
    mut reply: impl FnMut(&pb::TeacherQuery) -> pb::TeacherReply + Send,
    stop: impl std::future::Future<Output = ()>,
) -> Result<()> {
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::TeacherReply>(16);
    tx.send(pb::TeacherReply {
        name: name.into(),
        ..pb::TeacherReply::default()
    })
    .await
    .map_err(|_| tonic::Status::internal("reply channel closed"))?;
    let replies = security.request(tokio_stream::wrappers::ReceiverStream::new(rx))?;
    let mut queries = TeacherClient::new(channel)
        .connect(replies)
        .await?
        .into_inner();
    tokio::pin!(stop);
    loop {
        tokio::select! {
            _ = &mut stop => return Ok(()),
            q = queries.next() => match q {
                None => return Ok(()),
                Some(Err(status)) => return Err(status.into()),
                Some(Ok(q)) => {
                    if tx.send(reply(&q)).await.is_err() {
                        return Ok(());
                    }
                }
            },
        }
    }
}

/// An external teacher: answers `[batch, obs_dim]` observations with `[batch, act_dim]` actions.
pub struct ExternalTeacher<F> {
    name: String,
    act: F,
    security: ClientSecurity,
}

impl<F> ExternalTeacher<F>
where
    F: FnMut(&[f32], usize, usize) -> Vec<f32> + Send,
{
    /// A teacher called `name`; `act(obs, batch, obs_dim)` computes its actions.
    pub fn new(name: &str, act: F) -> Self {
        Self {
            name: name.into(),
            act,
            security: ClientSecurity::default(),
        }
    }

    /// Connects with `security`'s TLS settings and token.
    #[must_use]
    pub fn with_security(mut self, security: ClientSecurity) -> Self {
        self.security = security;
        self
    }

    /// Serves one connection over `channel` until the arbiter closes it or `stop` resolves.
    ///
    /// # Errors
    /// [`ClientError::Status`] when the stream fails.
    ///
    /// # Cancel safety
    /// Cancel safe: the arbiter falls back for queries left unanswered.
    pub async fn serve_once(
        &mut self,
        channel: Channel,
        stop: impl std::future::Future<Output = ()>,
    ) -> Result<()> {
        let act = &mut self.act;
        let reply = |q: &pb::TeacherQuery| pb::TeacherReply {
            query_id: q.query_id,
            action: act(&q.obs, q.batch as usize, q.obs_dim as usize),
            ..pb::TeacherReply::default()
        };
        serve_teacher_stream(channel, &self.security, &self.name, reply, stop).await
    }

    /// Serves `url` until `stop` resolves, reconnecting with exponential backoff
    /// (100 ms doubling to 10 s) whenever the connection fails or ends.
    ///
    /// # Cancel safety
    /// Cancel safe.
    pub async fn run(&mut self, url: &str, stop: impl std::future::Future<Output = ()>) {
        tokio::pin!(stop);
        let mut backoff = Duration::from_millis(100);
        loop {
            let attempt = async {
                let channel = connect_secured(url, Duration::from_secs(5), &self.security).await?;
                self.serve_once(channel, std::future::pending::<()>()).await
            };
            tokio::select! {
                _ = &mut stop => return,
                result = attempt => {
                    match result {
                        Ok(()) => backoff = Duration::from_millis(100),
                        Err(e) => tracing::warn!(error = %e, ?backoff, "teacher link failed; reconnecting"),
                    }
                }
            }
            tokio::select! {
                _ = &mut stop => return,
                _ = tokio::time::sleep(backoff) => {}
            }
            backoff = (backoff * 2).min(Duration::from_secs(10));
        }
    }
}
