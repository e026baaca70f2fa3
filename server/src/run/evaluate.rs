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
use crate::roles::calibration::quantile;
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

pub(crate) fn bad(e: impl std::fmt::Display) -> ServiceError {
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
    if let Actor::Policy(p) = actor {
        check_policy(task, p)?;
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

/// Refuses a policy of other dimensions than `task`'s.
pub(crate) fn check_policy(task: Task, policy: &SquashedGaussian<f32>) -> Result<()> {
    let (od, ad) = task.native_dims()?;
    if (policy.obs_dim(), policy.act_dim()) != (od, ad) {
        return Err(bad(format!(
            "policy is obs {} / act {}, {task} needs obs {od} / act {ad}",
            policy.obs_dim(),
            policy.act_dim(),
        )));
    }
    Ok(())
}

/// The driving test scenes, with `horizon` instead of the test horizon when given.
pub(crate) fn driving_test_config(horizon: Option<u32>) -> DrivingConfig {
    let mut cfg = DrivingConfig::test();
    if let Some(h) = horizon {
        cfg.horizon = h;
    }
    cfg
}

fn evaluate_driving(
    actor: &Actor<'_>,
    seeds: Range<u64>,
    horizon: Option<u32>,
) -> Result<EvalSummary> {
    let cfg = driving_test_config(horizon);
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
    let returns = pendulum_returns(seeds, |obs: &[f32], out: &mut [f32]| {
        match (actor, &teacher) {
            (_, Some(t)) => t.act(obs, 1, out),
            (Actor::Policy(p), None) => p.deterministic(obs, 1, &mut cache, out),
            // Not reached: a teacher actor has its teacher (built above).
            (Actor::Teacher(_), None) => out.fill(0.0),
        }
    })?;
    Ok(pendulum_summary(&returns))
}

/// One Pendulum episode per seed, `act` choosing the unit action from the
/// observation; the episodes' returns.
fn pendulum_returns(
    seeds: Range<u64>,
    mut act: impl FnMut(&[f32], &mut [f32]),
) -> Result<Vec<f64>> {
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
    Ok(returns)
}

fn pendulum_summary(returns: &[f64]) -> EvalSummary {
    let k = returns.len().max(1) as f64;
    let mean = returns.iter().sum::<f64>() / k;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / k;
    EvalSummary {
        episodes: returns.len(),
        mean_reward: mean,
        std_reward: var.sqrt(),
        mean_length: f64::from(ts2c_sim::pendulum::HORIZON),
        ..EvalSummary::default()
    }
}

/// `values` at their 5th, 50th and 95th percentile (zeros when empty): the
/// spread reported by the inspections.
pub(crate) fn percentiles(values: &[f64]) -> [f64; 3] {
    if values.is_empty() {
        return [0.0; 3];
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    [0.05, 0.5, 0.95].map(|p| quantile(&v, p))
}

/// How spread a policy teacher's Gaussian is on the states it visits driving
/// alone, and what EGPO's switch (free level `free_level`) makes of that:
/// the measurement behind `ts2c teacher inspect`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TeacherSpread {
    /// Task driven.
    pub task: String,
    /// Episodes (one per held-out seed) and the states visited in them.
    pub episodes: usize,
    /// States visited.
    pub states: usize,
    /// EGPO's free level the shares below are for.
    pub free_level: f64,
    /// Per action dimension: the teacher's pre-tanh std at the 5th, 50th and
    /// 95th percentile of the states.
    pub std_quantiles: Vec<[f64; 3]>,
    /// The density of the teacher's Gaussian at its own mean, same percentiles.
    pub peak_density_quantiles: [f64; 3],
    /// Share of the states where EGPO would take over even the teacher's own
    /// mean action (peak density below `1 - free_level`).
    pub own_mean_taken_over: f64,
    /// On the other states, how far (pre-tanh, in every dimension at once) a
    /// student may stray before EGPO takes over: same percentiles.
    pub margin_quantiles: Option<[f64; 3]>,
    /// The teacher's test score over these episodes (its deterministic action).
    pub score: Score,
}

/// Drives `task`'s held-out `seeds` with `policy`'s deterministic action,
/// reading its Gaussian at every state ([`TeacherSpread`]).
///
/// # Errors
/// As [`evaluate`].
pub fn inspect_teacher(
    task: Task,
    policy: &SquashedGaussian<f32>,
    seeds: Range<u64>,
    horizon: Option<u32>,
    free_level: f64,
) -> Result<TeacherSpread> {
    check_policy(task, policy)?;
    let ad = policy.act_dim();
    let mut stds: Vec<Vec<f64>> = vec![Vec::new(); ad];
    let (mut peaks, mut margins) = (Vec::new(), Vec::new());
    let (mut cache, mut mean, mut std) = (PolicyCache::default(), Vec::new(), Vec::new());
    let mut act = |obs: &[f32], out: &mut [f32]| {
        policy.gaussian(obs, 1, &mut cache, &mut mean, &mut std);
        let std64: Vec<f64> = std.iter().map(|&s| f64::from(s)).collect();
        for (j, &s) in std64.iter().enumerate() {
            stds[j].push(s);
        }
        peaks.push(ts2c_core::intervention::peak_density(&std64));
        margins.push(ts2c_core::intervention::egpo_margin(&std64, free_level));
        policy.deterministic(obs, 1, &mut cache, out);
    };
    let episodes = seeds.clone().count();
    let score = match task {
        Task::Driving => {
            let cfg = driving_test_config(horizon);
            let summary =
                driving::evaluate(&cfg, seeds, |_, obs, a| act(obs, a), || {}).map_err(bad)?;
            Score::from(&summary)
        }
        Task::Pendulum => Score::from(&pendulum_summary(&pendulum_returns(seeds, act)?)),
        Task::Remote => return Err(task.not_native()),
    };
    let states = peaks.len();
    let allowed: Vec<f64> = margins.iter().flatten().copied().collect();
    let taken_over = states - allowed.len();
    Ok(TeacherSpread {
        task: task.to_string(),
        episodes,
        states,
        free_level,
        std_quantiles: stds.iter().map(|v| percentiles(v)).collect(),
        peak_density_quantiles: percentiles(&peaks),
        own_mean_taken_over: taken_over as f64 / states.max(1) as f64,
        margin_quantiles: (!allowed.is_empty()).then(|| percentiles(&allowed)),
        score,
    })
}
