//! PPO (Schulman et al. 2017, "Proximal Policy Optimization Algorithms") with
//! Stable-Baselines3's loss: the clipped surrogate, an optionally clipped
//! value loss, an entropy bonus, advantages from GAE(lambda) normalised per
//! minibatch, and one gradient-norm clip over actor and critic together.
//!
//! The actor is the tanh-squashed Gaussian SAC uses (state-dependent log std),
//! so a PPO-trained policy is a plain ts2c policy checkpoint: the arbiter
//! hosts it as a teacher and `ts2c eval` scores it. Log-probabilities are
//! those of the pre-tanh sample `u`: the squash correction `log(1 - tanh(u)^2)`
//! is the same under the old and the new policy and cancels in the ratio; the
//! entropy bonus is the Gaussian's, `sum_j (log std_j + log(2 pi e) / 2)`.
//! Observations are normalised by running statistics ([`RunningMeanStd`], not
//! clipped), folded into the first layer when the policy is exported.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::adam::{Adam, AdamConfig};
use crate::error::{Error, Result};
use crate::mlp::{Mlp, MlpCache, MlpShape};
use crate::policy::{HALF_LOG_2PI, PolicyConfig, SquashedGaussian};
use crate::real::Real;

/// PPO hyper-parameters; defaults are Stable-Baselines3's.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct PpoConfig {
    /// Hidden widths of the actor and of the value net. Default `[64, 64]`.
    pub hidden: Vec<usize>,
    /// Discount gamma. Default 0.99.
    pub gamma: f64,
    /// GAE lambda. Default 0.95.
    pub gae_lambda: f64,
    /// Surrogate clip range epsilon. Default 0.2.
    pub clip_range: f64,
    /// Clip of the value prediction around the old value; unset: no clipping. Default unset.
    pub clip_range_vf: Option<f64>,
    /// Entropy bonus coefficient. Default 0.0.
    pub ent_coef: f64,
    /// Value loss coefficient. Default 0.5.
    pub vf_coef: f64,
    /// Largest global gradient norm. Default 0.5.
    pub max_grad_norm: f64,
    /// Environment steps per env between updates. Default 2048.
    pub n_steps: usize,
    /// Passes over each rollout. Default 10.
    pub n_epochs: usize,
    /// Minibatch size. Default 64.
    pub batch_size: usize,
    /// Normalise advantages per minibatch. Default true.
    pub normalize_advantage: bool,
    /// Normalise observations by running mean and std. Default true.
    pub normalize_obs: bool,
    /// Scale rewards by the running std of the discounted return, clipped to
    /// +-10 (rl-zoo's `VecNormalize(norm_reward=True)`; not part of SB3's PPO
    /// itself). Default false.
    pub normalize_reward: bool,
    /// Adam for both nets. Default lr 3e-4.
    pub adam: AdamConfig,
    /// Environment steps over which the learning rate falls linearly from
    /// `adam.lr` to zero (rl-zoo's `lin_` schedules, which end at the run's
    /// budget); 0 keeps it constant. Default 0.
    pub lr_anneal_steps: u64,
    /// Log-std clamp of the actor.
    pub policy: PolicyConfig,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            hidden: vec![64, 64],
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            clip_range_vf: None,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            n_steps: 2048,
            n_epochs: 10,
            batch_size: 64,
            normalize_advantage: true,
            normalize_obs: true,
            normalize_reward: false,
            adam: AdamConfig {
                lr: 3e-4,
                ..AdamConfig::default()
            },
            lr_anneal_steps: 0,
            policy: PolicyConfig::default(),
        }
    }
}

impl PpoConfig {
    /// The learning rate after `steps` environment steps: `adam.lr`, or
    /// `adam.lr (1 - steps / lr_anneal_steps)` down to zero when annealed.
    pub fn lr_at(&self, steps: u64) -> f64 {
        if self.lr_anneal_steps == 0 {
            return self.adam.lr;
        }
        let left = 1.0 - steps as f64 / self.lr_anneal_steps as f64;
        self.adam.lr * left.max(0.0)
    }

    /// Checks ranges.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the bad field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(Error::InvalidConfig(format!("ppo: {m}")));
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            return bad("gamma and gae_lambda must lie in [0, 1]");
        }
        if self.clip_range.is_nan() || self.clip_range <= 0.0 {
            return bad("clip_range must be positive");
        }
        if self.clip_range_vf.is_some_and(|c| c.is_nan() || c <= 0.0) {
            return bad("clip_range_vf must be positive when set");
        }
        if self.n_steps == 0 || self.n_epochs == 0 || self.batch_size == 0 {
            return bad("n_steps, n_epochs and batch_size must be at least 1");
        }
        if !self.max_grad_norm.is_finite() || self.max_grad_norm <= 0.0 {
            return bad("max_grad_norm must be positive");
        }
        Ok(())
    }
}

/// Advantages and returns of one env's time-ordered steps by GAE(lambda):
/// `delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t)` and
/// `A_t = delta_t + gamma lambda (1 - ended_t) A_{t+1}`, returns `A_t + V(s_t)`.
/// `next_values[t]` is `V(s'_t)` of the step's own next state, so a truncated
/// episode (ended, not terminated) bootstraps and the rollout's last step
/// needs no special case.
pub fn gae(
    rewards: &[f64],
    values: &[f64],
    next_values: &[f64],
    terminated: &[bool],
    ended: &[bool],
    gamma: f64,
    lambda: f64,
) -> (Vec<f64>, Vec<f64>) {
    let n = rewards.len();
    let mut adv = vec![0.0; n];
    let mut next_adv = 0.0;
    for t in (0..n).rev() {
        let bootstrap = if terminated[t] { 0.0 } else { next_values[t] };
        let delta = rewards[t] + gamma * bootstrap - values[t];
        let carry = if ended[t] { 0.0 } else { next_adv };
        adv[t] = delta + gamma * lambda * carry;
        next_adv = adv[t];
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// Running mean and variance of observations (Chan et al.'s parallel update,
/// as Stable-Baselines3's `RunningMeanStd`, starting from a count of 1e-4).
#[derive(Clone, Debug, PartialEq)]
pub struct RunningMeanStd {
    /// Per-dimension mean.
    pub mean: Vec<f64>,
    /// Per-dimension variance.
    pub var: Vec<f64>,
    /// Observations seen (plus the initial 1e-4).
    pub count: f64,
}

/// Added to the variance before the square root.
const NORM_EPS: f64 = 1e-8;

impl RunningMeanStd {
    /// Zero mean, unit variance, for `dim` dimensions.
    pub fn new(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
        }
    }

    /// Folds `rows` observations (`[rows, dim]`) into the statistics.
    pub fn update<T: Real>(&mut self, obs: &[T], rows: usize) {
        let dim = self.mean.len();
        if rows == 0 || dim == 0 {
            return;
        }
        let n = rows as f64;
        for j in 0..dim {
            let col = || {
                obs.chunks_exact(dim)
                    .take(rows)
                    .map(|r| r[j].to_f64_lossy())
            };
            let mean = col().sum::<f64>() / n;
            let var = col().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
            let delta = mean - self.mean[j];
            let total = self.count + n;
            let m2 = self.var[j] * self.count + var * n + delta * delta * self.count * n / total;
            self.mean[j] += delta * n / total;
            self.var[j] = m2 / total;
        }
        self.count += n;
    }

    /// Normalises `obs` in place.
    pub fn normalize<T: Real>(&self, obs: &mut [T]) {
        let dim = self.mean.len();
        for row in obs.chunks_exact_mut(dim) {
            for ((x, m), v) in row.iter_mut().zip(&self.mean).zip(&self.var) {
                *x = T::of((x.to_f64_lossy() - m) / (v + NORM_EPS).sqrt());
            }
        }
    }
}

/// One minibatch of a rollout, row-major.
#[derive(Clone, Copy, Debug)]
pub struct PpoMinibatch<'a, T> {
    /// Rows.
    pub size: usize,
    /// Normalised observations `[size, obs_dim]`.
    pub obs: &'a [T],
    /// Pre-tanh samples `u` the rollout took `[size, act_dim]`.
    pub pre_tanh: &'a [T],
    /// Their Gaussian log-probs under the rollout's policy `[size]`.
    pub old_log_prob: &'a [f64],
    /// GAE advantages `[size]`.
    pub advantages: &'a [f64],
    /// GAE returns `[size]`.
    pub returns: &'a [f64],
    /// The rollout's values `[size]`.
    pub old_values: &'a [f64],
}

/// What one minibatch's loss came to.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct PpoLoss {
    /// `-mean(min(r A, clip(r, 1 - eps, 1 + eps) A))`.
    pub policy_loss: f64,
    /// `mean((R - V_pred)^2)`.
    pub value_loss: f64,
    /// `-mean(entropy)`.
    pub entropy_loss: f64,
    /// `policy_loss + ent_coef entropy_loss + vf_coef value_loss`.
    pub loss: f64,
    /// Share of rows whose ratio was clipped.
    pub clip_fraction: f64,
    /// `mean((r - 1) - log r)`, Stable-Baselines3's estimate of the KL divergence.
    pub approx_kl: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
}

/// The PPO learner: actor, value net, their optimisers and the observation statistics.
#[derive(Clone, Debug)]
pub struct Ppo<T> {
    /// Settings.
    pub config: PpoConfig,
    /// The policy (on normalised observations).
    pub actor: SquashedGaussian<T>,
    /// `V(s)` (on normalised observations).
    pub value: Mlp<T>,
    /// Observation statistics (updated by the caller from each rollout).
    pub obs_norm: RunningMeanStd,
    actor_adam: Adam<T>,
    value_adam: Adam<T>,
    actor_cache: MlpCache<T>,
    value_cache: MlpCache<T>,
    actor_grads: Vec<T>,
    value_grads: Vec<T>,
    rng: ChaCha8Rng,
}

impl<T: Real> Ppo<T> {
    /// A PPO learner for `obs_dim` / `act_dim`, its nets initialised from `seed`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for a bad config or zero dimensions.
    pub fn new(obs_dim: usize, act_dim: usize, config: PpoConfig, seed: u64) -> Result<Self> {
        use rand::SeedableRng;
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actor =
            SquashedGaussian::new(obs_dim, act_dim, &config.hidden, config.policy, &mut rng)?;
        let value = Mlp::new(MlpShape::new(obs_dim, &config.hidden, 1)?, &mut rng);
        Ok(Self::from_parts(actor, value, config, rng))
    }

    /// A learner over given nets (tests compare against a reference on fixed weights).
    pub fn from_parts(
        actor: SquashedGaussian<T>,
        value: Mlp<T>,
        config: PpoConfig,
        rng: ChaCha8Rng,
    ) -> Self {
        let (na, nv) = (actor.net.params().len(), value.params().len());
        Self {
            actor_adam: Adam::new(config.adam, na),
            value_adam: Adam::new(config.adam, nv),
            obs_norm: RunningMeanStd::new(actor.obs_dim()),
            actor_grads: vec![T::zero(); na],
            value_grads: vec![T::zero(); nv],
            actor_cache: MlpCache::default(),
            value_cache: MlpCache::default(),
            config,
            actor,
            value,
            rng,
        }
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.actor.obs_dim()
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.actor.act_dim()
    }

    /// Samples actions for `batch` normalised observations: writes the pre-tanh
    /// samples `u`, the actions `tanh(u)`, their Gaussian log-probs and the values.
    pub fn act(&mut self, obs: &[T], batch: usize, out: &mut ActOutput<T>) {
        let ad = self.act_dim();
        let head = self.actor.net.forward(obs, batch, &mut self.actor_cache);
        out.pre_tanh.resize(batch * ad, T::zero());
        out.action.resize(batch * ad, T::zero());
        out.log_prob.resize(batch, 0.0);
        let (lo, hi) = (
            self.config.policy.log_std_min,
            self.config.policy.log_std_max,
        );
        for b in 0..batch {
            let row = &head[b * 2 * ad..(b + 1) * 2 * ad];
            let mut lp = 0.0;
            for j in 0..ad {
                let mean = row[j].to_f64_lossy();
                let log_std = row[ad + j].to_f64_lossy().clamp(lo, hi);
                let z: f64 = self.rng.sample(StandardNormal);
                let u = mean + z * log_std.exp();
                lp += -z * z / 2.0 - log_std - HALF_LOG_2PI;
                out.pre_tanh[b * ad + j] = T::of(u);
                out.action[b * ad + j] = T::of(u.tanh());
            }
            out.log_prob[b] = lp;
        }
        out.values.clear();
        out.values.extend(
            self.value
                .forward(obs, batch, &mut self.value_cache)
                .iter()
                .map(|v| v.to_f64_lossy()),
        );
    }

    /// `V(s)` for `batch` normalised observations.
    pub fn values(&mut self, obs: &[T], batch: usize) -> Vec<f64> {
        self.value
            .forward(obs, batch, &mut self.value_cache)
            .iter()
            .map(|v| v.to_f64_lossy())
            .collect()
    }

    /// The loss of `mb` and its gradients (left in [`Ppo::actor_grads`] and
    /// [`Ppo::value_grads`], before clipping), without a step.
    ///
    /// # Errors
    /// [`Error::Shape`] when the minibatch's slices do not match its size.
    pub fn loss_and_grads(&mut self, mb: &PpoMinibatch<'_, T>) -> Result<PpoLoss> {
        let (n, od, ad) = (mb.size, self.obs_dim(), self.act_dim());
        let lens = [
            (mb.obs.len(), n * od),
            (mb.pre_tanh.len(), n * ad),
            (mb.old_log_prob.len(), n),
            (mb.advantages.len(), n),
            (mb.returns.len(), n),
            (mb.old_values.len(), n),
        ];
        if n == 0 || lens.iter().any(|(got, want)| got != want) {
            return Err(Error::Shape(format!(
                "ppo minibatch of {n} rows: lengths {lens:?}"
            )));
        }
        let adv = self.normalized_advantages(mb.advantages);
        let cfg = &self.config;
        let (eps, nf) = (cfg.clip_range, n as f64);
        let (lo, hi) = (cfg.policy.log_std_min, cfg.policy.log_std_max);
        let head = self
            .actor
            .net
            .forward(mb.obs, n, &mut self.actor_cache)
            .to_vec();
        let mut d_head = vec![T::zero(); head.len()];
        let mut out = PpoLoss::default();
        let mut entropy_sum = 0.0;
        for b in 0..n {
            let row = &head[b * 2 * ad..(b + 1) * 2 * ad];
            let mut lp = 0.0;
            let mut parts = Vec::with_capacity(ad);
            for j in 0..ad {
                let (mean, raw) = (row[j].to_f64_lossy(), row[ad + j].to_f64_lossy());
                let log_std = raw.clamp(lo, hi);
                let std = log_std.exp();
                let diff = mb.pre_tanh[b * ad + j].to_f64_lossy() - mean;
                lp += -diff * diff / (2.0 * std * std) - log_std - HALF_LOG_2PI;
                entropy_sum += log_std + 0.5 + HALF_LOG_2PI;
                parts.push((diff, std, (lo..=hi).contains(&raw)));
            }
            let log_ratio = lp - mb.old_log_prob[b];
            let ratio = log_ratio.exp();
            let clipped = ratio.clamp(1.0 - eps, 1.0 + eps);
            let (plain, cut) = (ratio * adv[b], clipped * adv[b]);
            out.policy_loss -= plain.min(cut) / nf;
            out.clip_fraction += f64::from(u8::from((ratio - 1.0).abs() > eps)) / nf;
            out.approx_kl += ((ratio - 1.0) - log_ratio) / nf;
            // d(-min(plain, cut))/d lp: the unclipped term's when it is the
            // smaller one or the clip is inactive (torch splits ties evenly,
            // which sums to the same).
            let cut_active = ratio < 1.0 - eps || ratio > 1.0 + eps;
            let d_lp = if plain <= cut || !cut_active {
                -adv[b] * ratio / nf
            } else {
                0.0
            };
            let d_entropy = -cfg.ent_coef / nf;
            for (j, (diff, std, active)) in parts.into_iter().enumerate() {
                d_head[b * 2 * ad + j] = T::of(d_lp * diff / (std * std));
                if active {
                    let d_log_std = d_lp * (diff * diff / (std * std) - 1.0) + d_entropy;
                    d_head[b * 2 * ad + ad + j] = T::of(d_log_std);
                }
            }
        }
        out.entropy_loss = -entropy_sum / nf;
        self.actor.net.backward(
            &mut self.actor_cache,
            &d_head,
            Some(&mut self.actor_grads),
            None,
        );
        let values = self
            .value
            .forward(mb.obs, n, &mut self.value_cache)
            .to_vec();
        let mut d_values = vec![T::zero(); n];
        for b in 0..n {
            let (v, old) = (values[b].to_f64_lossy(), mb.old_values[b]);
            let (pred, passes) = match cfg.clip_range_vf {
                Some(c) => (old + (v - old).clamp(-c, c), (v - old).abs() <= c),
                None => (v, true),
            };
            let err = pred - mb.returns[b];
            out.value_loss += err * err / nf;
            if passes {
                d_values[b] = T::of(cfg.vf_coef * 2.0 * err / nf);
            }
        }
        self.value.backward(
            &mut self.value_cache,
            &d_values,
            Some(&mut self.value_grads),
            None,
        );
        out.loss = out.policy_loss + cfg.ent_coef * out.entropy_loss + cfg.vf_coef * out.value_loss;
        out.grad_norm = self
            .actor_grads
            .iter()
            .chain(&self.value_grads)
            .map(|g| g.to_f64_lossy().powi(2))
            .sum::<f64>()
            .sqrt();
        Ok(out)
    }

    /// Advantages normalised by their mean and (unbiased) std, as torch's
    /// `std()` gives it; as they are when off or for a single row.
    fn normalized_advantages(&self, adv: &[f64]) -> Vec<f64> {
        let n = adv.len();
        if !self.config.normalize_advantage || n < 2 {
            return adv.to_vec();
        }
        let mean = adv.iter().sum::<f64>() / n as f64;
        let std = (adv.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
        adv.iter().map(|a| (a - mean) / (std + 1e-8)).collect()
    }

    /// One gradient step on `mb`: loss and gradients, the global norm clip
    /// (`max_grad_norm`, as `torch.nn.utils.clip_grad_norm_`), then Adam.
    /// The learning rate is that of [`Ppo::set_lr`] (the config's at first).
    ///
    /// # Errors
    /// As [`Ppo::loss_and_grads`].
    pub fn step(&mut self, mb: &PpoMinibatch<'_, T>) -> Result<PpoLoss> {
        let loss = self.loss_and_grads(mb)?;
        let coef = self.config.max_grad_norm / (loss.grad_norm + 1e-6);
        if coef < 1.0 {
            let c = T::of(coef);
            for g in self.actor_grads.iter_mut().chain(&mut self.value_grads) {
                *g = *g * c;
            }
        }
        self.actor_adam
            .step(self.actor.net.params_mut(), &self.actor_grads);
        self.value_adam
            .step(self.value.params_mut(), &self.value_grads);
        Ok(loss)
    }

    /// Sets both optimisers' learning rate (for [`PpoConfig::lr_at`]'s schedule).
    pub fn set_lr(&mut self, lr: f64) {
        self.actor_adam.config.lr = lr;
        self.value_adam.config.lr = lr;
    }

    /// The actor's gradients of the last [`Ppo::loss_and_grads`].
    pub fn actor_grads(&self) -> &[T] {
        &self.actor_grads
    }

    /// The value net's gradients of the last [`Ppo::loss_and_grads`].
    pub fn value_grads(&self) -> &[T] {
        &self.value_grads
    }

    /// The policy on raw observations: the observation normalisation folded
    /// into the first layer (`W' = W / sigma`, `b' = b - W' mu`), exact since
    /// nothing is clipped. What a teacher checkpoint ships.
    ///
    /// # Errors
    /// Shape errors (none for a policy built here).
    pub fn export_policy(&self) -> Result<SquashedGaussian<T>> {
        let mut net = self.actor.net.clone();
        if self.config.normalize_obs {
            let shape = net.shape().clone();
            let (w, bias) = (shape.weight_range(0), shape.bias_range(0));
            let fan_out = shape.sizes()[1];
            let sigma: Vec<f64> = self
                .obs_norm
                .var
                .iter()
                .map(|v| (v + NORM_EPS).sqrt())
                .collect();
            let params = net.params_mut();
            for o in 0..fan_out {
                let mut shift = 0.0;
                for (i, (s, m)) in sigma.iter().zip(&self.obs_norm.mean).enumerate() {
                    let at = w.start + weight_index(o, i, fan_out);
                    let scaled = params[at].to_f64_lossy() / s;
                    params[at] = T::of(scaled);
                    shift += scaled * m;
                }
                let at = bias.start + o;
                params[at] = T::of(params[at].to_f64_lossy() - shift);
            }
        }
        SquashedGaussian::from_net(net, self.actor.config)
    }
}

impl<T: Real> Ppo<T> {
    /// Stores both nets, both optimisers, the observation statistics and the
    /// sampling RNG under `prefix`, so a run resumes where it stopped.
    pub fn save_into(&self, ck: &mut crate::checkpoint::Checkpoint, prefix: &str) {
        ck.put_mlp(&format!("{prefix}.actor"), &self.actor.net);
        ck.put_mlp(&format!("{prefix}.value"), &self.value);
        ck.put_adam(&format!("{prefix}.actor_opt"), &self.actor_adam);
        ck.put_adam(&format!("{prefix}.value_opt"), &self.value_adam);
        let dim = self.obs_norm.mean.len();
        ck.put(format!("{prefix}.obs_mean"), &[dim], &self.obs_norm.mean);
        ck.put(format!("{prefix}.obs_var"), &[dim], &self.obs_norm.var);
        ck.set_meta(format!("{prefix}.obs_count"), self.obs_norm.count);
        ck.put_rng(&format!("{prefix}.rng"), &self.rng);
    }

    /// Restores what [`Ppo::save_into`] stored; the nets must have the same shapes.
    ///
    /// # Errors
    /// [`Error::Format`] when an entry is missing or shaped for other nets.
    pub fn restore_from(&mut self, ck: &crate::checkpoint::Checkpoint, prefix: &str) -> Result<()> {
        ck.get_mlp_into(&format!("{prefix}.actor"), &mut self.actor.net)?;
        ck.get_mlp_into(&format!("{prefix}.value"), &mut self.value)?;
        ck.get_adam_into(&format!("{prefix}.actor_opt"), &mut self.actor_adam)?;
        ck.get_adam_into(&format!("{prefix}.value_opt"), &mut self.value_adam)?;
        ck.get_into(&format!("{prefix}.obs_mean"), &mut self.obs_norm.mean)?;
        ck.get_into(&format!("{prefix}.obs_var"), &mut self.obs_norm.var)?;
        self.obs_norm.count = ck.meta(&format!("{prefix}.obs_count"))?;
        self.rng = ck.get_rng(&format!("{prefix}.rng"))?;
        Ok(())
    }
}

/// Where weight `(out o, in i)` of a layer sits in our `[in, out]` layout.
fn weight_index(o: usize, i: usize, fan_out: usize) -> usize {
    i * fan_out + o
}

/// What [`Ppo::act`] writes.
#[derive(Clone, Debug, Default)]
pub struct ActOutput<T> {
    /// Pre-tanh samples `[batch, act_dim]`.
    pub pre_tanh: Vec<T>,
    /// Actions `tanh(u)` `[batch, act_dim]`.
    pub action: Vec<T>,
    /// Gaussian log-probs of `u` `[batch]`.
    pub log_prob: Vec<f64>,
    /// `V(s)` `[batch]`.
    pub values: Vec<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::PolicyCache;

    #[test]
    fn gae_matches_a_hand_computation() {
        // Three steps: a plain step, a truncation (bootstraps, cuts the trace),
        // then a termination (no bootstrap). gamma 0.9, lambda 0.5.
        let (g, l) = (0.9, 0.5);
        let rewards = [1.0, 2.0, 3.0];
        let values = [0.5, 1.0, 1.5];
        let next_values = [1.0, 4.0, 7.0];
        let terminated = [false, false, true];
        let ended = [false, true, true];
        let (adv, ret) = gae(&rewards, &values, &next_values, &terminated, &ended, g, l);
        let d2 = 3.0 - 1.5; // terminated: no bootstrap
        let d1 = 2.0 + 0.9 * 4.0 - 1.0; // truncated: bootstraps V(s'), trace cut
        let d0 = 1.0 + 0.9 * 1.0 - 0.5;
        let want = [d0 + g * l * d1, d1, d2];
        for i in 0..3 {
            assert!(
                (adv[i] - want[i]).abs() < 1e-12,
                "{i}: {} vs {}",
                adv[i],
                want[i]
            );
            assert!((ret[i] - (want[i] + values[i])).abs() < 1e-12);
        }
    }

    #[test]
    fn the_annealed_learning_rate_falls_linearly_to_zero() {
        let mut c = PpoConfig::default();
        assert_eq!(c.lr_at(5_000_000), 3e-4, "constant unless annealed");
        c.lr_anneal_steps = 1000;
        assert_eq!(c.lr_at(0), 3e-4);
        assert!((c.lr_at(250) - 2.25e-4).abs() < 1e-15);
        assert_eq!(c.lr_at(1000), 0.0);
        assert_eq!(c.lr_at(4000), 0.0, "never negative past the budget");
    }

    #[test]
    fn running_statistics_match_the_batch_moments() {
        let mut s = RunningMeanStd::new(2);
        let rows: Vec<f64> = (0..40).map(|i| f64::from(i) * 0.25 - 3.0).collect();
        s.update(&rows[..20], 10);
        s.update(&rows[20..], 10);
        for j in 0..2 {
            let col: Vec<f64> = rows.chunks(2).map(|r| r[j]).collect();
            let mean = col.iter().sum::<f64>() / 20.0;
            let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 20.0;
            // The initial count of 1e-4 weighs the prior (0, 1) in a little.
            assert!((s.mean[j] - mean).abs() < 1e-4, "{} vs {mean}", s.mean[j]);
            assert!((s.var[j] - var).abs() < 1e-3, "{} vs {var}", s.var[j]);
        }
    }

    #[test]
    fn the_exported_policy_acts_on_raw_observations_as_the_learner_on_normalised_ones() {
        let mut ppo: Ppo<f64> = Ppo::new(3, 2, PpoConfig::default(), 1).unwrap();
        ppo.obs_norm = RunningMeanStd {
            mean: vec![1.0, -2.0, 0.5],
            var: vec![4.0, 0.25, 9.0],
            count: 100.0,
        };
        let raw = [0.3, -1.0, 2.0, 5.0, 0.0, -3.0];
        let mut normalised = raw;
        ppo.obs_norm.normalize(&mut normalised);
        let exported = ppo.export_policy().unwrap();
        let (mut cache, mut a, mut b) = (PolicyCache::default(), [0.0; 4], [0.0; 4]);
        exported.deterministic(&raw, 2, &mut cache, &mut a);
        ppo.actor.deterministic(&normalised, 2, &mut cache, &mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-12, "{a:?} vs {b:?}");
        }
    }
}
