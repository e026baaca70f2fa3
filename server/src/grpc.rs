//! gRPC front ends (tonic): thin adapters that decode, call the service, encode
//! and map errors to a status; plus health and reflection on every server.

use std::net::SocketAddr;
use std::pin::Pin;

use prost::Message;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use ts2c_proto::v1 as pb;
use ts2c_proto::v1::arbiter_server::{Arbiter, ArbiterServer};
use ts2c_proto::v1::learner_server::{Learner, LearnerServer};

use crate::error::{Result, ServiceError};
use crate::learner_service::LearnerHandle;
use crate::service::ArbiterHandle;

/// Largest encoded request the services accept (4 MiB); larger ones get RESOURCE_EXHAUSTED.
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;

/// tonic's own decode limit, above ours so that our check answers with a clear message.
const TRANSPORT_LIMIT_BYTES: usize = 64 << 20;

/// The `ts2c.v1.Arbiter` service.
pub struct ArbiterGrpc {
    handle: ArbiterHandle,
}

fn check_size(req: &impl Message) -> Result<()> {
    let len = req.encoded_len();
    if len > MAX_MESSAGE_BYTES {
        return Err(ServiceError::ResourceExhausted(format!(
            "request of {len} bytes exceeds the limit of {MAX_MESSAGE_BYTES}"
        )));
    }
    Ok(())
}

impl ArbiterGrpc {
    async fn decide_one(
        handle: &ArbiterHandle,
        req: &pb::DecideRequest,
    ) -> Result<pb::DecideResponse> {
        if let Err(e) = check_size(req) {
            handle
                .rejects
                .resource_exhausted
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            return Err(e);
        }
        handle.decide(req).await
    }
}

type DecideStreamOut = Pin<Box<dyn Stream<Item = Result<pb::DecideResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Arbiter for ArbiterGrpc {
    async fn decide(
        &self,
        request: Request<pb::DecideRequest>,
    ) -> Result<Response<pb::DecideResponse>, Status> {
        let reply = Self::decide_one(&self.handle, request.get_ref()).await?;
        Ok(Response::new(reply))
    }

    type DecideStreamStream = DecideStreamOut;

    async fn decide_stream(
        &self,
        request: Request<Streaming<pb::DecideRequest>>,
    ) -> Result<Response<Self::DecideStreamStream>, Status> {
        let handle = self.handle.clone();
        let mut inbound = request.into_inner();
        // One answer per request, in order; a refused request ends the stream with its status.
        let out = async_stream_from(move |tx| async move {
            while let Some(msg) = inbound.next().await {
                let reply = match msg {
                    Ok(req) => Self::decide_one(&handle, &req).await.map_err(Status::from),
                    Err(status) => Err(status),
                };
                let failed = reply.is_err();
                if tx.send(reply).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(out))
    }
}

/// A stream fed by a task through a bounded channel (depth 16).
fn async_stream_from<F, Fut>(producer: F) -> DecideStreamOut
where
    F: FnOnce(tokio::sync::mpsc::Sender<Result<pb::DecideResponse, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    tokio::spawn(producer(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}

/// The `ts2c.v1.Learner` service.
pub struct LearnerGrpc {
    handle: LearnerHandle,
}

#[tonic::async_trait]
impl Learner for LearnerGrpc {
    async fn push_transitions(
        &self,
        request: Request<pb::PushTransitionsRequest>,
    ) -> Result<Response<pb::PushTransitionsResponse>, Status> {
        check_size(request.get_ref()).inspect_err(|_| {
            self.handle
                .rejected
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        })?;
        Ok(Response::new(self.handle.push(request.get_ref()).await?))
    }

    async fn get_policy(
        &self,
        request: Request<pb::GetPolicyRequest>,
    ) -> Result<Response<pb::Policy>, Status> {
        let req = request.get_ref();
        crate::convert::check_run(&req.run_id, self.handle.run_id(), "learner")?;
        Ok(Response::new(self.handle.policy(req.newer_than).await?))
    }

    async fn stats(
        &self,
        request: Request<pb::StatsRequest>,
    ) -> Result<Response<pb::LearnerStats>, Status> {
        crate::convert::check_run(&request.get_ref().run_id, self.handle.run_id(), "learner")?;
        Ok(Response::new(self.handle.stats().await?))
    }
}

/// The services one gRPC server hosts.
#[derive(Clone, Default)]
pub struct Services {
    /// `ts2c.v1.Arbiter`, when this process runs the arbiter.
    pub arbiter: Option<ArbiterHandle>,
    /// `ts2c.v1.Learner`, when this process runs the learner.
    pub learner: Option<LearnerHandle>,
    /// `ts2c.v1.Teacher`, where external teachers dial in.
    pub teacher: Option<crate::teacher_link::TeacherLink>,
}

/// Serves `services` (plus grpc.health.v1 and server reflection) on `listener`
/// until `shutdown` resolves.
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
    let (reporter, health) = tonic_health::server::health_reporter();
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(ts2c_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| ServiceError::Transport(format!("reflection: {e}")))?;
    let arbiter = match services.arbiter {
        Some(handle) => {
            reporter.set_serving::<ArbiterServer<ArbiterGrpc>>().await;
            Some(
                ArbiterServer::new(ArbiterGrpc { handle })
                    .max_decoding_message_size(TRANSPORT_LIMIT_BYTES)
                    .max_encoding_message_size(TRANSPORT_LIMIT_BYTES),
            )
        }
        None => None,
    };
    let learner = match services.learner {
        Some(handle) => {
            reporter.set_serving::<LearnerServer<LearnerGrpc>>().await;
            Some(
                LearnerServer::new(LearnerGrpc { handle })
                    .max_decoding_message_size(TRANSPORT_LIMIT_BYTES)
                    .max_encoding_message_size(TRANSPORT_LIMIT_BYTES),
            )
        }
        None => None,
    };
    let teacher = match services.teacher {
        Some(link) => {
            use ts2c_proto::v1::teacher_server::TeacherServer;
            reporter
                .set_serving::<TeacherServer<crate::teacher_link::TeacherGrpc>>()
                .await;
            Some(TeacherServer::new(crate::teacher_link::TeacherGrpc::new(
                link,
            )))
        }
        None => None,
    };
    // No per-request timeout: Teacher.Connect and DecideStream are long-lived
    // streams; unary calls are bounded by the services' own deadlines.
    tonic::transport::Server::builder()
        .add_service(health)
        .add_service(reflection)
        .add_optional_service(arbiter)
        .add_optional_service(learner)
        .add_optional_service(teacher)
        .serve_with_incoming_shutdown(
            tokio_stream::wrappers::TcpListenerStream::new(listener),
            shutdown,
        )
        .await
        .map_err(|e| ServiceError::Transport(e.to_string()))
}

/// Serves the arbiter alone; see [`serve`].
///
/// # Errors
/// As [`serve`].
///
/// # Cancel safety
/// As [`serve`].
pub async fn serve_arbiter(
    handle: ArbiterHandle,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<()> {
    let teacher = handle.teacher_link().cloned();
    let services = Services {
        arbiter: Some(handle),
        learner: None,
        teacher,
    };
    serve(services, listener, shutdown).await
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
