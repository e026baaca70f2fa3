//! Protobuf <-> domain conversions, with every check of outside input in one place.

use ts2c_proto::v1 as pb;

use crate::arbiter::{ArbiterDecision, DecideQuery};
use crate::error::{Result, ServiceError};

/// Limits a query is checked against.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Observation width of the run.
    pub obs_dim: usize,
    /// Action width of the run.
    pub act_dim: usize,
    /// Largest batch accepted.
    pub max_batch: usize,
}

/// A worker id names a zenoh key (`ts2c/<run>/acks/<worker>`): letters, digits, `-`, `_`, `.`.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] naming the first bad character.
pub fn check_worker_id(id: &str) -> Result<()> {
    if id.len() > 128 {
        return Err(ServiceError::InvalidArgument(format!(
            "worker_id of {} bytes exceeds 128",
            id.len()
        )));
    }
    match id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')))
    {
        Some(c) => Err(ServiceError::InvalidArgument(format!(
            "worker_id {id:?} has {c:?}; use letters, digits, '-', '_' and '.'"
        ))),
        None => Ok(()),
    }
}

fn check_floats(what: &str, index: usize, v: &[f32], want: usize) -> Result<()> {
    if v.len() != want {
        return Err(ServiceError::InvalidArgument(format!(
            "item {index}: {what} has {} values, expected {want}",
            v.len()
        )));
    }
    if let Some(j) = v.iter().position(|x| !x.is_finite()) {
        return Err(ServiceError::InvalidArgument(format!(
            "item {index}: {what}[{j}] is {} (must be finite)",
            v[j]
        )));
    }
    Ok(())
}

/// NOT_FOUND unless a request's run id is the one this `service` serves.
///
/// # Errors
/// [`ServiceError::NotFound`] naming both ids.
pub fn check_run(requested: &str, served: &str, service: &str) -> Result<()> {
    if requested == served {
        return Ok(());
    }
    Err(ServiceError::NotFound(format!(
        "run {requested:?} (this {service} serves run {served:?})"
    )))
}

/// Checks a decide request against the run and flattens it into a [`DecideQuery`].
///
/// # Errors
/// [`ServiceError::NotFound`] for another run id, [`ServiceError::ResourceExhausted`]
/// for a batch over the limit, [`ServiceError::InvalidArgument`] for an empty batch,
/// wrong lengths, non-finite values, actions outside [-1, 1], or teacher actions
/// or samples given for some items only.
pub fn decide_query(req: &pb::DecideRequest, run_id: &str, limits: Limits) -> Result<DecideQuery> {
    check_run(&req.run_id, run_id, "arbiter")?;
    let n = req.items.len();
    if n == 0 {
        return Err(ServiceError::InvalidArgument("empty batch".into()));
    }
    if n > limits.max_batch {
        return Err(ServiceError::ResourceExhausted(format!(
            "batch of {n} items exceeds the limit of {}",
            limits.max_batch
        )));
    }
    let (od, ad) = (limits.obs_dim, limits.act_dim);
    let with_teacher = !req.items[0].teacher_action.is_empty();
    let k_student = req.items[0].student_samples.len() / ad.max(1);
    let k_teacher = req.items[0].teacher_samples.len() / ad.max(1);
    let mut q = DecideQuery {
        batch: n,
        obs: Vec::with_capacity(n * od),
        student_action: Vec::with_capacity(n * ad),
        teacher_action: with_teacher.then(|| Vec::with_capacity(n * ad)),
        student_samples: (k_student > 0).then(|| Vec::with_capacity(n * k_student * ad)),
        teacher_samples: (k_teacher > 0).then(|| Vec::with_capacity(n * k_teacher * ad)),
    };
    for (i, item) in req.items.iter().enumerate() {
        check_floats("obs", i, &item.obs, od)?;
        check_floats("student_action", i, &item.student_action, ad)?;
        q.obs.extend_from_slice(&item.obs);
        q.student_action.extend_from_slice(&item.student_action);
        for (name, got, dst, k) in [
            (
                "teacher_action",
                &item.teacher_action,
                &mut q.teacher_action,
                usize::from(with_teacher),
            ),
            (
                "student_samples",
                &item.student_samples,
                &mut q.student_samples,
                k_student,
            ),
            (
                "teacher_samples",
                &item.teacher_samples,
                &mut q.teacher_samples,
                k_teacher,
            ),
        ] {
            match dst {
                Some(dst) => {
                    check_floats(name, i, got, k * ad)?;
                    dst.extend_from_slice(got);
                }
                None if !got.is_empty() => {
                    return Err(ServiceError::InvalidArgument(format!(
                        "item {i}: {name} given, but item 0 has none (all items or none)"
                    )));
                }
                None => {}
            }
        }
    }
    for (name, v) in [
        ("student_action", Some(&q.student_action)),
        ("teacher_action", q.teacher_action.as_ref()),
    ] {
        if let Some(j) = v.and_then(|v| v.iter().position(|a| a.abs() > 1.0)) {
            return Err(ServiceError::InvalidArgument(format!(
                "item {}: {name} outside [-1, 1]",
                j / ad
            )));
        }
    }
    Ok(q)
}

/// The wire form of a batch of decisions.
pub fn decide_response(
    decisions: Vec<ArbiterDecision>,
    warmup: bool,
    ensemble_updates: u64,
) -> pb::DecideResponse {
    pb::DecideResponse {
        decisions: decisions.into_iter().map(decision).collect(),
        warmup,
        ensemble_updates,
    }
}

fn decision(d: ArbiterDecision) -> pb::Decision {
    let reason = if d.warmup {
        "warmup".to_string()
    } else {
        serde_json::to_value(d.decision.branch)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default()
    };
    pb::Decision {
        action: d.action,
        takeover: d.decision.takeover,
        teacher_action: d.teacher_action,
        q_teacher_mean: d.decision.q_teacher_mean.unwrap_or(0.0),
        q_student_mean: d.decision.q_student_mean.unwrap_or(0.0),
        q_student_var: d.decision.q_student_var.unwrap_or(0.0),
        reason,
        mean_dq: d.decision.mean_dq.unwrap_or(0.0),
    }
}

/// Checks a push against the run and converts every transition; nothing is
/// returned (or stored) unless all of them are well-formed.
///
/// # Errors
/// [`ServiceError::NotFound`] for another run id, [`ServiceError::ResourceExhausted`]
/// for more than `max_push` transitions, [`ServiceError::InvalidArgument`] for an
/// empty push, a missing worker id, wrong lengths, non-finite values or actions
/// outside [-1, 1].
pub fn transitions(
    req: &pb::PushTransitionsRequest,
    run_id: &str,
    limits: Limits,
    max_push: usize,
) -> Result<Vec<crate::learner::OwnedTransition>> {
    check_run(&req.run_id, run_id, "learner")?;
    let n = req.transitions.len();
    if n == 0 {
        return Err(ServiceError::InvalidArgument("empty push".into()));
    }
    if n > max_push {
        return Err(ServiceError::ResourceExhausted(format!(
            "push of {n} transitions exceeds the limit of {max_push}"
        )));
    }
    let (od, ad) = (limits.obs_dim, limits.act_dim);
    req.transitions
        .iter()
        .enumerate()
        .map(|(i, t)| {
            if t.worker_id.is_empty() {
                return Err(ServiceError::InvalidArgument(format!(
                    "item {i}: worker_id is empty"
                )));
            }
            check_worker_id(&t.worker_id)
                .map_err(|e| ServiceError::InvalidArgument(format!("item {i}: {e}")))?;
            check_floats("obs", i, &t.obs, od)?;
            check_floats("next_obs", i, &t.next_obs, od)?;
            for (name, v) in [
                ("behavior_action", &t.behavior_action),
                ("student_action", &t.student_action),
                ("teacher_action", &t.teacher_action),
            ] {
                check_floats(name, i, v, ad)?;
                if v.iter().any(|a| a.abs() > 1.0) {
                    return Err(ServiceError::InvalidArgument(format!(
                        "item {i}: {name} outside [-1, 1]"
                    )));
                }
            }
            if !t.next_teacher_action.is_empty() {
                check_floats("next_teacher_action", i, &t.next_teacher_action, ad)?;
            }
            for (name, v) in [("reward", t.reward), ("cost", t.cost)] {
                if !v.is_finite() {
                    return Err(ServiceError::InvalidArgument(format!(
                        "item {i}: {name} is {v} (must be finite)"
                    )));
                }
            }
            Ok(crate::learner::OwnedTransition {
                worker_id: t.worker_id.clone(),
                env_id: t.env_id,
                seq: t.seq,
                obs: t.obs.clone(),
                next_obs: t.next_obs.clone(),
                behavior_action: t.behavior_action.clone(),
                student_action: t.student_action.clone(),
                teacher_action: t.teacher_action.clone(),
                next_teacher_action: t.next_teacher_action.clone(),
                reward: t.reward,
                cost: t.cost,
                terminated: t.terminated,
                truncated: t.truncated,
                takeover: t.takeover,
                takeover_next: t.takeover_next,
            })
        })
        .collect()
}

/// Converts transitions to their wire form (for `Learner.PushTransitions` or zenoh).
pub fn transitions_to_wire(transitions: &[crate::learner::OwnedTransition]) -> Vec<pb::Transition> {
    transitions
        .iter()
        .map(|t| pb::Transition {
            worker_id: t.worker_id.clone(),
            env_id: t.env_id,
            seq: t.seq,
            obs: t.obs.clone(),
            next_obs: t.next_obs.clone(),
            behavior_action: t.behavior_action.clone(),
            student_action: t.student_action.clone(),
            teacher_action: t.teacher_action.clone(),
            reward: t.reward,
            cost: t.cost,
            terminated: t.terminated,
            truncated: t.truncated,
            takeover: t.takeover,
            takeover_next: t.takeover_next,
            next_teacher_action: t.next_teacher_action.clone(),
        })
        .collect()
}
