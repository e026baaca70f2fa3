//! Decide queries and answers: `DecideRequest` -> [`DecideQuery`] (checked),
//! [`DecideOutcome`] -> `DecideResponse`, and both ways back for workers.

use ts2c_core::{Branch, Decision};
use ts2c_proto::v1 as pb;

use super::{check_count, check_floats, check_run, check_unit};
use crate::error::{Result, ServiceError};
use crate::roles::arbiter::{ArbiterDecision, DecideQuery};
use crate::service::{ArbiterHandle, DecideOutcome, Limits};

/// `reason` of a decision made in warmup.
pub const REASON_WARMUP: &str = "warmup";
/// `reason` of a decision where the fallback drove for the external teacher.
pub const REASON_FALLBACK: &str = "fallback";

/// Checks a request from outside against `handle`'s run (a refusal is counted
/// there) and flattens it into a [`DecideQuery`].
///
/// # Errors
/// As [`query`].
pub fn checked_query(req: &pb::DecideRequest, handle: &ArbiterHandle) -> Result<DecideQuery> {
    query(req, handle.run_id(), handle.limits()).inspect_err(|e| {
        handle.refusals().count(e);
        tracing::warn!(error = %e, worker = %req.worker_id, "decide refused");
    })
}

/// Checks a decide request against the run and flattens it into a [`DecideQuery`].
///
/// # Errors
/// [`ServiceError::NotFound`] for another run id, [`ServiceError::ResourceExhausted`]
/// for a batch over the limit, [`ServiceError::InvalidArgument`] for an empty batch,
/// wrong lengths, non-finite values, actions outside [-1, 1], or teacher actions
/// or samples given for some items only.
pub fn query(req: &pb::DecideRequest, run_id: &str, limits: Limits) -> Result<DecideQuery> {
    check_run(&req.run_id, run_id, "arbiter")?;
    let n = req.items.len();
    check_count(n, limits.max_batch, "batch", "items")?;
    let (od, ad) = (limits.obs_dim, limits.act_dim);
    let first = &req.items[0];
    let k_student = first.student_samples.len() / ad.max(1);
    let k_teacher = first.teacher_samples.len() / ad.max(1);
    let with_teacher = !first.teacher_action.is_empty();
    let mut q = DecideQuery {
        batch: n,
        obs: Vec::with_capacity(n * od),
        student_action: Vec::with_capacity(n * ad),
        episode_step: req.items.iter().map(|i| i.step).collect(),
        teacher_action: with_teacher.then(|| Vec::with_capacity(n * ad)),
        student_samples: (k_student > 0).then(|| Vec::with_capacity(n * k_student * ad)),
        teacher_samples: (k_teacher > 0).then(|| Vec::with_capacity(n * k_teacher * ad)),
        fallback: false,
        env_steps: req.env_steps,
        source: req.worker_id.clone(),
        env_ids: req.items.iter().map(|i| i.env_id).collect(),
        ..DecideQuery::default()
    };
    for (i, item) in req.items.iter().enumerate() {
        append_item(&mut q, i, item, limits, [k_student, k_teacher])?;
    }
    Ok(q)
}

/// Checks item `i` and appends it to `q`; `k` is the sample count of the
/// student and the teacher (from item 0).
fn append_item(
    q: &mut DecideQuery,
    i: usize,
    item: &pb::DecideItem,
    limits: Limits,
    [k_student, k_teacher]: [usize; 2],
) -> Result<()> {
    let (od, ad) = (limits.obs_dim, limits.act_dim);
    check_floats("obs", i, &item.obs, od)?;
    check_floats("student_action", i, &item.student_action, ad)?;
    check_unit("student_action", i, &item.student_action)?;
    q.obs.extend_from_slice(&item.obs);
    q.student_action.extend_from_slice(&item.student_action);
    let optional = [
        (
            "teacher_action",
            &item.teacher_action,
            &mut q.teacher_action,
            1,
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
    ];
    for (name, got, dst, k) in optional {
        let Some(dst) = dst else {
            if got.is_empty() {
                continue;
            }
            return Err(ServiceError::InvalidArgument(format!(
                "item {i}: {name} given, but item 0 has none (all items or none)"
            )));
        };
        check_floats(name, i, got, k * ad)?;
        if name == "teacher_action" {
            check_unit(name, i, got)?;
        }
        dst.extend_from_slice(got);
    }
    Ok(())
}

/// The request a worker sends for `q`.
pub fn request(run_id: &str, worker_id: &str, q: &DecideQuery) -> pb::DecideRequest {
    let od = q.obs.len() / q.batch.max(1);
    let ad = q.student_action.len() / q.batch.max(1);
    let rows = |v: &Option<Vec<f32>>, i: usize, width: usize| {
        v.as_ref()
            .map_or_else(Vec::new, |v| v[i * width..(i + 1) * width].to_vec())
    };
    let k_ad = |v: &Option<Vec<f32>>| v.as_ref().map_or(0, |v| v.len() / q.batch.max(1));
    let items = (0..q.batch)
        .map(|i| pb::DecideItem {
            env_id: q.env_ids.get(i).copied().unwrap_or(i as u32),
            step: q.episode_step.get(i).copied().unwrap_or(0),
            obs: q.obs[i * od..(i + 1) * od].to_vec(),
            student_action: q.student_action[i * ad..(i + 1) * ad].to_vec(),
            teacher_action: rows(&q.teacher_action, i, ad),
            student_samples: rows(&q.student_samples, i, k_ad(&q.student_samples)),
            teacher_samples: rows(&q.teacher_samples, i, k_ad(&q.teacher_samples)),
        })
        .collect();
    pb::DecideRequest {
        run_id: run_id.into(),
        worker_id: worker_id.into(),
        items,
        env_steps: q.env_steps,
    }
}

/// The wire form of a batch of decisions.
pub fn response(outcome: DecideOutcome) -> pb::DecideResponse {
    pb::DecideResponse {
        decisions: outcome.decisions.into_iter().map(decision).collect(),
        warmup: outcome.warmup,
        ensemble_updates: outcome.ensemble_updates,
        eps1: outcome.thresholds.map_or(0.0, |t| t.0),
        eps2: outcome.thresholds.map_or(0.0, |t| t.1),
    }
}

/// The name of a decision's reason on the wire: warmup, fallback, or the rule's branch.
pub fn reason(d: &ArbiterDecision) -> &'static str {
    if d.fallback_drove() {
        return REASON_FALLBACK;
    }
    if d.warmup {
        return REASON_WARMUP;
    }
    branch_name(d.decision.branch)
}

/// The wire name of a rule's branch (the `snake_case` of [`Branch`]).
pub fn branch_name(branch: Branch) -> &'static str {
    match branch {
        Branch::Student => "student",
        Branch::ValueGap => "value_gap",
        Branch::Uncertainty => "uncertainty",
        Branch::ActionUnlikely => "action_unlikely",
        Branch::ValueRange => "value_range",
        Branch::Always => "always",
        Branch::Human => "human",
    }
}

/// The branch of wire name `name` ([`branch_name`]'s inverse).
pub fn branch_named(name: &str) -> Option<Branch> {
    const BRANCHES: [Branch; 7] = [
        Branch::Student,
        Branch::ValueGap,
        Branch::Uncertainty,
        Branch::ActionUnlikely,
        Branch::ValueRange,
        Branch::Always,
        Branch::Human,
    ];
    BRANCHES.into_iter().find(|b| branch_name(*b) == name)
}

/// The wire form of one decision.
pub fn decision(d: ArbiterDecision) -> pb::Decision {
    pb::Decision {
        reason: reason(&d).into(),
        takeover: d.decision.takeover,
        q_teacher_mean: d.decision.q_teacher_mean.unwrap_or(0.0),
        q_student_mean: d.decision.q_student_mean.unwrap_or(0.0),
        q_student_var: d.decision.q_student_var.unwrap_or(0.0),
        mean_dq: d.decision.mean_dq.unwrap_or(0.0),
        human: d.human,
        action: d.action,
        teacher_action: d.teacher_action,
    }
}

/// Reads an arbiter's answer to a worker's query of `batch` states of `act_dim` actions.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] when the answer does not fit the query.
pub fn outcome(resp: pb::DecideResponse, batch: usize, act_dim: usize) -> Result<DecideOutcome> {
    if resp.decisions.len() != batch {
        return Err(ServiceError::InvalidArgument(format!(
            "{} decisions for {batch} states",
            resp.decisions.len()
        )));
    }
    let decisions = resp
        .decisions
        .into_iter()
        .enumerate()
        .map(|(i, d)| {
            check_floats("action", i, &d.action, act_dim)?;
            check_floats("teacher_action", i, &d.teacher_action, act_dim)?;
            // "warmup" and "fallback" name no branch: the teacher drove (`Always`).
            let branch = branch_named(&d.reason).unwrap_or(Branch::Always);
            Ok(ArbiterDecision {
                warmup: resp.warmup,
                fallback: d.reason == REASON_FALLBACK,
                decision: Decision {
                    mean_dq: Some(d.mean_dq),
                    q_teacher_mean: Some(d.q_teacher_mean),
                    q_student_mean: Some(d.q_student_mean),
                    q_student_var: Some(d.q_student_var),
                    ..Decision::plain(d.takeover, branch)
                },
                human: d.human,
                action: d.action,
                teacher_action: d.teacher_action,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(DecideOutcome {
        decisions,
        warmup: resp.warmup,
        ensemble_updates: resp.ensemble_updates,
        thresholds: (resp.eps1 != 0.0 || resp.eps2 != 0.0).then_some((resp.eps1, resp.eps2)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_query_survives_the_wire_both_ways() {
        let q = DecideQuery {
            batch: 2,
            obs: vec![0.1, 0.2, 0.3, 0.4],
            student_action: vec![0.5, -0.5],
            episode_step: vec![3, 7],
            teacher_action: Some(vec![0.1, 0.9]),
            source: "w".into(),
            env_ids: vec![0, 1],
            ..DecideQuery::default()
        };
        let limits = Limits {
            obs_dim: 2,
            act_dim: 1,
            max_batch: 4,
        };
        let back = query(&request("r", "w", &q), "r", limits).unwrap();
        assert_eq!(back, q);
    }

    #[test]
    fn every_reason_reads_back_as_its_decision() {
        let d = |warmup, fallback, takeover, branch| ArbiterDecision {
            action: vec![0.0],
            teacher_action: vec![0.0],
            decision: Decision::plain(takeover, branch),
            warmup,
            fallback,
            human: false,
        };
        let decisions = vec![
            d(false, false, true, Branch::ValueGap),
            d(false, false, true, Branch::Uncertainty),
            d(false, false, false, Branch::Student),
            d(false, true, true, Branch::ValueGap),
        ];
        let wire = response(DecideOutcome {
            decisions: decisions.clone(),
            warmup: false,
            ensemble_updates: 3,
            thresholds: Some((0.75, 2.5)),
        });
        let reasons: Vec<&str> = wire.decisions.iter().map(|d| d.reason.as_str()).collect();
        assert_eq!(reasons, ["value_gap", "uncertainty", "student", "fallback"]);
        let back = outcome(wire, 4, 1).unwrap();
        for (a, b) in back.decisions.iter().zip(&decisions) {
            assert_eq!(a.decision.takeover, b.decision.takeover);
            assert_eq!(a.fallback_drove(), b.fallback_drove());
        }
        assert_eq!(back.decisions[1].decision.branch, Branch::Uncertainty);
        assert_eq!(back.thresholds, Some((0.75, 2.5)));
    }
}
