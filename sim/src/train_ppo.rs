//! A synchronous PPO loop over a batched env: rollouts of `n_steps` per env,
//! GAE, then `n_epochs` passes of shuffled minibatches (Stable-Baselines3's
//! `PPO.learn`). It trains the learned teachers; [`PpoRun::save`] and
//! [`PpoRun::load`] let a long run stop and resume.

use std::collections::VecDeque;
use std::path::Path;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use ts2c_core::ppo::{ActOutput, Ppo, PpoConfig, PpoLoss, PpoMinibatch, RunningMeanStd, gae};
use ts2c_core::{Checkpoint, SquashedGaussian};

use crate::env::{BatchedEnv, StepBatch};
use crate::error::Result;

/// Training episodes the mean training return is taken over.
const RECENT_EPISODES: usize = 20;
/// Checkpoint prefix of the learner.
const PREFIX: &str = "ppo";
/// Normalised rewards are clipped to this magnitude (rl-zoo's `clip_reward`).
const REWARD_CLIP: f64 = 10.0;

/// What one rollout and its update did.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct RolloutStats {
    /// Environment steps so far (all envs).
    pub steps: u64,
    /// Mean return of the last 20 finished training episodes (stochastic policy).
    pub train_return: f64,
    /// Mean cost of the same episodes.
    pub train_cost: f64,
    /// Training episodes finished so far.
    pub episodes: u64,
    /// Summed cost of every finished training episode so far.
    pub train_cost_total: f64,
    /// The last minibatch's loss.
    pub loss: PpoLoss,
}

/// A PPO run over one batched env: the learner and where the envs are.
pub struct PpoRun {
    ppo: Ppo<f32>,
    steps: u64,
    seed: u64,
    obs: Vec<f32>,
    out: StepBatch,
    episode: Vec<(f64, f64)>,
    recent: VecDeque<(f64, f64)>,
    episodes: u64,
    train_cost_total: f64,
    shuffle: ChaCha8Rng,
    reward_scale: RewardScale,
}

/// The running std of each env's discounted return, that rewards are divided
/// by when `normalize_reward` is on.
struct RewardScale {
    rms: RunningMeanStd,
    discounted: Vec<f64>,
}

impl RewardScale {
    fn new(n: usize) -> Self {
        Self {
            rms: RunningMeanStd::new(1),
            discounted: vec![0.0; n],
        }
    }

    /// The scaled rewards of one step of every env; episodes that ended restart their return.
    fn scale(&mut self, rewards: &[f32], ended: &[bool], gamma: f64) -> Vec<f64> {
        for (d, &r) in self.discounted.iter_mut().zip(rewards) {
            *d = *d * gamma + f64::from(r);
        }
        for d in &self.discounted {
            self.rms.update(&[*d], 1);
        }
        let std = (self.rms.var[0] + 1e-8).sqrt();
        let scaled = rewards
            .iter()
            .map(|&r| (f64::from(r) / std).clamp(-REWARD_CLIP, REWARD_CLIP))
            .collect();
        for (d, &e) in self.discounted.iter_mut().zip(ended) {
            if e {
                *d = 0.0;
            }
        }
        scaled
    }
}

/// One env's steps of a rollout, in time order.
#[derive(Default)]
struct EnvTrace {
    obs: Vec<f32>,
    pre_tanh: Vec<f32>,
    log_prob: Vec<f64>,
    values: Vec<f64>,
    next_values: Vec<f64>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    ended: Vec<bool>,
}

impl PpoRun {
    /// A fresh run with `config` on `env`, seeded from `seed`.
    ///
    /// # Errors
    /// [`crate::Error::Core`] for a bad config.
    pub fn new(env: &mut dyn BatchedEnv, config: PpoConfig, seed: u64) -> Result<Self> {
        let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
        let ppo = Ppo::new(od, ad, config, seed)?;
        Ok(Self::over(env, ppo, 0, seed))
    }

    fn over(env: &mut dyn BatchedEnv, ppo: Ppo<f32>, steps: u64, seed: u64) -> Self {
        let n = env.num_envs();
        let mut obs = vec![0.0; n * env.observation_space().dim()];
        // A resumed run starts new episodes, seeded by how far it is.
        env.reset(seed.wrapping_add(steps), &mut obs);
        Self {
            ppo,
            steps,
            seed,
            obs,
            out: StepBatch::default(),
            episode: vec![(0.0, 0.0); n],
            recent: VecDeque::new(),
            episodes: 0,
            train_cost_total: 0.0,
            shuffle: ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_5eed ^ steps),
            reward_scale: RewardScale::new(n),
        }
    }

    /// Environment steps taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The learner.
    pub fn ppo(&self) -> &Ppo<f32> {
        &self.ppo
    }

    /// The current policy on raw observations (what a teacher checkpoint holds).
    ///
    /// # Errors
    /// [`crate::Error::Core`] (none for a policy built here).
    pub fn policy(&self) -> Result<SquashedGaussian<f32>> {
        Ok(self.ppo.export_policy()?)
    }

    /// Collects one rollout of `n_steps` per env and updates on it.
    ///
    /// # Errors
    /// Env errors (a non-finite action: the policy diverged).
    pub fn rollout_and_update(&mut self, env: &mut dyn BatchedEnv) -> Result<RolloutStats> {
        let traces = self.rollout(env)?;
        let loss = self.update(&traces)?;
        let n = self.recent.len().max(1) as f64;
        Ok(RolloutStats {
            steps: self.steps,
            train_return: self.recent.iter().map(|e| e.0).sum::<f64>() / n,
            train_cost: self.recent.iter().map(|e| e.1).sum::<f64>() / n,
            episodes: self.episodes,
            train_cost_total: self.train_cost_total,
            loss,
        })
    }

    fn rollout(&mut self, env: &mut dyn BatchedEnv) -> Result<Vec<EnvTrace>> {
        let n = env.num_envs();
        let (od, ad) = (self.ppo.obs_dim(), self.ppo.act_dim());
        let space = env.action_space().clone();
        let mut traces: Vec<EnvTrace> = (0..n).map(|_| EnvTrace::default()).collect();
        let mut act = ActOutput::default();
        let mut env_actions = vec![0.0; n * ad];
        for _ in 0..self.ppo.config.n_steps {
            let mut obs = self.obs.clone();
            if self.ppo.config.normalize_obs {
                self.ppo.obs_norm.update(&self.obs, n);
                self.ppo.obs_norm.normalize(&mut obs);
            }
            self.ppo.act(&obs, n, &mut act);
            space.from_unit(&act.action, &mut env_actions);
            env.step(&env_actions, &mut self.out)?;
            let mut next = self.out.next_obs.clone();
            if self.ppo.config.normalize_obs {
                self.ppo.obs_norm.normalize(&mut next);
            }
            let next_values = self.ppo.values(&next, n);
            let ended: Vec<bool> = (0..n)
                .map(|i| self.out.terminated[i] || self.out.truncated[i])
                .collect();
            let rewards: Vec<f64> = if self.ppo.config.normalize_reward {
                let gamma = self.ppo.config.gamma;
                self.reward_scale.scale(&self.out.reward, &ended, gamma)
            } else {
                self.out.reward.iter().map(|&r| f64::from(r)).collect()
            };
            for (i, t) in traces.iter_mut().enumerate() {
                t.obs.extend_from_slice(&obs[i * od..(i + 1) * od]);
                t.pre_tanh
                    .extend_from_slice(&act.pre_tanh[i * ad..(i + 1) * ad]);
                t.log_prob.push(act.log_prob[i]);
                t.values.push(act.values[i]);
                t.next_values.push(next_values[i]);
                t.rewards.push(rewards[i]);
                t.terminated.push(self.out.terminated[i]);
                t.ended.push(ended[i]);
                let ep = &mut self.episode[i];
                ep.0 += f64::from(self.out.reward[i]);
                ep.1 += f64::from(self.out.cost[i]);
                if ended[i] {
                    self.episodes += 1;
                    self.train_cost_total += ep.1;
                    self.recent.push_back(*ep);
                    if self.recent.len() > RECENT_EPISODES {
                        self.recent.pop_front();
                    }
                    *ep = (0.0, 0.0);
                }
            }
            self.obs.copy_from_slice(&self.out.obs);
            self.steps += n as u64;
        }
        Ok(traces)
    }

    fn update(&mut self, traces: &[EnvTrace]) -> Result<PpoLoss> {
        let cfg = self.ppo.config.clone();
        let (od, ad) = (self.ppo.obs_dim(), self.ppo.act_dim());
        let (mut adv, mut ret) = (Vec::new(), Vec::new());
        for t in traces {
            let (a, r) = gae(
                &t.rewards,
                &t.values,
                &t.next_values,
                &t.terminated,
                &t.ended,
                cfg.gamma,
                cfg.gae_lambda,
            );
            adv.extend(a);
            ret.extend(r);
        }
        let obs: Vec<f32> = traces.iter().flat_map(|t| t.obs.iter().copied()).collect();
        let pre: Vec<f32> = traces
            .iter()
            .flat_map(|t| t.pre_tanh.iter().copied())
            .collect();
        let old_lp: Vec<f64> = traces
            .iter()
            .flat_map(|t| t.log_prob.iter().copied())
            .collect();
        let old_v: Vec<f64> = traces
            .iter()
            .flat_map(|t| t.values.iter().copied())
            .collect();
        self.ppo.set_lr(cfg.lr_at(self.steps));
        let rows = adv.len();
        let mut order: Vec<usize> = (0..rows).collect();
        let mut last = PpoLoss::default();
        let mut mb = MinibatchBuf::default();
        for _ in 0..cfg.n_epochs {
            order.shuffle(&mut self.shuffle);
            for chunk in order.chunks(cfg.batch_size) {
                mb.gather(chunk, (od, ad), (&obs, &pre), [&old_lp, &adv, &ret, &old_v]);
                last = self.ppo.step(&mb.view(chunk.len()))?;
            }
        }
        Ok(last)
    }

    /// Writes the learner and the step count to `path` (a safetensors file).
    ///
    /// # Errors
    /// [`crate::Error::Core`] when the file cannot be written.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut ck = Checkpoint::default();
        self.ppo.save_into(&mut ck, PREFIX);
        ck.set_meta("format", "ts2c-ppo-run-v1");
        let r = &self.reward_scale.rms;
        ck.put("reward_scale", &[3], &[r.mean[0], r.var[0], r.count]);
        ck.set_meta("steps", self.steps);
        ck.set_meta("seed", self.seed);
        ck.set_meta("episodes", self.episodes);
        ck.set_meta("train_cost_total", self.train_cost_total);
        Ok(ck.save(path)?)
    }

    /// Resumes a run saved by [`PpoRun::save`] on `env` with `config` (which
    /// must build the same nets).
    ///
    /// # Errors
    /// [`crate::Error::Core`] when the file is unreadable or holds other nets.
    pub fn load(env: &mut dyn BatchedEnv, config: PpoConfig, path: &Path) -> Result<Self> {
        let ck = Checkpoint::load(path)?;
        let seed: u64 = ck.meta("seed")?;
        let steps: u64 = ck.meta("steps")?;
        let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
        let mut ppo = Ppo::new(od, ad, config, seed)?;
        ppo.restore_from(&ck, PREFIX)?;
        let mut run = Self::over(env, ppo, steps, seed);
        // Files from before these counters were kept resume with them at 0.
        run.episodes = ck.meta("episodes").unwrap_or(0);
        run.train_cost_total = ck.meta("train_cost_total").unwrap_or(0.0);
        let r: Vec<f64> = ck.get("reward_scale", 3)?;
        run.reward_scale.rms = RunningMeanStd {
            mean: vec![r[0]],
            var: vec![r[1]],
            count: r[2],
        };
        Ok(run)
    }
}

/// One minibatch gathered from a rollout by row index.
#[derive(Default)]
struct MinibatchBuf {
    obs: Vec<f32>,
    pre: Vec<f32>,
    cols: [Vec<f64>; 4],
}

impl MinibatchBuf {
    fn gather(
        &mut self,
        rows: &[usize],
        (od, ad): (usize, usize),
        (obs, pre): (&[f32], &[f32]),
        cols: [&[f64]; 4],
    ) {
        self.obs.clear();
        self.pre.clear();
        for &r in rows {
            self.obs.extend_from_slice(&obs[r * od..(r + 1) * od]);
            self.pre.extend_from_slice(&pre[r * ad..(r + 1) * ad]);
        }
        for (dst, src) in self.cols.iter_mut().zip(cols) {
            dst.clear();
            dst.extend(rows.iter().map(|&r| src[r]));
        }
    }

    fn view(&self, size: usize) -> PpoMinibatch<'_, f32> {
        PpoMinibatch {
            size,
            obs: &self.obs,
            pre_tanh: &self.pre,
            old_log_prob: &self.cols[0],
            advantages: &self.cols[1],
            returns: &self.cols[2],
            old_values: &self.cols[3],
        }
    }
}
