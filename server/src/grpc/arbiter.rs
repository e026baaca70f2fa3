//! `ts2c.v1.Arbiter`: Decide, DecideStream and Stats over an [`ArbiterHandle`].

use std::pin::Pin;

use prost::Message;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use ts2c_proto::v1 as pb;

use crate::error::Result;
use crate::service::ArbiterHandle;
use crate::stop::Stop;
use crate::wire;

/// Answers a `DecideStream` may have in flight to a slow reader.
const STREAM_DEPTH: usize = 16;

/// The `ts2c.v1.Arbiter` service.
pub struct ArbiterGrpc {
    handle: ArbiterHandle,
    stop: Stop,
}

impl ArbiterGrpc {
    /// The service over `handle`; its streams end when `stop` fires.
    pub fn new(handle: ArbiterHandle, stop: Stop) -> Self {
        Self { handle, stop }
    }
}

/// Checks, decides and encodes one request.
async fn decide(handle: &ArbiterHandle, req: &pb::DecideRequest) -> Result<pb::DecideResponse> {
    wire::check_size(req.encoded_len()).inspect_err(|e| handle.refusals().count(e))?;
    let query = wire::decide::checked_query(req, handle)?;
    // Steps of the run's envs (a remote env) go first; other calls get the outside share.
    let outcome = if req.env_steps {
        handle.decide(query).await?
    } else {
        handle.decide_outside(query).await?
    };
    Ok(wire::decide::response(outcome))
}

type DecideStreamOut = Pin<Box<dyn Stream<Item = Result<pb::DecideResponse, Status>> + Send>>;

#[tonic::async_trait]
impl ts2c_proto::v1::arbiter_server::Arbiter for ArbiterGrpc {
    async fn decide(
        &self,
        request: Request<pb::DecideRequest>,
    ) -> Result<Response<pb::DecideResponse>, Status> {
        Ok(Response::new(
            decide(&self.handle, request.get_ref()).await?,
        ))
    }

    type DecideStreamStream = DecideStreamOut;

    async fn decide_stream(
        &self,
        request: Request<Streaming<pb::DecideRequest>>,
    ) -> Result<Response<Self::DecideStreamStream>, Status> {
        let handle = self.handle.clone();
        let mut inbound = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(STREAM_DEPTH);
        // One answer per request, in order; a refused request ends the stream with its status.
        tokio::spawn(async move {
            while let Some(msg) = inbound.next().await {
                let reply = match msg {
                    Ok(req) => decide(&handle, &req).await.map_err(Status::from),
                    Err(status) => Err(status),
                };
                let failed = reply.is_err();
                if tx.send(reply).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(super::until_stopped(
            rx,
            self.stop.clone(),
        ))))
    }

    async fn stats(
        &self,
        request: Request<pb::StatsRequest>,
    ) -> Result<Response<pb::ArbiterStats>, Status> {
        wire::check_run(&request.get_ref().run_id, self.handle.run_id(), "arbiter")?;
        let status = self.handle.status().await?;
        Ok(Response::new(wire::status::arbiter_stats(&status)))
    }
}
