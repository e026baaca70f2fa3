//! Env.Run's messages: `EnvRequest` -> the session to open or the [`Tick`]
//! to apply (checked against the run), the session's answer -> `EnvReply`.

use ts2c_proto::v1 as pb;

use super::{check_count, check_run, decide};
use crate::error::{Result, ServiceError};
use crate::roles::env_session::{EnvItem, EnvMode, EnvReport, Tick, TickAnswer};
use crate::service::{EvalDue, SessionOpen, TickReply};

/// What one `EnvRequest` asks for.
#[derive(Debug)]
pub enum EnvMessage {
    /// Open or resume a session of the run.
    Open(SessionOpen),
    /// A tick of the open session.
    Tick(Tick),
}

/// Reads one request of a stream of run `run_id`; ticks of at most `max_envs` envs.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for a request with no body, an unknown
/// mode or a tick with no envs; [`ServiceError::NotFound`] for another run;
/// [`ServiceError::ResourceExhausted`] for a tick over `max_envs`.
/// (Lengths and values are checked by the session, which knows its envs.)
pub fn message(req: pb::EnvRequest, run_id: &str, max_envs: usize) -> Result<EnvMessage> {
    match req.body {
        None => Err(ServiceError::InvalidArgument(
            "an EnvRequest needs an open or a tick".into(),
        )),
        Some(pb::env_request::Body::Open(open)) => {
            check_run(&open.run_id, run_id, "server")?;
            let mode = match pb::EnvMode::try_from(open.mode) {
                Ok(pb::EnvMode::Train) => EnvMode::Train,
                Ok(pb::EnvMode::Test) => EnvMode::Test,
                Ok(pb::EnvMode::Teacher) => EnvMode::Teacher,
                Err(_) => {
                    return Err(ServiceError::InvalidArgument(format!(
                        "unknown env mode {}",
                        open.mode
                    )));
                }
            };
            Ok(EnvMessage::Open(SessionOpen {
                name: open.session,
                num_envs: open.num_envs as usize,
                mode,
            }))
        }
        Some(pb::env_request::Body::Tick(tick)) => {
            check_count(tick.envs.len(), max_envs, "tick", "envs")?;
            Ok(EnvMessage::Tick(Tick {
                tick: tick.tick,
                items: tick.envs.into_iter().map(item).collect(),
            }))
        }
    }
}

fn item(r: pb::EnvReport) -> EnvItem {
    let report = if r.reset {
        EnvReport::Reset { obs: r.obs }
    } else {
        EnvReport::Step {
            next_obs: r.obs,
            reward: r.reward,
            cost: r.cost,
            terminated: r.terminated,
            truncated: r.truncated,
            reset_obs: (!r.reset_obs.is_empty()).then_some(r.reset_obs),
        }
    };
    EnvItem {
        env_id: r.env_id,
        report,
        teacher_action: (!r.teacher_action.is_empty()).then_some(r.teacher_action),
    }
}

/// The wire form of a session's answer.
pub fn reply(r: &TickReply) -> pb::EnvReply {
    pb::EnvReply {
        tick: r.answer.tick,
        envs: actions(&r.answer),
        policy_version: r.policy_version,
        warmup: r.warmup,
        worker_id: r.worker_id.clone(),
        eval: Some(eval_due(&r.eval)),
        eval_episode: r.eval_episode.clone(),
    }
}

/// The wire form of the evaluation a run waits for.
pub fn eval_due(d: &EvalDue) -> pb::EvalDue {
    pb::EvalDue {
        step: d.step,
        episodes: d.episodes,
        teacher_episodes: d.teacher_episodes,
        final_eval: d.final_eval,
        run_finished: d.run_finished,
        episodes_in: d.episodes_in,
        teacher_episodes_in: d.teacher_episodes_in,
    }
}

/// Reads [`eval_due`]'s message back.
pub fn read_eval_due(d: &pb::EvalDue) -> EvalDue {
    EvalDue {
        step: d.step,
        episodes: d.episodes,
        teacher_episodes: d.teacher_episodes,
        final_eval: d.final_eval,
        run_finished: d.run_finished,
        episodes_in: d.episodes_in,
        teacher_episodes_in: d.teacher_episodes_in,
    }
}

fn actions(answer: &TickAnswer) -> Vec<pb::EnvAction> {
    answer
        .envs
        .iter()
        .map(|e| pb::EnvAction {
            env_id: e.env_id,
            action: e
                .decision
                .as_ref()
                .map_or_else(Vec::new, |d| d.action.clone()),
            decision: e.decision.clone().map(decide::decision),
            student_action: e.student_action.clone(),
        })
        .collect()
}
