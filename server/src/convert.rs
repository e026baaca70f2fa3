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

/// Checks a decide request against the run and flattens it into a [`DecideQuery`].
///
/// # Errors
/// [`ServiceError::NotFound`] for another run id, [`ServiceError::ResourceExhausted`]
/// for a batch over the limit, [`ServiceError::InvalidArgument`] for an empty batch,
/// wrong lengths, non-finite values, actions outside [-1, 1], or teacher actions
/// or samples given for some items only.
pub fn decide_query(req: &pb::DecideRequest, run_id: &str, limits: Limits) -> Result<DecideQuery> {
    if req.run_id != run_id {
        return Err(ServiceError::NotFound(format!(
            "run {:?} (this arbiter serves run {run_id:?})",
            req.run_id
        )));
    }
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
