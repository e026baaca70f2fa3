//! One entry point per decoder of outside input, as the fuzz targets in
//! `fuzz/` call them and as `tests/tests/fuzz_corpus.rs` replays the corpus
//! they found: each takes arbitrary bytes, decodes and checks them exactly as
//! the services do, and must return (an error is fine), never panic or hang.

use prost::Message;
use ts2c_proto::v1 as pb;

use crate::roles::env_session::{EnvMode, EnvSession};
use crate::service::Limits;

/// The limits the decoders are checked against: Pendulum-sized envs.
const LIMITS: Limits = Limits {
    obs_dim: 3,
    act_dim: 1,
    max_batch: 64,
};

/// A decoder under test: arbitrary bytes in, nothing out.
pub type Decoder = fn(&[u8]);

/// The targets, by name (`cargo fuzz run <name>`; the corpus in `fuzz/corpus/<name>/`).
pub const TARGETS: [(&str, Decoder); 8] = [
    ("decide_request", decide_request),
    ("push_transitions", push_transitions),
    ("env_request", env_request),
    ("teacher_reply", teacher_reply),
    ("policy_safetensors", policy_safetensors),
    ("checkpoint_files", checkpoint_files),
    ("ack_journal", ack_journal),
    ("config_toml", config_toml),
];

/// `Arbiter.Decide` and `ts2c/<run>/decide`: a request checked into a query.
pub fn decide_request(bytes: &[u8]) {
    if let Ok(req) = pb::DecideRequest::decode(bytes) {
        let _ = crate::wire::decide::query(&req, "fuzz", LIMITS);
    }
}

/// `Learner.PushTransitions` and `ts2c/<run>/transitions`: a push checked into
/// transitions, then stored by a small learner (seqs, duplicates, gaps).
pub fn push_transitions(bytes: &[u8]) {
    let Ok(req) = pb::PushTransitionsRequest::decode(bytes) else {
        return;
    };
    let Ok(batch) = crate::wire::transitions::transitions(&req, "fuzz", LIMITS) else {
        return;
    };
    let learner = crate::roles::learner::Learner::new(crate::roles::learner::LearnerConfig {
        obs_dim: LIMITS.obs_dim,
        act_dim: LIMITS.act_dim,
        replay_capacity: 128,
        sac: ts2c_core::SacConfig {
            hidden: vec![4],
            batch_size: 4,
            ..ts2c_core::SacConfig::default()
        },
        ..crate::roles::learner::LearnerConfig::default()
    });
    if let Ok(mut learner) = learner {
        let _ = learner.push(batch);
    }
}

/// `Env.Run`: a request read as an open or a tick, a tick planned by a session.
pub fn env_request(bytes: &[u8]) {
    let Ok(req) = pb::EnvRequest::decode(bytes) else {
        return;
    };
    if let Ok(crate::wire::env::EnvMessage::Tick(tick)) = crate::wire::env::message(req, "fuzz", 8)
        && let Ok(session) =
            EnvSession::new("fuzz-0", 4, LIMITS.obs_dim, LIMITS.act_dim, EnvMode::Train)
    {
        let _ = session.plan(tick);
    }
}

/// `Teacher.Connect`: a reply and the check of its action for a batch of 2.
pub fn teacher_reply(bytes: &[u8]) {
    if let Ok(reply) = pb::TeacherReply::decode(bytes) {
        let answer = crate::service::teacher_link::TeacherAnswer::from_reply(reply);
        let _ = crate::service::teacher_link::valid_answer(&answer, 2, LIMITS.act_dim);
    }
}

/// `GetPolicy` and policy files: safetensors bytes read as a policy.
pub fn policy_safetensors(bytes: &[u8]) {
    let policy = pb::Policy {
        version: 1,
        safetensors: bytes.to_vec(),
    };
    let _ = crate::wire::status::decode_policy(&policy);
}

/// A role's checkpoint: the state file (its counters' JSON) and the replay store file.
pub fn checkpoint_files(bytes: &[u8]) {
    if let Ok(ck) = ts2c_core::Checkpoint::from_bytes(bytes)
        && let Ok(json) = ck.meta::<String>("counters")
    {
        let _ = serde_json::from_str::<serde_json::Value>(&json);
    }
    let _ = ts2c_core::ReplayStore::<f32>::from_bytes(bytes, 64, "fuzz");
}

/// The learner's journal of acknowledged transitions.
pub fn ack_journal(bytes: &[u8]) {
    let _ = crate::service::journal::records(bytes, std::path::Path::new("fuzz"), "fuzz", LIMITS);
}

/// A run config: TOML parsed and validated.
pub fn config_toml(bytes: &[u8]) {
    if let Ok(text) = std::str::from_utf8(bytes)
        && let Ok(cfg) = toml::from_str::<crate::run::TrainConfig>(text)
    {
        let _ = cfg.validate();
    }
}
