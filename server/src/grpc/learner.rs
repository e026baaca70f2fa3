//! `ts2c.v1.Learner`: PushTransitions, GetPolicy and Stats over a [`LearnerHandle`].

use prost::Message;
use tonic::{Request, Response, Status};
use ts2c_proto::v1 as pb;

use crate::service::LearnerHandle;
use crate::wire;

/// The `ts2c.v1.Learner` service.
pub struct LearnerGrpc {
    handle: LearnerHandle,
}

impl LearnerGrpc {
    /// The service over `handle`.
    pub fn new(handle: LearnerHandle) -> Self {
        Self { handle }
    }
}

#[tonic::async_trait]
impl ts2c_proto::v1::learner_server::Learner for LearnerGrpc {
    async fn push_transitions(
        &self,
        request: Request<pb::PushTransitionsRequest>,
    ) -> Result<Response<pb::PushTransitionsResponse>, Status> {
        let req = request.get_ref();
        wire::check_size(req.encoded_len()).inspect_err(|e| self.handle.refusals().count(e))?;
        let batch = wire::transitions::checked(req, &self.handle)?;
        let ack = self.handle.push(batch).await?;
        Ok(Response::new(pb::PushTransitionsResponse {
            accepted: ack.accepted,
            duplicates: ack.duplicates,
        }))
    }

    async fn get_policy(
        &self,
        request: Request<pb::GetPolicyRequest>,
    ) -> Result<Response<pb::Policy>, Status> {
        let req = request.get_ref();
        wire::check_run(&req.run_id, self.handle.run_id(), "learner")?;
        let (version, bytes) = self.handle.policy().await?;
        Ok(Response::new(wire::status::policy(
            version,
            bytes,
            req.newer_than,
        )))
    }

    async fn stats(
        &self,
        request: Request<pb::StatsRequest>,
    ) -> Result<Response<pb::LearnerStats>, Status> {
        wire::check_run(&request.get_ref().run_id, self.handle.run_id(), "learner")?;
        let status = self.handle.status().await?;
        Ok(Response::new(wire::status::learner_stats(&status, false)))
    }
}
