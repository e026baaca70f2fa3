//! The squashed Gaussian policy: `a = tanh(mean + eps * std)`, with SB3's tanh-corrected log-prob.

use rand::Rng;
use rand_distr::StandardNormal;

use crate::error::{Error, Result};
use crate::mlp::{Mlp, MlpCache, MlpShape};
use crate::real::Real;

/// Bounds and constants of the squashed Gaussian.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PolicyConfig {
    /// Lower clamp of log std. Default -20 (SB3's LOG_STD_MIN).
    pub log_std_min: f64,
    /// Upper clamp of log std. Default 2 (SB3's LOG_STD_MAX).
    pub log_std_max: f64,
    /// Epsilon in `log(1 - tanh(u)^2 + eps)`. Default 1e-6 (SB3's default).
    pub squash_eps: f64,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            log_std_min: -20.0,
            log_std_max: 2.0,
            squash_eps: 1e-6,
        }
    }
}

/// `log(2 pi) / 2`, the constant of a Gaussian's log-density (PPO's and BC's
/// log-likelihoods of given pre-tanh samples).
pub(crate) const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_8;

/// A tanh-squashed diagonal Gaussian policy over `[-1, 1]^act_dim`.
///
/// One MLP outputs `[mean (act_dim), log_std (act_dim)]` per row; this is
/// SB3's actor with its two heads stacked into one output layer.
#[derive(Clone, Debug, PartialEq)]
pub struct SquashedGaussian<T> {
    /// The trunk and both heads.
    pub net: Mlp<T>,
    /// Clamp bounds and squash epsilon.
    pub config: PolicyConfig,
    act_dim: usize,
}

/// Everything a forward pass keeps for [`SquashedGaussian::backward`]; reused across calls.
#[derive(Clone, Debug, Default)]
pub struct PolicyCache<T> {
    net: MlpCache<T>,
    noise: Vec<T>,
    std: Vec<T>,
    action: Vec<T>,
    log_prob: Vec<T>,
    clamp_active: Vec<bool>,
    d_out: Vec<T>,
}

impl<T: Real> PolicyCache<T> {
    /// Actions of the last sample, `[batch, act_dim]`.
    pub fn action(&self) -> &[T] {
        &self.action
    }

    /// Log-probabilities of the last sample, `[batch]`.
    pub fn log_prob(&self) -> &[T] {
        &self.log_prob
    }

    /// Standard-normal noise buffer for the next sample, `[batch, act_dim]`.
    pub fn noise_mut(&mut self, len: usize) -> &mut [T] {
        self.noise.resize(len, T::zero());
        &mut self.noise
    }
}

impl<T: Real> SquashedGaussian<T> {
    /// A freshly initialised policy for `obs_dim -> act_dim` with the given hidden widths.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] on a zero width or an empty clamp range.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        config: PolicyConfig,
        rng: &mut impl Rng,
    ) -> Result<Self> {
        let shape = MlpShape::new(obs_dim, hidden, 2 * act_dim)?;
        Self::from_net(Mlp::new(shape, rng), config)
    }

    /// Wraps an existing net whose output is `[mean, log_std]`.
    ///
    /// # Errors
    /// [`Error::Shape`] when the output width is odd; [`Error::InvalidConfig`] on bad bounds.
    pub fn from_net(net: Mlp<T>, config: PolicyConfig) -> Result<Self> {
        let out = net.shape().output();
        if !out.is_multiple_of(2) {
            return Err(Error::Shape(format!(
                "policy net must output [mean, log_std], got odd width {out}"
            )));
        }
        if config.log_std_min >= config.log_std_max || config.squash_eps < 0.0 {
            return Err(Error::InvalidConfig(format!(
                "bad policy bounds {config:?}"
            )));
        }
        Ok(Self {
            net,
            config,
            act_dim: out / 2,
        })
    }

    /// Loads a policy file written by [`crate::Sac::save_policy`] (any layer sizes).
    ///
    /// # Errors
    /// [`Error::Io`] when unreadable, [`Error::Format`] when it holds no policy.
    pub fn load(path: &std::path::Path) -> Result<Self> {
        Self::from_checkpoint(&crate::checkpoint::Checkpoint::load(path)?)
    }

    /// A policy from a checkpoint holding `policy.{l}.weight|bias` (e.g. `Learner.GetPolicy`'s bytes).
    ///
    /// # Errors
    /// [`Error::Format`] when it holds no policy.
    pub fn from_checkpoint(ck: &crate::checkpoint::Checkpoint) -> Result<Self> {
        let shape = ck.mlp_shape("policy")?;
        let mut net = Mlp::from_params(shape.clone(), vec![T::zero(); shape.num_params()])?;
        ck.get_mlp_into("policy", &mut net)?;
        let defaults = PolicyConfig::default();
        let config = PolicyConfig {
            log_std_min: ck.meta("log_std_min").unwrap_or(defaults.log_std_min),
            log_std_max: ck.meta("log_std_max").unwrap_or(defaults.log_std_max),
            ..defaults
        };
        Self::from_net(net, config)
    }

    /// The policy as a checkpoint, `policy.{l}.weight|bias` (the last layer's
    /// rows are `[mean; log_std]`): what [`Self::load`] and a Python script read.
    pub fn checkpoint(&self) -> crate::checkpoint::Checkpoint {
        let mut ck = crate::checkpoint::Checkpoint::default();
        ck.put_mlp("policy", &self.net);
        ck.set_meta("format", "ts2c-policy-v1");
        ck.set_meta("sizes", format!("{:?}", self.net.shape().sizes()));
        ck.set_meta("log_std_min", self.config.log_std_min);
        ck.set_meta("log_std_max", self.config.log_std_max);
        ck
    }

    /// Writes [`Self::checkpoint`] to `path`.
    ///
    /// # Errors
    /// [`Error::Io`] / [`Error::Format`] when the file cannot be written.
    pub fn save(&self, path: &std::path::Path) -> Result<()> {
        self.checkpoint().save(path)
    }

    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.net.shape().input()
    }

    /// Samples with fresh standard-normal noise from `rng`; see [`Self::sample_with_noise`].
    pub fn sample(&self, obs: &[T], batch: usize, cache: &mut PolicyCache<T>, rng: &mut impl Rng) {
        for e in cache.noise_mut(batch * self.act_dim) {
            *e = T::of(rng.sample::<f64, _>(StandardNormal));
        }
        self.sample_cached_noise(obs, batch, cache);
    }

    /// Reparameterised sample `a = tanh(mean + noise * std)` and its log-prob,
    /// left in `cache.action()` and `cache.log_prob()`.
    pub fn sample_with_noise(
        &self,
        obs: &[T],
        batch: usize,
        noise: &[T],
        cache: &mut PolicyCache<T>,
    ) {
        cache
            .noise_mut(batch * self.act_dim)
            .copy_from_slice(&noise[..batch * self.act_dim]);
        self.sample_cached_noise(obs, batch, cache);
    }

    fn sample_cached_noise(&self, obs: &[T], batch: usize, cache: &mut PolicyCache<T>) {
        let _flush = crate::parallel::FlushDenormals::new();
        let a_dim = self.act_dim;
        let n = batch * a_dim;
        let out = self.net.forward(obs, batch, &mut cache.net);
        cache.std.resize(n, T::zero());
        cache.action.resize(n, T::zero());
        cache.clamp_active.resize(n, false);
        cache.log_prob.resize(batch, T::zero());
        let (lo, hi) = (
            T::of(self.config.log_std_min),
            T::of(self.config.log_std_max),
        );
        let squash_eps = T::of(self.config.squash_eps);
        let half_log_2pi = T::of((2.0 * std::f64::consts::PI).sqrt().ln());
        let two = T::of(2.0);
        for b in 0..batch {
            let row = &out[b * 2 * a_dim..(b + 1) * 2 * a_dim];
            let (mut gauss, mut squash) = (T::zero(), T::zero());
            for j in 0..a_dim {
                let i = b * a_dim + j;
                let mean = row[j];
                let raw = row[a_dim + j];
                cache.clamp_active[i] = raw >= lo && raw <= hi;
                let std = raw.max(lo).min(hi).exp();
                let u = mean + cache.noise[i] * std;
                let a = u.tanh();
                let diff = u - mean;
                gauss = gauss - diff * diff / (two * std * std) - std.ln() - half_log_2pi;
                squash = squash + (T::one() - a * a + squash_eps).ln();
                cache.std[i] = std;
                cache.action[i] = a;
            }
            cache.log_prob[b] = gauss - squash;
        }
    }

    /// `k` draws per state for `batch` states, `[batch, k, act_dim]` into `out`:
    /// the samples behind a K-sample estimate of `E_{a ~ pi(.|s)} Q(s, a)` (Eq. 9).
    /// One forward pass over the states repeated `k` times each.
    pub fn sample_k(
        &self,
        obs: &[T],
        batch: usize,
        k: usize,
        cache: &mut PolicyCache<T>,
        rng: &mut impl Rng,
        out: &mut Vec<T>,
    ) {
        let od = self.obs_dim();
        let mut repeated = Vec::with_capacity(batch * k * od);
        for state in obs.chunks_exact(od).take(batch) {
            for _ in 0..k {
                repeated.extend_from_slice(state);
            }
        }
        self.sample(&repeated, batch * k, cache, rng);
        out.clear();
        out.extend_from_slice(cache.action());
    }

    /// The Gaussian the policy samples from before its squash, for `batch` rows:
    /// means and stds (log std clamped as in sampling), `[batch, act_dim]` each.
    pub fn gaussian(
        &self,
        obs: &[T],
        batch: usize,
        cache: &mut PolicyCache<T>,
        mean: &mut Vec<T>,
        std: &mut Vec<T>,
    ) {
        let _flush = crate::parallel::FlushDenormals::new();
        let a_dim = self.act_dim;
        let (lo, hi) = (
            T::of(self.config.log_std_min),
            T::of(self.config.log_std_max),
        );
        let out = self.net.forward(obs, batch, &mut cache.net);
        mean.clear();
        std.clear();
        for row in out.chunks_exact(2 * a_dim).take(batch) {
            mean.extend_from_slice(&row[..a_dim]);
            std.extend(row[a_dim..].iter().map(|r| r.max(lo).min(hi).exp()));
        }
    }

    /// Deterministic action `tanh(mean)` for `batch` rows, written to `out`.
    pub fn deterministic(
        &self,
        obs: &[T],
        batch: usize,
        cache: &mut PolicyCache<T>,
        out: &mut [T],
    ) {
        let _flush = crate::parallel::FlushDenormals::new();
        let a_dim = self.act_dim;
        let net_out = self.net.forward(obs, batch, &mut cache.net);
        for b in 0..batch {
            for j in 0..a_dim {
                out[b * a_dim + j] = net_out[b * 2 * a_dim + j].tanh();
            }
        }
    }

    /// Backward pass of the last sample given `dL/d action` and `dL/d log_prob` per row;
    /// writes `dL/d params` into `grads`.
    ///
    /// Uses the reparameterisation `u = mean + noise * std`: the Gaussian term of
    /// the log-prob contributes only `-1` per dimension to `d/d log_std`, and the
    /// squash term `-log(1 - a^2 + eps)` contributes `sq = 2a(1-a^2)/(1-a^2+eps)`
    /// to `d/du` (see Xue et al., ICLR 2023, Eq. 11).
    pub fn backward(
        &self,
        cache: &mut PolicyCache<T>,
        d_action: &[T],
        d_log_prob: &[T],
        grads: &mut [T],
    ) {
        let a_dim = self.act_dim;
        let batch = cache.log_prob.len();
        let squash_eps = T::of(self.config.squash_eps);
        let two = T::of(2.0);
        cache.d_out.resize(batch * 2 * a_dim, T::zero());
        for (b, &d_lp) in d_log_prob.iter().enumerate().take(batch) {
            for j in 0..a_dim {
                let i = b * a_dim + j;
                let a = cache.action[i];
                let one_minus_a2 = T::one() - a * a;
                let sq = two * a * one_minus_a2 / (one_minus_a2 + squash_eps);
                let d_u = d_action[i] * one_minus_a2 + d_lp * sq;
                let d_mean = d_u;
                let d_log_std = if cache.clamp_active[i] {
                    d_u * cache.noise[i] * cache.std[i] - d_lp
                } else {
                    T::zero()
                };
                cache.d_out[b * 2 * a_dim + j] = d_mean;
                cache.d_out[b * 2 * a_dim + a_dim + j] = d_log_std;
            }
        }
        let d_out = std::mem::take(&mut cache.d_out);
        self.net.backward(&mut cache.net, &d_out, Some(grads), None);
        cache.d_out = d_out;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// L = sum_b sum_j w_bj a_bj + sum_b v_b logp_b, to probe both upstream gradients.
    fn probe(
        policy: &SquashedGaussian<f64>,
        obs: &[f64],
        noise: &[f64],
        cache: &mut PolicyCache<f64>,
    ) -> f64 {
        let batch = noise.len() / policy.act_dim();
        policy.sample_with_noise(obs, batch, noise, cache);
        let act: f64 = cache
            .action()
            .iter()
            .enumerate()
            .map(|(i, a)| a * (1.0 + 0.3 * i as f64).cos())
            .sum();
        let lp: f64 = cache
            .log_prob()
            .iter()
            .enumerate()
            .map(|(b, l)| l * (0.5 - 0.2 * b as f64))
            .sum();
        act + lp
    }

    #[test]
    fn log_prob_gradient_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut policy: SquashedGaussian<f64> =
            SquashedGaussian::new(3, 2, &[6, 5], PolicyConfig::default(), &mut rng).unwrap();
        // Push one log-std bias below the lower clamp so the clamp's zero gradient
        // is exercised. (The upper clamp saturates tanh, where 1-ulp rounding in
        // tanh swamps a finite difference; the reference test covers that side.)
        let bias = policy.net.shape().bias_range(2);
        policy.net.params_mut()[bias.start + 3] = -25.0;
        let batch = 4;
        let obs: Vec<f64> = (0..batch * 3)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let noise: Vec<f64> = (0..batch * 2).map(|_| rng.sample(StandardNormal)).collect();
        let mut cache = PolicyCache::default();
        probe(&policy, &obs, &noise, &mut cache);
        let d_action: Vec<f64> = (0..batch * 2)
            .map(|i| (1.0 + 0.3 * i as f64).cos())
            .collect();
        let d_logp: Vec<f64> = (0..batch).map(|b| 0.5 - 0.2 * b as f64).collect();
        let mut grads = vec![0.0; policy.net.params().len()];
        policy.backward(&mut cache, &d_action, &d_logp, &mut grads);
        let h = 1e-6;
        let mut max_err: f64 = 0.0;
        for (p, &g) in grads.iter().enumerate() {
            let orig = policy.net.params()[p];
            policy.net.params_mut()[p] = orig + h;
            let up = probe(&policy, &obs, &noise, &mut cache);
            policy.net.params_mut()[p] = orig - h;
            let down = probe(&policy, &obs, &noise, &mut cache);
            policy.net.params_mut()[p] = orig;
            max_err = max_err.max(((up - down) / (2.0 * h) - g).abs());
        }
        assert!(max_err < 1e-8, "policy grad error {max_err}");
    }

    #[test]
    fn log_prob_matches_hand_computation() {
        // One obs, zero weights: mean = b_mean, log_std = b_log_std exactly.
        let shape = MlpShape::new(1, &[1], 2).unwrap();
        let mut params = vec![0.0; shape.num_params()];
        let bias = shape.bias_range(1);
        params[bias.start] = 0.3; // mean
        params[bias.start + 1] = -0.5; // log std
        let policy = SquashedGaussian::from_net(
            Mlp::from_params(shape, params).unwrap(),
            PolicyConfig::default(),
        )
        .unwrap();
        let mut cache = PolicyCache::default();
        policy.sample_with_noise(&[0.7], 1, &[0.8], &mut cache);
        let std = (-0.5f64).exp();
        let u = 0.3 + 0.8 * std;
        let a = u.tanh();
        let want = -0.8 * 0.8 / 2.0
            - (-0.5)
            - 0.5 * (2.0 * std::f64::consts::PI).ln()
            - (1.0 - a * a + 1e-6).ln();
        assert!((cache.action()[0] - a).abs() < 1e-15);
        assert!(
            (cache.log_prob()[0] - want).abs() < 1e-12,
            "{} vs {want}",
            cache.log_prob()[0]
        );
    }

    #[test]
    fn k_samples_are_draws_of_each_state_in_order() {
        // Zero weights: every state has mean 0.3 and std e^-0.5, so the sample
        // mean of many draws is E[tanh(0.3 + N(0, e^-1))].
        let shape = MlpShape::new(2, &[1], 2).unwrap();
        let mut params = vec![0.0; shape.num_params()];
        let bias = shape.bias_range(1);
        params[bias.start] = 0.3;
        params[bias.start + 1] = -0.5;
        let policy = SquashedGaussian::from_net(
            Mlp::from_params(shape, params).unwrap(),
            PolicyConfig::default(),
        )
        .unwrap();
        let (mut cache, mut out) = (PolicyCache::default(), Vec::new());
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        policy.sample_k(
            &[0.1, 0.2, 0.3, 0.4],
            2,
            4000,
            &mut cache,
            &mut rng,
            &mut out,
        );
        assert_eq!(out.len(), 2 * 4000);
        // The same draws as one sample over the states repeated in place.
        let repeated: Vec<f64> = [[0.1, 0.2]; 4000]
            .iter()
            .chain(&[[0.3, 0.4]; 4000])
            .flatten()
            .copied()
            .collect();
        policy.sample(
            &repeated,
            8000,
            &mut cache,
            &mut ChaCha8Rng::seed_from_u64(3),
        );
        assert_eq!(out, cache.action());
        // Numerical expectation by a fine grid over the Gaussian.
        let std = (-0.5f64).exp();
        let (mut num, mut den) = (0.0, 0.0);
        for i in -4000..=4000 {
            let z = f64::from(i) / 500.0;
            let w = (-z * z / 2.0).exp();
            num += w * (0.3 + std * z).tanh();
            den += w;
        }
        for state in out.chunks(4000) {
            let mean = state.iter().sum::<f64>() / 4000.0;
            assert!((mean - num / den).abs() < 0.02, "{mean} vs {}", num / den);
        }
    }
}
