//! Behaviour cloning: ts2c's squashed-Gaussian policy fitted to a teacher's
//! demonstrations by maximum likelihood. The negative log-likelihood of a
//! demonstrated action `a` is that of `u = atanh(a)` under the policy's
//! Gaussian plus the squash correction `log(1 - a^2 + eps)`, which does not
//! depend on the parameters; actions at the bounds are pulled in by 1e-6.

use rand_chacha::ChaCha8Rng;

use crate::adam::{Adam, AdamConfig};
use crate::error::{Error, Result};
use crate::mlp::MlpCache;
use crate::policy::{HALF_LOG_2PI, PolicyConfig, SquashedGaussian};
use crate::real::Real;

/// BC hyper-parameters.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct BcConfig {
    /// Hidden widths of the policy. Default `[256, 256]` (the paper's nets).
    pub hidden: Vec<usize>,
    /// Minibatch size. Default 256.
    pub batch_size: usize,
    /// Passes over the demonstrations. Default 20.
    pub epochs: usize,
    /// Adam. Default lr 1e-3.
    pub adam: AdamConfig,
    /// Log-std clamp.
    pub policy: PolicyConfig,
}

impl Default for BcConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            batch_size: 256,
            epochs: 20,
            adam: AdamConfig {
                lr: 1e-3,
                ..AdamConfig::default()
            },
            policy: PolicyConfig::default(),
        }
    }
}

/// How far inside `(-1, 1)` a demonstrated action is pulled before `atanh`.
const BOUND: f64 = 1e-6;

/// A policy being cloned, with its optimiser.
#[derive(Clone, Debug)]
pub struct Bc<T> {
    /// Settings.
    pub config: BcConfig,
    /// The policy.
    pub actor: SquashedGaussian<T>,
    adam: Adam<T>,
    cache: MlpCache<T>,
    grads: Vec<T>,
}

impl BcConfig {
    /// Checks sizes.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] when the minibatch or the epoch count is 0.
    pub fn validate(&self) -> Result<()> {
        if self.batch_size == 0 || self.epochs == 0 {
            return Err(Error::InvalidConfig(
                "bc: batch_size and epochs must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

impl<T: Real> Bc<T> {
    /// A fresh policy for `obs_dim` / `act_dim`, initialised from `seed`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for zero dimensions or sizes.
    pub fn new(obs_dim: usize, act_dim: usize, config: BcConfig, seed: u64) -> Result<Self> {
        use rand::SeedableRng;
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actor =
            SquashedGaussian::new(obs_dim, act_dim, &config.hidden, config.policy, &mut rng)?;
        Ok(Self::over(actor, config))
    }

    /// Cloning into a given policy.
    pub fn over(actor: SquashedGaussian<T>, config: BcConfig) -> Self {
        let n = actor.net.params().len();
        Self {
            adam: Adam::new(config.adam, n),
            grads: vec![T::zero(); n],
            cache: MlpCache::default(),
            config,
            actor,
        }
    }

    /// The mean negative log-likelihood of `actions` (`[n, act_dim]`) at `obs`
    /// (`[n, obs_dim]`); its gradient is left in [`Bc::grads`].
    ///
    /// # Errors
    /// [`Error::Shape`] when the slices do not match `n`.
    pub fn nll_and_grads(&mut self, obs: &[T], actions: &[T], n: usize) -> Result<f64> {
        let (od, ad) = (self.actor.obs_dim(), self.actor.act_dim());
        if n == 0 || obs.len() != n * od || actions.len() != n * ad {
            return Err(Error::Shape(format!(
                "bc batch of {n}: {} obs and {} action values",
                obs.len(),
                actions.len()
            )));
        }
        let (lo, hi) = (
            self.config.policy.log_std_min,
            self.config.policy.log_std_max,
        );
        let eps = self.config.policy.squash_eps;
        let head = self.actor.net.forward(obs, n, &mut self.cache).to_vec();
        let mut d_head = vec![T::zero(); head.len()];
        let (mut nll, nf) = (0.0, n as f64);
        for b in 0..n {
            for j in 0..ad {
                let a = actions[b * ad + j]
                    .to_f64_lossy()
                    .clamp(-1.0 + BOUND, 1.0 - BOUND);
                let u = a.atanh();
                let (mean, raw) = (
                    head[b * 2 * ad + j].to_f64_lossy(),
                    head[b * 2 * ad + ad + j].to_f64_lossy(),
                );
                let log_std = raw.clamp(lo, hi);
                let var = (2.0 * log_std).exp();
                let diff = u - mean;
                nll -= (-diff * diff / (2.0 * var)
                    - log_std
                    - HALF_LOG_2PI
                    - (1.0 - a * a + eps).ln())
                    / nf;
                d_head[b * 2 * ad + j] = T::of(-diff / var / nf);
                if (lo..=hi).contains(&raw) {
                    d_head[b * 2 * ad + ad + j] = T::of(-(diff * diff / var - 1.0) / nf);
                }
            }
        }
        self.actor
            .net
            .backward(&mut self.cache, &d_head, Some(&mut self.grads), None);
        Ok(nll)
    }

    /// One Adam step on a minibatch; returns its loss.
    ///
    /// # Errors
    /// As [`Bc::nll_and_grads`].
    pub fn step(&mut self, obs: &[T], actions: &[T], n: usize) -> Result<f64> {
        let nll = self.nll_and_grads(obs, actions, n)?;
        self.adam.step(self.actor.net.params_mut(), &self.grads);
        Ok(nll)
    }

    /// The gradient of the last [`Bc::nll_and_grads`].
    pub fn grads(&self) -> &[T] {
        &self.grads
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::PolicyCache;

    fn small() -> BcConfig {
        BcConfig {
            hidden: vec![6],
            ..BcConfig::default()
        }
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        let mut bc: Bc<f64> = Bc::new(3, 2, small(), 4).unwrap();
        let obs = [0.1, -0.4, 0.8, 1.2, 0.3, -0.7, -0.2, 0.5, 0.9];
        let actions = [0.3, -0.9, 1.0, 0.2, -0.5, 0.6];
        bc.nll_and_grads(&obs, &actions, 3).unwrap();
        let grads = bc.grads().to_vec();
        for (i, g) in grads.iter().enumerate() {
            let mut probe = bc.clone();
            let h = 1e-6;
            probe.actor.net.params_mut()[i] += h;
            let up = probe.nll_and_grads(&obs, &actions, 3).unwrap();
            probe.actor.net.params_mut()[i] -= 2.0 * h;
            let down = probe.nll_and_grads(&obs, &actions, 3).unwrap();
            let fd = (up - down) / (2.0 * h);
            assert!((fd - g).abs() < 1e-6 * (1.0 + fd.abs()), "{i}: {fd} vs {g}");
        }
    }

    #[test]
    fn cloning_a_linear_teacher_recovers_its_actions() {
        let mut bc: Bc<f64> = Bc::new(2, 1, small(), 1).unwrap();
        let teacher = |s: &[f64]| (0.8 * s[0] - 0.5 * s[1]).tanh();
        let obs: Vec<f64> = (0..512).map(|i| (f64::from(i) * 0.731).sin()).collect();
        let actions: Vec<f64> = obs.chunks(2).map(teacher).collect();
        for _ in 0..1500 {
            bc.step(&obs, &actions, 256).unwrap();
        }
        let mut out = vec![0.0; 256];
        bc.actor
            .deterministic(&obs, 256, &mut PolicyCache::default(), &mut out);
        let err = out
            .iter()
            .zip(&actions)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 0.05, "largest error {err}");
    }
}
