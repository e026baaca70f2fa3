//! Policies and stats on the wire: the learner's `Policy` and `LearnerStats`,
//! the arbiter's `ArbiterStats`.

use ts2c_core::{Checkpoint, SquashedGaussian};
use ts2c_proto::v1 as pb;

use crate::error::Result;
use crate::roles::worker::DecisionCounts;
use crate::service::{ArbiterStatus, LearnerStatus};

/// The `Policy` message for version `version`; its bytes are left out when the
/// version is not above `newer_than` (`newer_than = 0` always gets the bytes).
pub fn policy(version: u64, safetensors: Vec<u8>, newer_than: u64) -> pb::Policy {
    let send = newer_than == 0 || version > newer_than;
    pb::Policy {
        version,
        safetensors: if send { safetensors } else { Vec::new() },
    }
}

/// The policy in a learner's `Policy` message.
///
/// # Errors
/// [`crate::ServiceError::Core`] when the bytes hold no policy.
pub fn decode_policy(policy: &pb::Policy) -> Result<SquashedGaussian<f32>> {
    let ck = Checkpoint::from_bytes(&policy.safetensors)?;
    Ok(SquashedGaussian::from_checkpoint(&ck)?)
}

/// The learner's status as `LearnerStats` (`finished`: the run is over).
pub fn learner_stats(s: &LearnerStatus, finished: bool) -> pb::LearnerStats {
    let c = &s.counters;
    pb::LearnerStats {
        updates: c.updates,
        env_steps: c.accepted,
        replay_len: s.replay_len,
        critic_loss: s.last.critic_loss,
        actor_loss: s.last.actor_loss,
        alpha: s.last.alpha,
        rejected: s.refused,
        takeover_next: c.takeover_next,
        policy_version: c.policy_version,
        updates_owed: s.updates_owed,
        finished,
        undecodable: ts2c_proto::codec::undecodable_messages(),
        takeover_starts: c.takeover_starts,
        episodes: c.episodes,
        egpo_lambda: s.last.lambda,
        stored_by_worker: s.stored_by_worker.clone().into_iter().collect(),
        human_actions: c.human_actions,
        human_takeovers: c.human_takeovers,
        decided: decided_map(&c.decided),
        cost_warmup: c.cost_warmup,
        cost_after_warmup: c.cost_after_warmup,
    }
}

/// `LearnerStats.decided`: the counts by their `metrics.csv` names.
pub fn decided_map(d: &DecisionCounts) -> std::collections::HashMap<String, u64> {
    d.named()
        .into_iter()
        .map(|(name, n)| (name.to_owned(), n))
        .collect()
}

/// The stored transitions' decision counts in `stats` (missing names count 0).
pub fn learner_decisions(stats: &pb::LearnerStats) -> DecisionCounts {
    DecisionCounts::from_values(
        DecisionCounts::default()
            .named()
            .map(|(name, _)| stats.decided.get(name).copied().unwrap_or(0)),
    )
}

/// The arbiter's status as `ArbiterStats`.
pub fn arbiter_stats(s: &ArbiterStatus) -> pb::ArbiterStats {
    let (c, t) = (&s.counters, &s.teacher);
    pb::ArbiterStats {
        decided: c.decided,
        takeovers: c.takeovers,
        transitions: c.transitions,
        ensemble_updates: c.ensemble_updates,
        fallbacks: c.fallbacks,
        refused_invalid_argument: s.refused_invalid_argument,
        refused_resource_exhausted: s.refused_resource_exhausted,
        refused_not_found: s.refused_not_found,
        teacher_answered: t.answered,
        teacher_late: t.late,
        teacher_absent: t.absent,
        teacher_invalid: t.invalid,
        teacher_connections: t.connections,
        undecodable: ts2c_proto::codec::undecodable_messages(),
    }
}
