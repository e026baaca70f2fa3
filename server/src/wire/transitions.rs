//! Transitions: `PushTransitionsRequest` -> [`OwnedTransition`]s (checked, all
//! or none) and back, for `Learner.PushTransitions` and `ts2c/<run>/transitions`.

use ts2c_proto::v1 as pb;

use super::{check_count, check_floats, check_run, check_unit, check_worker_id};
use crate::error::{Result, ServiceError};
use crate::roles::transition::{DecidedBy, OwnedTransition};
use crate::service::{LearnerHandle, Limits};

/// Checks a push from outside against `handle`'s run (a refusal is counted
/// there) and converts it.
///
/// # Errors
/// As [`transitions`].
pub fn checked(
    req: &pb::PushTransitionsRequest,
    handle: &LearnerHandle,
) -> Result<Vec<OwnedTransition>> {
    transitions(req, handle.run_id(), handle.limits()).inspect_err(|e| {
        handle.refusals().count(e);
        tracing::warn!(error = %e, worker = %req.worker_id, "push refused");
    })
}

/// Checks a push against the run and converts every transition; nothing is
/// returned (or stored) unless all of them are well-formed. When the request
/// names a worker, every transition must carry that id.
///
/// # Errors
/// [`ServiceError::NotFound`] for another run id, [`ServiceError::ResourceExhausted`]
/// for more than `limits.max_batch` transitions, [`ServiceError::InvalidArgument`]
/// for an empty push, a bad or missing worker id, wrong lengths, non-finite
/// values or actions outside [-1, 1].
pub fn transitions(
    req: &pb::PushTransitionsRequest,
    run_id: &str,
    limits: Limits,
) -> Result<Vec<OwnedTransition>> {
    check_run(&req.run_id, run_id, "learner")?;
    check_count(
        req.transitions.len(),
        limits.max_batch,
        "push",
        "transitions",
    )?;
    if !req.worker_id.is_empty() {
        check_worker_id(&req.worker_id)?;
    }
    req.transitions
        .iter()
        .enumerate()
        .map(|(i, t)| transition(i, t, &req.worker_id, limits))
        .collect()
}

/// Checks and converts item `i`; `worker` is the request's worker id (empty: any).
fn transition(
    i: usize,
    t: &pb::Transition,
    worker: &str,
    limits: Limits,
) -> Result<OwnedTransition> {
    check_worker_id(&t.worker_id).map_err(|e| match e {
        ServiceError::InvalidArgument(m) => ServiceError::InvalidArgument(format!("item {i}: {m}")),
        e => e,
    })?;
    if !worker.is_empty() && t.worker_id != worker {
        return Err(ServiceError::InvalidArgument(format!(
            "item {i}: worker_id {:?} in a push from worker {worker:?}",
            t.worker_id
        )));
    }
    let (od, ad) = (limits.obs_dim, limits.act_dim);
    check_floats("obs", i, &t.obs, od)?;
    check_floats("next_obs", i, &t.next_obs, od)?;
    for (name, v) in [
        ("behavior_action", &t.behavior_action),
        ("student_action", &t.student_action),
        ("teacher_action", &t.teacher_action),
    ] {
        check_floats(name, i, v, ad)?;
        check_unit(name, i, v)?;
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
    // Unset (empty) is the student's, as proto3 leaves a field nobody set.
    let branch = if t.branch.is_empty() {
        Some(ts2c_core::Branch::Student)
    } else {
        super::decide::branch_named(&t.branch)
    };
    let branch = branch.ok_or_else(|| {
        ServiceError::InvalidArgument(format!(
            "item {i}: branch {:?} is none of the rule's (student, value_gap, uncertainty, \
             action_unlikely, value_range, always, human)",
            t.branch
        ))
    })?;
    Ok(OwnedTransition {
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
        human_action: t.human_action,
        human_takeover: t.human_takeover,
        decided_by: DecidedBy {
            warmup: t.warmup,
            branch,
            fallback: t.fallback,
        },
    })
}

/// The push that carries `transitions` from `worker` (its batch number is the outbox's to set).
pub fn push_request(
    run_id: &str,
    worker: &str,
    transitions: &[OwnedTransition],
) -> pb::PushTransitionsRequest {
    pb::PushTransitionsRequest {
        run_id: run_id.into(),
        transitions: transitions.iter().map(to_wire).collect(),
        worker_id: worker.into(),
        batch: 0,
    }
}

/// The wire form of one transition.
pub fn to_wire(t: &OwnedTransition) -> pb::Transition {
    pb::Transition {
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
        human_action: t.human_action,
        human_takeover: t.human_takeover,
        branch: super::decide::branch_name(t.decided_by.branch).into(),
        warmup: t.decided_by.warmup,
        fallback: t.decided_by.fallback,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one(worker: &str) -> OwnedTransition {
        OwnedTransition {
            worker_id: worker.into(),
            obs: vec![0.0; 2],
            next_obs: vec![0.0; 2],
            behavior_action: vec![0.1],
            student_action: vec![0.1],
            teacher_action: vec![0.1],
            ..OwnedTransition::default()
        }
    }

    const LIMITS: Limits = Limits {
        obs_dim: 2,
        act_dim: 1,
        max_batch: 8,
    };

    #[test]
    fn a_named_push_carries_only_its_workers_transitions() {
        let good = push_request("r", "w-1", &[one("w-1"), one("w-1")]);
        assert_eq!(transitions(&good, "r", LIMITS).unwrap().len(), 2);
        let mixed = push_request("r", "w-1", &[one("w-1"), one("w-2")]);
        let e = transitions(&mixed, "r", LIMITS).unwrap_err();
        assert!(e.to_string().contains("item 1"), "{e}");
        let bad_name = push_request("r", "w/1", &[one("w-1")]);
        assert!(matches!(
            transitions(&bad_name, "r", LIMITS),
            Err(ServiceError::InvalidArgument(_))
        ));
        // An anonymous push (gRPC) may mix workers; each id is still checked.
        let anonymous = push_request("r", "", &[one("w-1"), one("w-2")]);
        assert_eq!(transitions(&anonymous, "r", LIMITS).unwrap().len(), 2);
        let unnamed_item = push_request("r", "", &[one("")]);
        assert!(transitions(&unnamed_item, "r", LIMITS).is_err());
    }

    #[test]
    fn what_decided_a_transition_goes_over_the_wire_and_an_unknown_branch_is_refused() {
        let decided = OwnedTransition {
            decided_by: DecidedBy {
                warmup: false,
                branch: ts2c_core::Branch::ValueGap,
                fallback: true,
            },
            ..one("w-1")
        };
        let push = push_request("r", "w-1", std::slice::from_ref(&decided));
        assert_eq!(push.transitions[0].branch, "value_gap");
        assert_eq!(transitions(&push, "r", LIMITS).unwrap(), [decided]);
        let mut unnamed = push_request("r", "w-1", &[one("w-1")]);
        unnamed.transitions[0].branch.clear();
        let back = transitions(&unnamed, "r", LIMITS).unwrap();
        assert_eq!(
            back[0].decided_by,
            DecidedBy::default(),
            "empty is the student's"
        );
        unnamed.transitions[0].branch = "teacher".into();
        let e = transitions(&unnamed, "r", LIMITS).unwrap_err();
        assert!(e.to_string().contains("item 0: branch \"teacher\""), "{e}");
    }
}
