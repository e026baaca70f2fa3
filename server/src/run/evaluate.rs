//! The one evaluator per task: a policy (deterministic, `tanh(mean)`) or a
//! built-in teacher on held-out seeds, one episode per seed. A run's report
//! and `ts2c eval` both score through here, so they agree.

use std::cell::RefCell;
use std::ops::Range;

use ts2c_core::{PolicyCache, SquashedGaussian};
use ts2c_sim::driving::{self, DrivingConfig, EvalSummary, RuleTeacher, Teacher};
use ts2c_sim::pendulum_teacher::PendulumTeacher;
use ts2c_sim::{BatchedEnv, Pendulum, StepBatch};

use crate::error::{Result, ServiceError};
use crate::roles::task::{Score, Task};

/// Who acts in an evaluation.
pub enum Actor<'a> {
    /// A policy, driven deterministically.
    Policy(&'a SquashedGaussian<f32>),
    /// A built-in teacher of the task, by name.
    Teacher(&'a str),
}

impl From<&EvalSummary> for Score {
    fn from(s: &EvalSummary) -> Self {
        Self {
            reward: s.mean_reward,
            success: s.success_rate,
            cost: s.mean_cost,
        }
    }
}

/// The first `episodes` of `task`'s held-out seeds.
pub fn test_seeds(task: Task, episodes: u64) -> Range<u64> {
    let all = task.test_seeds();
    all.start..(all.start + episodes.max(1))
}

fn bad(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::InvalidArgument(e.to_string())
}

/// Scores `actor` on `task`, one episode per seed of `seeds`; `horizon`
/// overrides the test horizon (driving; Pendulum's is fixed at 200).
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for an unknown teacher, a policy of other
/// dimensions or a seed without a scene.
pub fn evaluate(
    task: Task,
    actor: &Actor<'_>,
    seeds: Range<u64>,
    horizon: Option<u32>,
) -> Result<EvalSummary> {
    let (od, ad) = task.native_dims()?;
    if let Actor::Policy(p) = actor
        && (p.obs_dim(), p.act_dim()) != (od, ad)
    {
        return Err(bad(format!(
            "policy is obs {} / act {}, {task} needs obs {od} / act {ad}",
            p.obs_dim(),
            p.act_dim(),
        )));
    }
    if let Actor::Teacher(name) = actor {
        task.check_teacher(name, (od, ad))?;
    }
    match task {
        Task::Driving => evaluate_driving(actor, seeds, horizon),
        Task::Pendulum => evaluate_pendulum(actor, seeds),
        Task::Remote => Err(task.not_native()),
    }
}

fn evaluate_driving(
    actor: &Actor<'_>,
    seeds: Range<u64>,
    horizon: Option<u32>,
) -> Result<EvalSummary> {
    let mut cfg = DrivingConfig::test();
    if let Some(h) = horizon {
        cfg.horizon = h;
    }
    match actor {
        Actor::Teacher(name) => {
            let teacher = RefCell::new(RuleTeacher::named(name).map_err(bad)?);
            driving::evaluate(
                &cfg,
                seeds,
                |scene, _, a| teacher.borrow_mut().act(scene, a),
                || teacher.borrow_mut().reset(),
            )
        }
        Actor::Policy(policy) => {
            let mut cache = PolicyCache::default();
            driving::evaluate(
                &cfg,
                seeds,
                |_, obs, a| policy.deterministic(obs, 1, &mut cache, a),
                || {},
            )
        }
    }
    .map_err(bad)
}

fn evaluate_pendulum(actor: &Actor<'_>, seeds: Range<u64>) -> Result<EvalSummary> {
    let mut cache = PolicyCache::default();
    let teacher = match actor {
        Actor::Teacher(name) => Some(PendulumTeacher::named(name).map_err(bad)?),
        Actor::Policy(_) => None,
    };
    let mut act = |obs: &[f32], out: &mut [f32]| match (actor, &teacher) {
        (_, Some(t)) => t.act(obs, 1, out),
        (Actor::Policy(p), None) => p.deterministic(obs, 1, &mut cache, out),
        // Not reached: a teacher actor has its teacher (built above).
        (Actor::Teacher(_), None) => out.fill(0.0),
    };
    let mut returns = Vec::new();
    for seed in seeds {
        let mut env = Pendulum::new(1).map_err(bad)?;
        let mut obs = [0.0f32; 3];
        env.reset(seed, &mut obs);
        let (mut out, mut ret) = (StepBatch::default(), 0.0);
        let (mut unit, mut torque) = ([0.0f32], [0.0f32]);
        for _ in 0..ts2c_sim::pendulum::HORIZON {
            act(&obs, &mut unit);
            env.action_space().from_unit(&unit, &mut torque);
            env.step(&torque, &mut out).map_err(bad)?;
            ret += f64::from(out.reward[0]);
            obs.copy_from_slice(&out.obs);
        }
        returns.push(ret);
    }
    let k = returns.len().max(1) as f64;
    let mean = returns.iter().sum::<f64>() / k;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / k;
    Ok(EvalSummary {
        episodes: returns.len(),
        mean_reward: mean,
        std_reward: var.sqrt(),
        mean_length: f64::from(ts2c_sim::pendulum::HORIZON),
        ..EvalSummary::default()
    })
}
