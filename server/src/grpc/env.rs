//! `ts2c.v1.Env`: a remote client's envs join the run through `Run`, one
//! session per stream (opened by its first message, resumable by name).

use std::pin::Pin;

use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use ts2c_proto::v1 as pb;

use crate::error::ServiceError;
use crate::service::{EnvSessions, SessionOpen};
use crate::stop::Stop;
use crate::wire::env::{EnvMessage, message, reply};

/// Replies a stream holds before the client reads them.
const REPLY_QUEUE: usize = 4;

/// The `ts2c.v1.Env` service.
pub struct EnvGrpc {
    sessions: EnvSessions,
    stop: Stop,
}

impl EnvGrpc {
    /// The service over `sessions`; its streams end when `stop` fires.
    pub fn new(sessions: EnvSessions, stop: Stop) -> Self {
        Self { sessions, stop }
    }
}

type ReplyStream = Pin<Box<dyn Stream<Item = Result<pb::EnvReply, Status>> + Send>>;

#[tonic::async_trait]
impl ts2c_proto::v1::env_server::Env for EnvGrpc {
    type RunStream = ReplyStream;

    async fn run(
        &self,
        request: Request<Streaming<pb::EnvRequest>>,
    ) -> Result<Response<ReplyStream>, Status> {
        let mut requests = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(REPLY_QUEUE);
        let sessions = self.sessions.clone();
        let run_id = sessions.run_id().to_string();
        let max_envs = sessions.config().max_envs;
        tokio::spawn(async move {
            // The stream's session and its stream number there.
            let mut open: Option<(SessionOpen, u64)> = None;
            while let Some(req) = requests.next().await {
                let answer = match req {
                    Err(status) => {
                        tracing::info!(%status, "env stream failed");
                        break;
                    }
                    Ok(req) => handle(&sessions, &run_id, max_envs, &mut open, req).await,
                };
                let failed = answer.is_err();
                if let Err(e) = &answer {
                    tracing::warn!(error = %e, session = ?open.as_ref().map(|(o, _)| &o.name), "env request refused");
                }
                // A refusal ends the stream with its status; the session stays for a reopen.
                if tx.send(answer.map_err(Status::from)).await.is_err() || failed {
                    break;
                }
            }
        });
        let replies = super::until_stopped(rx, self.stop.clone());
        Ok(Response::new(Box::pin(replies)))
    }
}

/// One request of a stream: an open (answered with the session's worker id and
/// last tick, no envs) or a tick of the open session.
async fn handle(
    sessions: &EnvSessions,
    run_id: &str,
    max_envs: usize,
    open: &mut Option<(SessionOpen, u64)>,
    req: pb::EnvRequest,
) -> crate::Result<pb::EnvReply> {
    match message(req, run_id, max_envs)? {
        EnvMessage::Open(o) => {
            if open.is_some() {
                return Err(ServiceError::InvalidArgument(
                    "a stream opens one session; open another stream for another".into(),
                ));
            }
            let opened = sessions.open(&o).await?;
            let due = sessions.eval();
            let eval_episode = sessions.eval_episodes(&o, &due);
            *open = Some((o, opened.stream));
            Ok(pb::EnvReply {
                tick: opened.last_tick,
                worker_id: opened.worker_id,
                eval: Some(crate::wire::env::eval_due(&due)),
                eval_episode,
                ..pb::EnvReply::default()
            })
        }
        EnvMessage::Tick(tick) => {
            let Some((o, stream)) = open.as_ref() else {
                return Err(ServiceError::FailedPrecondition(
                    "a tick before the stream's open".into(),
                ));
            };
            let r = sessions.tick_from(o, *stream, tick).await?;
            Ok(reply(&r))
        }
    }
}
