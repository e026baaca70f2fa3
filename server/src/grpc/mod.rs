//! gRPC front ends (tonic): thin adapters that decode, call a service handle,
//! encode and map errors to a status ([`arbiter`], [`learner`], [`teacher`], [`env`]);
//! one server per process with health and reflection (v1 and v1alpha) listing
//! exactly the services it hosts.
//!
//! Adapters only: checks of outside input live in `wire`, state in `service`.

mod arbiter;
mod env;
mod learner;
mod security;
mod teacher;

use std::net::SocketAddr;

use tonic::server::NamedService;
use ts2c_proto::v1::arbiter_server::ArbiterServer;
use ts2c_proto::v1::env_server::EnvServer;
use ts2c_proto::v1::learner_server::LearnerServer;
use ts2c_proto::v1::teacher_server::TeacherServer;

pub use arbiter::ArbiterGrpc;
pub use env::EnvGrpc;
pub use learner::LearnerGrpc;
pub use security::{GrpcSecurity, SecurityConfig, TokenCheck};
pub use teacher::TeacherGrpc;

use crate::error::{Result, ServiceError};
use crate::service::{ArbiterHandle, EnvSessions, LearnerHandle, TeacherLink};
use crate::stop::Stop;

/// tonic's own decode limit, above ours (`wire::MAX_MESSAGE_BYTES`) so that
/// our check answers with a clear message.
const TRANSPORT_LIMIT_BYTES: usize = 64 << 20;

/// The services one gRPC server hosts.
#[derive(Clone, Default)]
pub struct Services {
    /// `ts2c.v1.Arbiter`, when this process runs the arbiter.
    pub arbiter: Option<ArbiterHandle>,
    /// `ts2c.v1.Learner`, when this process runs the learner.
    pub learner: Option<LearnerHandle>,
    /// `ts2c.v1.Teacher`, where external teachers dial in.
    pub teacher: Option<TeacherLink>,
    /// `ts2c.v1.Env`, where remote envs join the run (beside the arbiter).
    pub env: Option<EnvSessions>,
}

impl Services {
    /// The arbiter alone, with its external teacher's `Teacher.Connect` when it has one.
    pub fn arbiter(handle: ArbiterHandle) -> Self {
        Self {
            teacher: handle.teacher_link().cloned(),
            arbiter: Some(handle),
            learner: None,
            env: None,
        }
    }

    /// Fully qualified names of the services hosted, health and reflection included.
    fn names(&self) -> Vec<&'static str> {
        let mut names = vec![
            tonic_health::pb::health_server::HealthServer::<tonic_health::server::HealthService>::NAME,
            "grpc.reflection.v1.ServerReflection",
            "grpc.reflection.v1alpha.ServerReflection",
        ];
        if self.arbiter.is_some() {
            names.push(ArbiterServer::<ArbiterGrpc>::NAME);
        }
        if self.learner.is_some() {
            names.push(LearnerServer::<LearnerGrpc>::NAME);
        }
        if self.teacher.is_some() {
            names.push(TeacherServer::<TeacherGrpc>::NAME);
        }
        if self.env.is_some() {
            names.push(EnvServer::<EnvGrpc>::NAME);
        }
        names
    }
}

/// A stream of what `rx` yields that ends when `stop` fires (or `rx` closes).
fn until_stopped<T: Send + 'static>(
    mut rx: tokio::sync::mpsc::Receiver<T>,
    stop: Stop,
) -> tokio_stream::wrappers::ReceiverStream<T> {
    let (tx, out) = tokio::sync::mpsc::channel(1);
    tokio::spawn(async move {
        let stopped = stop.wait();
        tokio::pin!(stopped);
        loop {
            tokio::select! {
                item = rx.recv() => {
                    let Some(item) = item else { break };
                    if tx.send(item).await.is_err() {
                        break;
                    }
                }
                () = &mut stopped => break,
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(out)
}

/// A reflection builder over our schema that advertises only `names`.
fn reflection(names: &[&'static str]) -> tonic_reflection::server::Builder<'static> {
    names.iter().fold(
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(ts2c_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET),
        |b, name| b.with_service_name(*name),
    )
}

/// Serves `services` (plus grpc.health.v1 and server reflection) on `listener`
/// until `shutdown` resolves, without TLS or token ([`serve_secured`]).
///
/// # Errors
/// [`ServiceError::Transport`] when the server fails.
///
/// # Cancel safety
/// Not cancel safe: resolve `shutdown` to stop the server gracefully.
pub async fn serve(
    services: Services,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<()> {
    serve_secured(services, &GrpcSecurity::default(), listener, shutdown).await
}

/// Serves `services` (plus grpc.health.v1 and server reflection) on `listener`
/// until `shutdown` resolves, with `security`'s TLS and token check (the token
/// on the `ts2c.v1` services only). Every accepted connection has TCP_NODELAY
/// set: without it a reply over about 256 bytes waits ~40 ms for the peer's delayed ACK.
///
/// # Errors
/// [`ServiceError::Transport`] when the TLS settings are refused or the server fails.
///
/// # Cancel safety
/// Not cancel safe: resolve `shutdown` to stop the server gracefully.
pub async fn serve_secured(
    services: Services,
    security: &GrpcSecurity,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<()> {
    use tonic::service::interceptor::InterceptedService;

    let names = services.names();
    if let Ok(addr) = listener.local_addr() {
        security.warn_if_open(addr);
    }
    // Long-lived streams (Teacher.Connect, DecideStream) end when the server stops:
    // graceful shutdown waits for open streams, and a connected teacher never closes its own.
    let (end_streams, streams_end) = crate::stop::stop_signal();
    let shutdown = async move {
        shutdown.await;
        end_streams.stop();
    };
    let reflection_err = |e| ServiceError::Internal(format!("reflection: {e}"));
    let reflection_v1 = reflection(&names).build_v1().map_err(reflection_err)?;
    let reflection_v1alpha = reflection(&names).build_v1alpha().map_err(reflection_err)?;
    let (reporter, health) = tonic_health::server::health_reporter();
    if services.arbiter.is_some() {
        reporter.set_serving::<ArbiterServer<ArbiterGrpc>>().await;
    }
    if services.learner.is_some() {
        reporter.set_serving::<LearnerServer<LearnerGrpc>>().await;
    }
    if services.teacher.is_some() {
        reporter.set_serving::<TeacherServer<TeacherGrpc>>().await;
    }
    if services.env.is_some() {
        reporter.set_serving::<EnvServer<EnvGrpc>>().await;
    }
    let check = security.interceptor();
    let arbiter = services.arbiter.map(|handle| {
        let server = ArbiterServer::new(ArbiterGrpc::new(handle, streams_end.clone()))
            .max_decoding_message_size(TRANSPORT_LIMIT_BYTES)
            .max_encoding_message_size(TRANSPORT_LIMIT_BYTES);
        InterceptedService::new(server, check.clone())
    });
    let learner = services.learner.map(|handle| {
        let server = LearnerServer::new(LearnerGrpc::new(handle))
            .max_decoding_message_size(TRANSPORT_LIMIT_BYTES)
            .max_encoding_message_size(TRANSPORT_LIMIT_BYTES);
        InterceptedService::new(server, check.clone())
    });
    let teacher = services.teacher.map(|link| {
        InterceptedService::new(
            TeacherServer::new(TeacherGrpc::new(link, streams_end.clone())),
            check.clone(),
        )
    });
    let env = services.env.map(|sessions| {
        let server = EnvServer::new(EnvGrpc::new(sessions, streams_end.clone()))
            .max_decoding_message_size(TRANSPORT_LIMIT_BYTES)
            .max_encoding_message_size(TRANSPORT_LIMIT_BYTES);
        InterceptedService::new(server, check.clone())
    });
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = security.tls() {
        builder = builder
            .tls_config(tls.clone())
            .map_err(|e| ServiceError::InvalidArgument(format!("TLS settings: {e}")))?;
    }
    // No per-request timeout: Teacher.Connect and DecideStream are long-lived
    // streams; unary calls are bounded by the services' own deadlines.
    builder
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_optional_service(arbiter)
        .add_optional_service(learner)
        .add_optional_service(teacher)
        .add_optional_service(env)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
        .map_err(|e| ServiceError::Transport(e.to_string()))
}

/// Binds `addr` (use port 0 for any free port) and returns the listener and its address.
///
/// # Errors
/// [`ServiceError::Transport`] when the address cannot be bound.
pub async fn bind(addr: SocketAddr) -> Result<(tokio::net::TcpListener, SocketAddr)> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| ServiceError::Transport(format!("binding {addr}: {e}")))?;
    let local = listener
        .local_addr()
        .map_err(|e| ServiceError::Transport(e.to_string()))?;
    Ok((listener, local))
}
