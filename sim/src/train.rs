//! A synchronous SAC loop over a batched env: the learning core's end-to-end
//! check (Pendulum within a fixed budget) without any services.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ts2c_core::{Batch, PolicyCache, ReplayStore, Sac, SacConfig, SquashedGaussian, Transition};

use crate::env::{BatchedEnv, StepBatch};
use crate::error::{Error, Result};

/// Settings of a local SAC run.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct SacRunConfig {
    /// The student's hyper-parameters.
    pub sac: SacConfig,
    /// Environment steps in total (over all envs). Default 20,000.
    pub total_steps: usize,
    /// Uniform-random steps before the first update. Default 1,000.
    pub learning_starts: usize,
    /// Gradient updates per environment step. Default 1.
    pub updates_per_step: usize,
    /// Replay capacity. Default 1,000,000.
    pub replay_capacity: usize,
    /// Episodes of the final deterministic evaluation. Default 10.
    pub eval_episodes: usize,
    /// Seed of nets, noise, env resets and sampling. Default 0.
    pub seed: u64,
}

impl Default for SacRunConfig {
    fn default() -> Self {
        Self {
            sac: SacConfig::default(),
            total_steps: 20_000,
            learning_starts: 1_000,
            updates_per_step: 1,
            replay_capacity: ts2c_core::replay::DEFAULT_CAPACITY,
            eval_episodes: 10,
            seed: 0,
        }
    }
}

/// Returns of a deterministic evaluation.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct EvalReport {
    /// Undiscounted return of each episode.
    pub returns: Vec<f64>,
    /// Mean of `returns`.
    pub mean_return: f64,
    /// Population std of `returns`.
    pub std_return: f64,
    /// Mean summed cost per episode.
    pub mean_cost: f64,
    /// Mean episode length (steps).
    pub mean_length: f64,
}

/// What a local run did.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct TrainReport {
    /// Final deterministic evaluation.
    pub eval: EvalReport,
    /// Environment steps taken.
    pub env_steps: usize,
    /// Gradient updates done.
    pub updates: u64,
    /// Wall time of the whole run (s).
    pub wall_s: f64,
    /// Mean return of the last 10 training episodes (stochastic policy).
    pub last_train_return: f64,
}

/// Runs the deterministic policy (`tanh(mean)`) for `episodes` episodes over the
/// batch of `env` (the first `episodes` to finish count), seeded by `seed`.
pub fn evaluate(
    env: &mut dyn BatchedEnv,
    actor: &SquashedGaussian<f32>,
    episodes: usize,
    seed: u64,
) -> Result<EvalReport> {
    let n = env.num_envs();
    let od = env.observation_space().dim();
    let ad = env.action_space().dim();
    let mut obs = vec![0.0; n * od];
    env.reset(seed, &mut obs);
    let (mut unit, mut act) = (vec![0.0; n * ad], vec![0.0; n * ad]);
    let mut cache = PolicyCache::default();
    let mut out = StepBatch::default();
    let (mut ret, mut cost, mut len) = (vec![0.0f64; n], vec![0.0f64; n], vec![0usize; n]);
    let mut report = EvalReport::default();
    let mut costs = Vec::new();
    let mut lengths = Vec::new();
    while report.returns.len() < episodes {
        actor.deterministic(&obs, n, &mut cache, &mut unit);
        env.action_space().from_unit(&unit, &mut act);
        env.step(&act, &mut out)?;
        for i in 0..n {
            ret[i] += f64::from(out.reward[i]);
            cost[i] += f64::from(out.cost[i]);
            len[i] += 1;
            if (out.terminated[i] || out.truncated[i]) && report.returns.len() < episodes {
                report.returns.push(ret[i]);
                costs.push(cost[i]);
                lengths.push(len[i] as f64);
                (ret[i], cost[i], len[i]) = (0.0, 0.0, 0);
            }
        }
        obs.copy_from_slice(&out.obs);
    }
    let k = episodes.max(1) as f64;
    report.mean_return = report.returns.iter().sum::<f64>() / k;
    report.std_return = (report
        .returns
        .iter()
        .map(|r| (r - report.mean_return).powi(2))
        .sum::<f64>()
        / k)
        .sqrt();
    report.mean_cost = costs.iter().sum::<f64>() / k;
    report.mean_length = lengths.iter().sum::<f64>() / k;
    Ok(report)
}

/// Trains a SAC student on `env` (no teacher) and evaluates it on `eval_env`.
///
/// # Errors
/// [`Error::InvalidConfig`] on a bad config; env errors as they come.
pub fn train_sac(
    env: &mut dyn BatchedEnv,
    eval_env: &mut dyn BatchedEnv,
    cfg: &SacRunConfig,
) -> Result<(TrainReport, Sac<f32>)> {
    let start = Instant::now();
    let n = env.num_envs();
    let od = env.observation_space().dim();
    let ad = env.action_space().dim();
    if cfg.sac.batch_size > cfg.learning_starts.max(1) * 4 && cfg.learning_starts > 0 {
        return Err(Error::InvalidConfig(
            "batch_size far above learning_starts".into(),
        ));
    }
    let mut sac: Sac<f32> = Sac::new(od, ad, cfg.sac.clone(), cfg.seed)?;
    let mut store: ReplayStore<f32> =
        ReplayStore::new(od, ad, cfg.replay_capacity.min(cfg.total_steps.max(1)))?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed_5eed);
    let mut batch = Batch::zeros(cfg.sac.batch_size, od, ad);
    let mut obs = vec![0.0; n * od];
    env.reset(cfg.seed, &mut obs);
    let (mut unit, mut act) = (vec![0.0; n * ad], vec![0.0; n * ad]);
    let mut cache = PolicyCache::default();
    let mut out = StepBatch::default();
    let mut ep_return = vec![0.0f64; n];
    let mut finished: Vec<f64> = Vec::new();
    let mut steps = 0;
    while steps < cfg.total_steps {
        if steps < cfg.learning_starts {
            unit.iter_mut()
                .for_each(|u| *u = rng.random_range(-1.0..1.0));
        } else {
            sac.actor.sample(&obs, n, &mut cache, &mut sac.rng);
            unit.copy_from_slice(cache.action());
        }
        env.action_space().from_unit(&unit, &mut act);
        env.step(&act, &mut out)?;
        for i in 0..n {
            let a = &unit[i * ad..(i + 1) * ad];
            store.push(&Transition {
                obs: &obs[i * od..(i + 1) * od],
                next_obs: &out.next_obs[i * od..(i + 1) * od],
                behavior_action: a,
                student_action: a,
                teacher_action: a,
                next_teacher_action: a,
                reward: out.reward[i],
                cost: out.cost[i],
                terminated: out.terminated[i],
                truncated: out.truncated[i],
                takeover: false,
                takeover_next: false,
                takeover_start: false,
                human_action: false,
                human_takeover: false,
            })?;
            ep_return[i] += f64::from(out.reward[i]);
            if out.terminated[i] || out.truncated[i] {
                finished.push(ep_return[i]);
                ep_return[i] = 0.0;
            }
        }
        obs.copy_from_slice(&out.obs);
        steps += n;
        if steps >= cfg.learning_starts {
            for _ in 0..cfg.updates_per_step * n {
                store.sample(&mut rng, &mut batch)?;
                sac.update(&batch)?;
            }
        }
    }
    let eval = evaluate(
        eval_env,
        &sac.actor,
        cfg.eval_episodes,
        cfg.seed.wrapping_add(10_000),
    )?;
    let tail = &finished[finished.len().saturating_sub(10)..];
    let report = TrainReport {
        eval,
        env_steps: steps,
        updates: sac.updates,
        wall_s: start.elapsed().as_secs_f64(),
        last_train_return: tail.iter().sum::<f64>() / tail.len().max(1) as f64,
    };
    Ok((report, sac))
}
