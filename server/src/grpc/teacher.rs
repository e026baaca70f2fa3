//! `ts2c.v1.Teacher`: an external teacher dials in with `Connect`; its stream
//! carries the arbiter's queries out and its answers back to the [`TeacherLink`].

use std::pin::Pin;

use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use ts2c_proto::v1 as pb;

use crate::service::{TeacherAnswer, TeacherAsk, TeacherLink};
use crate::stop::Stop;

/// The `ts2c.v1.Teacher` service.
pub struct TeacherGrpc {
    link: TeacherLink,
    stop: Stop,
}

impl TeacherGrpc {
    /// The service over `link`; its streams end when `stop` fires.
    pub fn new(link: TeacherLink, stop: Stop) -> Self {
        Self { link, stop }
    }
}

fn query(ask: TeacherAsk) -> pb::TeacherQuery {
    pb::TeacherQuery {
        query_id: ask.query_id,
        obs_dim: (ask.obs.len() / ask.batch.max(1)) as u32,
        batch: ask.batch as u32,
        deadline_ms: ask.deadline.as_millis() as u32,
        obs: ask.obs,
        worker_id: ask.worker_id,
        env_id: ask.env_ids,
    }
}

type QueryStream = Pin<Box<dyn Stream<Item = Result<pb::TeacherQuery, Status>> + Send>>;

#[tonic::async_trait]
impl ts2c_proto::v1::teacher_server::Teacher for TeacherGrpc {
    type ConnectStream = QueryStream;

    async fn connect(
        &self,
        request: Request<Streaming<pb::TeacherReply>>,
    ) -> Result<Response<QueryStream>, Status> {
        let mut replies = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(crate::service::teacher_link::QUERY_DEPTH);
        let link = self.link.clone();
        let conn_id = link.attach(tx);
        tracing::info!(conn_id, "external teacher connected");
        tokio::spawn(async move {
            while let Some(reply) = replies.next().await {
                match reply {
                    Ok(reply) if !reply.name.is_empty() && reply.action.is_empty() => {
                        tracing::info!(conn_id, name = %reply.name, "external teacher introduced itself");
                    }
                    Ok(reply) => {
                        let query_id = reply.query_id;
                        link.deliver(conn_id, query_id, TeacherAnswer::from_reply(reply));
                    }
                    Err(status) => {
                        tracing::info!(conn_id, %status, "external teacher stream failed");
                        break;
                    }
                }
            }
            link.detach(conn_id);
            tracing::info!(conn_id, "external teacher gone; the fallback drives");
        });
        let queries = super::until_stopped(rx, self.stop.clone()).map(|ask| Ok(query(ask)));
        Ok(Response::new(Box::pin(queries)))
    }
}
