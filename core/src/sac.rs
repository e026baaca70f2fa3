//! The SAC student with the TS2C intervention-minimisation penalty, readable top to bottom.
//!
//! One [`Sac::update`] is one gradient step in Stable-Baselines3's order:
//! alpha, then both critics, then the actor against the *updated* critics, then
//! Polyak averaging of both targets. The critic target is the paper's
//! `y' = r - lambda * T(s') + gamma (1 - d) [min Qtarget(s', a') - alpha log pi(a'|s')]`
//! (Xue et al., ICLR 2023, Eq. 10); lambda = 0 gives plain SAC. With
//! [`SacConfig::egpo`] set it is EGPO's student instead (see [`crate::egpo`]):
//! a conservative term on takeover steps and cost critics under a PID multiplier.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::adam::{Adam, AdamConfig};
use crate::batch::{Batch, concat_rows};
use crate::egpo::{EgpoConfig, PidLagrangian};
use crate::error::{Error, Result};
use crate::mlp::{Mlp, MlpCache, MlpShape};
use crate::policy::{PolicyCache, PolicyConfig, SquashedGaussian};
use crate::real::Real;

/// Every SAC hyper-parameter, with the paper's defaults.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct SacConfig {
    /// Hidden widths of actor and critics. Default [256, 256].
    pub hidden: Vec<usize>,
    /// Discount gamma. Default 0.99.
    pub gamma: f64,
    /// Polyak rate tau of the target critics. Default 0.005.
    pub tau: f64,
    /// Minibatch size. Default 256.
    pub batch_size: usize,
    /// Actor learning rate. Default 1e-4 (the paper's table; SB3 uses 3e-4).
    pub actor_lr: f64,
    /// Critic learning rate. Default 1e-4.
    pub critic_lr: f64,
    /// Learning rate of log alpha. Default 1e-4.
    pub alpha_lr: f64,
    /// Adam betas and epsilon (the lr fields above override its `lr`).
    pub adam: AdamConfig,
    /// Initial entropy temperature alpha. Default 1.0 (SB3's "auto").
    pub initial_alpha: f64,
    /// Learn alpha towards the target entropy. Default true.
    pub auto_alpha: bool,
    /// Target entropy; `None` means `-act_dim`. Default None.
    pub target_entropy: Option<f64>,
    /// Intervention-minimisation penalty lambda on `takeover(s')`. Default 1 (paper); 0 turns it off.
    pub intervention_penalty: f64,
    /// Policy clamp bounds.
    pub policy: PolicyConfig,
    /// EGPO's conservative term, cost critics and PID multiplier; unset: SAC
    /// (with the TS2C penalty when `intervention_penalty` is not 0). Default unset.
    pub egpo: Option<EgpoConfig>,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            actor_lr: 1e-4,
            critic_lr: 1e-4,
            alpha_lr: 1e-4,
            adam: AdamConfig::default(),
            initial_alpha: 1.0,
            auto_alpha: true,
            target_entropy: None,
            intervention_penalty: 1.0,
            policy: PolicyConfig::default(),
            egpo: None,
        }
    }
}

impl SacConfig {
    /// Checks ranges.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the offending field.
    pub fn validate(&self) -> Result<()> {
        let bad = |msg: &str| Err(Error::InvalidConfig(format!("sac: {msg}")));
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("gamma must be in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.tau) {
            return bad("tau must be in [0, 1]");
        }
        if self.batch_size == 0 {
            return bad("batch_size must be positive");
        }
        if [self.actor_lr, self.critic_lr, self.alpha_lr]
            .iter()
            .any(|lr| lr.is_nan() || *lr <= 0.0)
        {
            return bad("learning rates must be positive");
        }
        if self.initial_alpha.is_nan() || self.initial_alpha <= 0.0 {
            return bad("initial_alpha must be positive");
        }
        if !self.intervention_penalty.is_finite() {
            return bad("intervention_penalty must be finite");
        }
        if let Some(egpo) = &self.egpo {
            egpo.validate()?;
        }
        Ok(())
    }

    fn adam(&self, lr: f64) -> AdamConfig {
        AdamConfig { lr, ..self.adam }
    }
}

/// What one update measured, for logs and metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct SacStats {
    /// `0.5 (mse(Q1, y') + mse(Q2, y'))`.
    pub critic_loss: f64,
    /// `mean(alpha log pi(a|s) - min Q(s, a))`, a ~ pi, updated critics.
    pub actor_loss: f64,
    /// `-mean(log_alpha (log pi + target_entropy))`.
    pub alpha_loss: f64,
    /// alpha used in this update (before its own step).
    pub alpha: f64,
    /// Policy entropy estimate `-mean(log pi(a|s))`.
    pub entropy: f64,
    /// Mean of both critics on the batch's (s, a) before the step.
    pub mean_q: f64,
    /// EGPO: `mean(T(s) (Q(s, a_b) - Q(s, a_s)))` over both critics, the gap its
    /// conservative term widens (0 without EGPO).
    pub conservative_gap: f64,
    /// EGPO: `0.5 (mse(Qc1, yc) + mse(Qc2, yc))` of the cost critics (0 without EGPO).
    pub cost_critic_loss: f64,
    /// EGPO: the Lagrangian multiplier the actor loss used (0 without EGPO).
    pub lambda: f64,
}

/// The per-sample soft Bellman target with the intervention penalty
/// (Xue et al., ICLR 2023, Eq. 10): `(r - lambda T(s')) + ((1 - d) gamma) (min_q' - alpha logp')`,
/// in SB3's order of operations.
#[allow(clippy::too_many_arguments)]
pub fn soft_q_target<T: Real>(
    reward: T,
    takeover_next: T,
    terminated: T,
    min_q_next: T,
    log_prob_next: T,
    alpha: T,
    gamma: T,
    lambda: T,
) -> T {
    (reward - lambda * takeover_next)
        + ((T::one() - terminated) * gamma) * (min_q_next - alpha * log_prob_next)
}

/// Mean squared error `mean((q - y)^2)`; the twin-critic loss is half the sum over both critics.
pub fn mse<T: Real>(q: &[T], y: &[T]) -> f64 {
    let sum: f64 = q
        .iter()
        .zip(y)
        .map(|(q, y)| (*q - *y).to_f64_lossy().powi(2))
        .sum();
    sum / q.len() as f64
}

/// SAC's actor loss `mean(alpha log pi - min Q)` (Xue et al., ICLR 2023, Eq. 11).
pub fn actor_loss<T: Real>(log_prob: &[T], min_q: &[T], alpha: T) -> f64 {
    let sum: f64 = log_prob
        .iter()
        .zip(min_q)
        .map(|(lp, q)| (alpha * *lp - *q).to_f64_lossy())
        .sum();
    sum / log_prob.len() as f64
}

/// SAC's temperature loss `-mean(log_alpha (log pi + target_entropy))` and its gradient in log_alpha.
pub fn alpha_loss<T: Real>(log_alpha: T, log_prob: &[T], target_entropy: T) -> (f64, T) {
    let n = T::of(log_prob.len() as f64);
    let mean_term = log_prob.iter().map(|lp| *lp + target_entropy).sum::<T>() / n;
    let loss = -(log_prob
        .iter()
        .map(|lp| log_alpha * (*lp + target_entropy))
        .sum::<T>()
        / n);
    (loss.to_f64_lossy(), -mean_term)
}

/// Polyak averaging in torch's order: `target = target (1 - tau) + tau source`.
pub fn polyak_update<T: Real>(target: &mut [T], source: &[T], tau: f64) {
    let keep = T::of(1.0 - tau);
    let tau = T::of(tau);
    for (t, s) in target.iter_mut().zip(source) {
        *t = *t * keep + tau * *s;
    }
}

/// One critic with its target, optimiser and working buffers, so the twins
/// can be stepped on two threads with no shared mutable state.
#[derive(Clone, Debug)]
pub struct Critic<T> {
    /// The online Q-network `Q(concat(s, a))`.
    pub net: Mlp<T>,
    /// Its Polyak-averaged target.
    pub target: Mlp<T>,
    /// Its optimiser.
    pub opt: Adam<T>,
    cache: MlpCache<T>,
    target_cache: MlpCache<T>,
    grads: Vec<T>,
    d_q: Vec<T>,
    d_action: Vec<T>,
    pair_obs: Vec<T>,
    pair_act: Vec<T>,
}

impl<T: Real> Critic<T> {
    fn new(net: Mlp<T>, adam: AdamConfig) -> Self {
        let n = net.params().len();
        Self {
            target: net.clone(),
            net,
            opt: Adam::new(adam, n),
            cache: MlpCache::default(),
            target_cache: MlpCache::default(),
            grads: vec![T::zero(); n],
            d_q: Vec::new(),
            d_action: Vec::new(),
            pair_obs: Vec::new(),
            pair_act: Vec::new(),
        }
    }

    /// Gradient of the critic loss in this critic's parameters (last computed).
    pub fn grads(&self) -> &[T] {
        &self.grads
    }

    fn target_q(
        &mut self,
        obs: &[T],
        act: &[T],
        obs_dim: usize,
        act_dim: usize,
        batch: usize,
    ) -> &[T] {
        let input = self.target_cache.input_mut(self.target.shape(), batch);
        concat_rows(input, obs, obs_dim, act, act_dim, batch);
        self.target.forward_cached(&mut self.target_cache)
    }

    fn q(&mut self, obs: &[T], act: &[T], obs_dim: usize, act_dim: usize, batch: usize) -> &[T] {
        let input = self.cache.input_mut(self.net.shape(), batch);
        concat_rows(input, obs, obs_dim, act, act_dim, batch);
        self.net.forward_cached(&mut self.cache)
    }

    /// MSE to `y` and its gradient scaled by 1/2 (the twin loss is the mean of both MSEs).
    fn loss_and_grads(&mut self, batch: &Batch<T>, y: &[T]) -> (f64, f64) {
        let q = self
            .q(
                &batch.obs,
                &batch.action,
                batch.obs_dim,
                batch.act_dim,
                batch.size,
            )
            .to_vec();
        let n = T::of(batch.size as f64);
        self.d_q.clear();
        self.d_q.extend(q.iter().zip(y).map(|(q, y)| (*q - *y) / n));
        let d_q = std::mem::take(&mut self.d_q);
        self.net
            .backward(&mut self.cache, &d_q, Some(&mut self.grads), None);
        self.d_q = d_q;
        let mean_q = q.iter().map(|v| v.to_f64_lossy()).sum::<f64>() / q.len() as f64;
        (mse(&q, y), mean_q)
    }

    /// EGPO's critic loss `0.5 mse(Q(s, a_b), y) - beta mean(T (Q(s, a_b) - Q(s, a_s)))`
    /// and its gradient, in one pass over `[(s, a_b); (s, a_s)]`; returns
    /// `(mse, mean Q(s, a_b), mean(T (Q(s, a_b) - Q(s, a_s))))`.
    fn conservative_loss_and_grads(&mut self, batch: &Batch<T>, y: &[T], beta: T) -> [f64; 3] {
        let (od, ad, b) = (batch.obs_dim, batch.act_dim, batch.size);
        let mut obs = std::mem::take(&mut self.pair_obs);
        let mut act = std::mem::take(&mut self.pair_act);
        obs.clear();
        obs.extend_from_slice(&batch.obs);
        obs.extend_from_slice(&batch.obs);
        act.clear();
        act.extend_from_slice(&batch.action);
        act.extend_from_slice(&batch.student_action);
        let q = self.q(&obs, &act, od, ad, 2 * b).to_vec();
        self.pair_obs = obs;
        self.pair_act = act;
        let n = T::of(b as f64);
        let (q_b, q_s) = q.split_at(b);
        self.d_q.clear();
        self.d_q.extend(
            q_b.iter()
                .zip(y)
                .zip(&batch.takeover)
                .map(|((q, y), t)| (*q - *y) / n - beta * *t / n),
        );
        self.d_q
            .extend(batch.takeover.iter().map(|t| beta * *t / n));
        let d_q = std::mem::take(&mut self.d_q);
        self.net
            .backward(&mut self.cache, &d_q, Some(&mut self.grads), None);
        self.d_q = d_q;
        let mean = |v: &mut dyn Iterator<Item = f64>| v.sum::<f64>() / b as f64;
        let mean_q = mean(&mut q_b.iter().map(|v| v.to_f64_lossy()));
        let gap = mean(
            &mut q_b
                .iter()
                .zip(q_s)
                .zip(&batch.takeover)
                .map(|((qb, qs), t)| (*t * (*qb - *qs)).to_f64_lossy()),
        );
        [mse(q_b, y), mean_q, gap]
    }

    /// `dQ/da` for rows where `select` is set, scaled by `scale` (zero elsewhere).
    fn action_grad(&mut self, select: &[bool], scale: T, obs_dim: usize, act_dim: usize) {
        self.d_q.clear();
        self.d_q
            .extend(select.iter().map(|s| if *s { scale } else { T::zero() }));
        self.d_action.resize(select.len() * act_dim, T::zero());
        let d_q = std::mem::take(&mut self.d_q);
        self.net.backward(
            &mut self.cache,
            &d_q,
            None,
            Some((&mut self.d_action, obs_dim..obs_dim + act_dim)),
        );
        self.d_q = d_q;
    }
}

/// The SAC student: actor, twin critics with targets, temperature, and their optimisers.
#[derive(Clone, Debug)]
pub struct Sac<T> {
    /// Hyper-parameters.
    pub config: SacConfig,
    /// The policy being trained.
    pub actor: SquashedGaussian<T>,
    /// The actor's optimiser.
    pub actor_opt: Adam<T>,
    /// Twin critics.
    pub critics: [Critic<T>; 2],
    /// log of the entropy temperature alpha.
    pub log_alpha: T,
    /// The optimiser of `log_alpha`.
    pub alpha_opt: Adam<T>,
    /// Gradient updates done so far.
    pub updates: u64,
    /// Noise source of the reparameterised samples.
    pub rng: ChaCha8Rng,
    /// EGPO's cost critics and multiplier, when [`SacConfig::egpo`] is set.
    pub egpo: Option<EgpoTerms<T>>,
    obs_dim: usize,
    act_dim: usize,
    actor_grads: Vec<T>,
    pi: PolicyCache<T>,
    next: PolicyCache<T>,
    y: Vec<T>,
    noise_pi: Vec<T>,
    noise_next: Vec<T>,
}

/// EGPO's part of the student: twin cost critics on the intervention cost
/// (`yc = c + gamma (1 - d) min Qc_target(s', a')`, no entropy term, as EGPO's
/// code) and the PID-controlled multiplier of their value in the actor loss.
#[derive(Clone, Debug)]
pub struct EgpoTerms<T> {
    /// The settings.
    pub config: EgpoConfig,
    /// Twin cost critics with their targets.
    pub cost_critics: [Critic<T>; 2],
    /// The multiplier and its controller state.
    pub pid: PidLagrangian,
    y: Vec<T>,
}

impl<T: Real> EgpoTerms<T> {
    fn new(config: EgpoConfig, shape: &MlpShape, sac: &SacConfig, rng: &mut ChaCha8Rng) -> Self {
        Self {
            config,
            cost_critics: [(); 2]
                .map(|_| Critic::new(Mlp::new(shape.clone(), rng), sac.adam(sac.critic_lr))),
            pid: PidLagrangian::default(),
            y: Vec::new(),
        }
    }
}

/// Values the critic half of an update computed, kept for tests and stats.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CriticStep {
    /// The target `y'` per sample.
    pub y: Vec<f64>,
    /// `0.5 (mse1 + mse2)`.
    pub loss: f64,
    /// Mean of both critics' Q(s, a).
    pub mean_q: f64,
    /// EGPO: mean of both critics' `mean(T (Q(s, a_b) - Q(s, a_s)))` (0 without EGPO).
    pub conservative_gap: f64,
}

impl<T: Real> Sac<T> {
    /// A fresh student for `obs_dim -> act_dim`; `seed` fixes the init and the noise.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] when the config is out of range.
    pub fn new(obs_dim: usize, act_dim: usize, config: SacConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actor =
            SquashedGaussian::new(obs_dim, act_dim, &config.hidden, config.policy, &mut rng)?;
        let critic_shape = MlpShape::new(obs_dim + act_dim, &config.hidden, 1)?;
        let critics = [(); 2].map(|_| {
            Critic::new(
                Mlp::new(critic_shape.clone(), &mut rng),
                config.adam(config.critic_lr),
            )
        });
        let egpo = config
            .egpo
            .clone()
            .map(|e| EgpoTerms::new(e, &critic_shape, &config, &mut rng));
        let mut sac = Self::from_parts(
            actor,
            critics,
            T::of(config.initial_alpha.ln()),
            config,
            rng,
        );
        sac.egpo = egpo;
        Ok(sac)
    }

    /// Assembles a student from given nets (checkpoint restore, reference tests),
    /// without EGPO's terms. The targets start as copies of the critics.
    pub fn from_parts(
        actor: SquashedGaussian<T>,
        critics: [Critic<T>; 2],
        log_alpha: T,
        config: SacConfig,
        rng: ChaCha8Rng,
    ) -> Self {
        let obs_dim = actor.obs_dim();
        let act_dim = actor.act_dim();
        let n = actor.net.params().len();
        Self {
            actor_opt: Adam::new(config.adam(config.actor_lr), n),
            alpha_opt: Adam::new(config.adam(config.alpha_lr), 1),
            actor_grads: vec![T::zero(); n],
            actor,
            critics,
            log_alpha,
            updates: 0,
            rng,
            egpo: None,
            obs_dim,
            act_dim,
            pi: PolicyCache::default(),
            next: PolicyCache::default(),
            y: Vec::new(),
            noise_pi: Vec::new(),
            noise_next: Vec::new(),
            config,
        }
    }

    /// A critic over the given online and target nets, with fresh Adam state.
    pub fn critic(net: Mlp<T>, target: Mlp<T>, config: &SacConfig) -> Critic<T> {
        let mut c = Critic::new(net, config.adam(config.critic_lr));
        c.target = target;
        c
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Current temperature `exp(log_alpha)`.
    pub fn alpha(&self) -> T {
        self.log_alpha.exp()
    }

    /// Target entropy (default `-act_dim`).
    pub fn target_entropy(&self) -> f64 {
        self.config.target_entropy.unwrap_or(-(self.act_dim as f64))
    }

    /// One gradient step on `batch`, drawing the reparameterisation noise from `self.rng`.
    ///
    /// # Errors
    /// [`Error::Shape`] when the batch does not match the nets' dimensions.
    pub fn update(&mut self, batch: &Batch<T>) -> Result<SacStats> {
        let n = batch.size * self.act_dim;
        let mut noise_pi = std::mem::take(&mut self.noise_pi);
        let mut noise_next = std::mem::take(&mut self.noise_next);
        fill_standard_normal(&mut self.rng, &mut noise_pi, n);
        fill_standard_normal(&mut self.rng, &mut noise_next, n);
        let stats = self.update_with_noise(batch, &noise_pi, &noise_next);
        self.noise_pi = noise_pi;
        self.noise_next = noise_next;
        stats
    }

    /// One gradient step with given noise for the actor's sample at `s` and at `s'`
    /// (SB3's order; reproducible against the reference file).
    ///
    /// # Errors
    /// [`Error::Shape`] when the batch or noise does not match the nets' dimensions.
    pub fn update_with_noise(
        &mut self,
        batch: &Batch<T>,
        noise_pi: &[T],
        noise_next: &[T],
    ) -> Result<SacStats> {
        self.check_batch(batch, noise_pi, noise_next)?;
        Ok(crate::parallel::on_math_threads(|| {
            self.step(batch, noise_pi, noise_next)
        }))
    }

    /// The update of [`Sac::update_with_noise`] on checked inputs.
    fn step(&mut self, batch: &Batch<T>, noise_pi: &[T], noise_next: &[T]) -> SacStats {
        // 1. Sample a ~ pi(.|s) and a' ~ pi(.|s') on two threads.
        let (actor, pi, next) = (&self.actor, &mut self.pi, &mut self.next);
        crate::parallel::join(
            || actor.sample_with_noise(&batch.obs, batch.size, noise_pi, pi),
            || actor.sample_with_noise(&batch.next_obs, batch.size, noise_next, next),
        );
        // 2. Temperature: alpha for this update is the pre-step value.
        let alpha = self.alpha();
        let target_entropy = T::of(self.target_entropy());
        let (alpha_loss_value, d_log_alpha) =
            alpha_loss(self.log_alpha, self.pi.log_prob(), target_entropy);
        if self.config.auto_alpha {
            let mut p = [self.log_alpha];
            self.alpha_opt.step(&mut p, &[d_log_alpha]);
            self.log_alpha = p[0];
        }
        // 3-4. Target and critic step (EGPO: and the cost critics').
        let critic = self.critic_loss_and_grads(batch, alpha);
        let [c1, c2] = &mut self.critics;
        crate::parallel::join(
            || c1.opt.step(c1.net.params_mut(), &c1.grads),
            || c2.opt.step(c2.net.params_mut(), &c2.grads),
        );
        let cost_critic_loss = self.cost_critic_step(batch);
        // 5. Actor against the updated critics.
        let actor_loss_value = self.actor_loss_and_grads(batch, alpha);
        let (actor, opt, grads) = (&mut self.actor, &mut self.actor_opt, &self.actor_grads);
        let [c1, c2] = &mut self.critics;
        let tau = self.config.tau;
        crate::parallel::join(
            || opt.step(actor.net.params_mut(), grads),
            || {
                // 6. Polyak averaging of both targets toward the updated critics.
                polyak_update(c1.target.params_mut(), c1.net.params(), tau);
                polyak_update(c2.target.params_mut(), c2.net.params(), tau);
            },
        );
        if let Some(e) = &mut self.egpo {
            for c in &mut e.cost_critics {
                polyak_update(c.target.params_mut(), c.net.params(), tau);
            }
        }
        self.updates += 1;
        let entropy = -self
            .pi
            .log_prob()
            .iter()
            .map(|v| v.to_f64_lossy())
            .sum::<f64>()
            / batch.size as f64;
        SacStats {
            critic_loss: critic.loss,
            actor_loss: actor_loss_value,
            alpha_loss: alpha_loss_value,
            alpha: alpha.to_f64_lossy(),
            entropy,
            mean_q: critic.mean_q,
            conservative_gap: critic.conservative_gap,
            cost_critic_loss,
            lambda: self.egpo.as_ref().map_or(0.0, |e| e.pid.lambda),
        }
    }

    fn check_batch(&self, batch: &Batch<T>, noise_pi: &[T], noise_next: &[T]) -> Result<()> {
        batch.validate()?;
        if batch.obs_dim != self.obs_dim || batch.act_dim != self.act_dim {
            return Err(Error::Shape(format!(
                "batch is obs {} / act {}, the student is obs {} / act {}",
                batch.obs_dim, batch.act_dim, self.obs_dim, self.act_dim
            )));
        }
        let n = batch.size * self.act_dim;
        if noise_pi.len() != n || noise_next.len() != n {
            return Err(Error::Shape(format!("noise must have {n} values")));
        }
        Ok(())
    }

    /// The critic target `y'` from the sample at `s'` already in the next-state
    /// cache, and both critics' loss gradients (no optimiser step).
    fn critic_loss_and_grads(&mut self, batch: &Batch<T>, alpha: T) -> CriticStep {
        let dims = (self.obs_dim, self.act_dim);
        let b = batch.size;
        let min_next = min_target_q(&mut self.critics, batch, self.next.action(), dims);
        let (gamma, lambda) = (
            T::of(self.config.gamma),
            T::of(self.config.intervention_penalty),
        );
        self.y.clear();
        for (i, &min_q) in min_next.iter().enumerate().take(b) {
            self.y.push(soft_q_target(
                batch.reward[i],
                batch.takeover_next[i],
                batch.terminated[i],
                min_q,
                self.next.log_prob()[i],
                alpha,
                gamma,
                lambda,
            ));
        }
        let y = &self.y;
        let [c1, c2] = &mut self.critics;
        let [[mse1, mq1, gap1], [mse2, mq2, gap2]] =
            match self.egpo.as_ref().map(|e| T::of(e.config.cql_beta)) {
                Some(beta) => crate::parallel::join(
                    || c1.conservative_loss_and_grads(batch, y, beta),
                    || c2.conservative_loss_and_grads(batch, y, beta),
                )
                .into(),
                None => {
                    let ((mse1, mq1), (mse2, mq2)) = crate::parallel::join(
                        || c1.loss_and_grads(batch, y),
                        || c2.loss_and_grads(batch, y),
                    );
                    [[mse1, mq1, 0.0], [mse2, mq2, 0.0]]
                }
            };
        CriticStep {
            y: y.iter().map(|v| v.to_f64_lossy()).collect(),
            loss: 0.5 * (mse1 + mse2),
            mean_q: 0.5 * (mq1 + mq2),
            conservative_gap: 0.5 * (gap1 + gap2),
        }
    }

    /// EGPO: one step of both cost critics toward
    /// `yc = takeover_start + gamma (1 - d) min Qc_target(s', a')`, with the
    /// sample at `s'` in the next-state cache; returns their loss (0 without EGPO).
    fn cost_critic_step(&mut self, batch: &Batch<T>) -> f64 {
        let Some(e) = &mut self.egpo else {
            return 0.0;
        };
        let dims = (self.obs_dim, self.act_dim);
        let min_next = min_target_q(&mut e.cost_critics, batch, self.next.action(), dims);
        let gamma = T::of(self.config.gamma);
        e.y.clear();
        e.y.extend(
            min_next.iter().enumerate().map(|(i, &q)| {
                batch.takeover_start[i] + (T::one() - batch.terminated[i]) * gamma * q
            }),
        );
        let [c1, c2] = &mut e.cost_critics;
        let y = &e.y;
        let ((mse1, _), (mse2, _)) = crate::parallel::join(
            || c1.loss_and_grads(batch, y),
            || c2.loss_and_grads(batch, y),
        );
        crate::parallel::join(
            || c1.opt.step(c1.net.params_mut(), &c1.grads),
            || c2.opt.step(c2.net.params_mut(), &c2.grads),
        );
        0.5 * (mse1 + mse2)
    }

    /// Actor loss for the sample at `s` in the policy cache, with the current
    /// critics, and its gradient into the actor's gradient buffer (no step).
    fn actor_loss_and_grads(&mut self, batch: &Batch<T>, alpha: T) -> f64 {
        let (od, ad, b) = (self.obs_dim, self.act_dim, batch.size);
        let a_pi = self.pi.action();
        // EGPO: (alpha log pi - min Q + lambda min Qc) / (1 + lambda); SAC: lambda = 0.
        let (lambda, norm) = match &self.egpo {
            Some(e) if e.config.normalize_actor => (e.pid.lambda, 1.0 / (1.0 + e.pid.lambda)),
            Some(e) => (e.pid.lambda, 1.0),
            None => (0.0, 1.0),
        };
        let (min_q, mut d_action) = min_critic_action_grad(
            &mut self.critics,
            (&batch.obs, a_pi, b),
            -T::of(norm) / T::of(b as f64),
            (od, ad),
        );
        let mut loss = actor_loss(self.pi.log_prob(), &min_q, alpha) * norm;
        if let Some(e) = &mut self.egpo {
            let (min_qc, d_cost) = min_critic_action_grad(
                &mut e.cost_critics,
                (&batch.obs, a_pi, b),
                T::of(lambda * norm) / T::of(b as f64),
                (od, ad),
            );
            let mean_qc = min_qc.iter().map(|v| v.to_f64_lossy()).sum::<f64>() / b as f64;
            loss += lambda * norm * mean_qc;
            for (d, c) in d_action.iter_mut().zip(&d_cost) {
                *d = *d + *c;
            }
        }
        let d_log_prob = vec![alpha * T::of(norm) / T::of(b as f64); b];
        self.actor
            .backward(&mut self.pi, &d_action, &d_log_prob, &mut self.actor_grads);
        loss
    }

    /// EGPO: records a finished training episode's takeover count and moves the
    /// multiplier; `None` without EGPO.
    pub fn observe_episode_takeovers(&mut self, takeovers: f64) -> Option<f64> {
        let e = self.egpo.as_mut()?;
        Some(e.pid.observe_episode(&e.config, takeovers))
    }

    /// Gradient of the last actor loss in the actor's parameters.
    pub fn actor_grads(&self) -> &[T] {
        &self.actor_grads
    }

    /// Building block for reference tests: target, critic loss and gradients for
    /// `batch` with the given noise at `s'`, at the current weights, no step.
    ///
    /// # Errors
    /// [`Error::Shape`] on mismatched dimensions.
    pub fn critic_loss_at(&mut self, batch: &Batch<T>, noise_next: &[T]) -> Result<CriticStep> {
        self.check_batch(batch, noise_next, noise_next)?;
        let _flush = crate::parallel::FlushDenormals::new();
        self.actor
            .sample_with_noise(&batch.next_obs, batch.size, noise_next, &mut self.next);
        Ok(self.critic_loss_and_grads(batch, self.alpha()))
    }

    /// Building block for reference tests: actor loss and gradient for `batch`
    /// with the given noise at `s`, at the current weights, no step.
    ///
    /// # Errors
    /// [`Error::Shape`] on mismatched dimensions.
    pub fn actor_loss_at(&mut self, batch: &Batch<T>, noise_pi: &[T]) -> Result<f64> {
        self.check_batch(batch, noise_pi, noise_pi)?;
        let _flush = crate::parallel::FlushDenormals::new();
        self.actor
            .sample_with_noise(&batch.obs, batch.size, noise_pi, &mut self.pi);
        Ok(self.actor_loss_and_grads(batch, self.alpha()))
    }
}

/// `min(Q1, Q2)` of the twins at `(obs, act)` for `b` rows (torch.min picks the
/// first critic on ties) and `scale * d min(Q1, Q2) / da` per row.
fn min_critic_action_grad<T: Real>(
    [c1, c2]: &mut [Critic<T>; 2],
    (obs, act, b): (&[T], &[T], usize),
    scale: T,
    (od, ad): (usize, usize),
) -> (Vec<T>, Vec<T>) {
    crate::parallel::join(
        || {
            c1.q(obs, act, od, ad, b);
        },
        || {
            c2.q(obs, act, od, ad, b);
        },
    );
    let (q1, q2) = (c1.cache.output(), c2.cache.output());
    let pick1: Vec<bool> = q1.iter().zip(q2).map(|(a, b)| a <= b).collect();
    let pick2: Vec<bool> = pick1.iter().map(|p| !p).collect();
    let min_q: Vec<T> = q1.iter().zip(q2).map(|(a, b)| a.min(*b)).collect();
    crate::parallel::join(
        || c1.action_grad(&pick1, scale, od, ad),
        || c2.action_grad(&pick2, scale, od, ad),
    );
    let d_action = c1
        .d_action
        .iter()
        .zip(&c2.d_action)
        .map(|(x, y)| *x + *y)
        .collect();
    (min_q, d_action)
}

/// `min(Qtarget_1, Qtarget_2)` at `(s', next_action)` for the batch's rows.
fn min_target_q<T: Real>(
    [c1, c2]: &mut [Critic<T>; 2],
    batch: &Batch<T>,
    next_action: &[T],
    (od, ad): (usize, usize),
) -> Vec<T> {
    let b = batch.size;
    crate::parallel::join(
        || {
            c1.target_q(&batch.next_obs, next_action, od, ad, b);
        },
        || {
            c2.target_q(&batch.next_obs, next_action, od, ad, b);
        },
    );
    let (q1, q2) = (c1.target_cache.output(), c2.target_cache.output());
    q1.iter().zip(q2).map(|(a, b)| a.min(*b)).collect()
}

/// Fills `buf` with `n` standard-normal draws.
pub(crate) fn fill_standard_normal<T: Real>(rng: &mut impl rand::Rng, buf: &mut Vec<T>, n: usize) {
    buf.clear();
    buf.extend((0..n).map(|_| T::of(rng.sample::<f64, _>(rand_distr::StandardNormal))));
}

impl<T: Real> Sac<T> {
    /// Stores actor, critics, targets, optimiser states, log alpha, counters and
    /// the noise RNG under `prefix` (e.g. `student`).
    pub fn save_into(&self, ck: &mut crate::checkpoint::Checkpoint, prefix: &str) {
        ck.put_mlp(&format!("{prefix}.actor"), &self.actor.net);
        ck.put_adam(&format!("{prefix}.actor_opt"), &self.actor_opt);
        for (i, c) in self.critics.iter().enumerate() {
            ck.put_mlp(&format!("{prefix}.critic{i}"), &c.net);
            ck.put_mlp(&format!("{prefix}.critic{i}_target"), &c.target);
            ck.put_adam(&format!("{prefix}.critic{i}_opt"), &c.opt);
        }
        ck.put(format!("{prefix}.log_alpha"), &[1], &[self.log_alpha]);
        ck.put_adam(&format!("{prefix}.alpha_opt"), &self.alpha_opt);
        if let Some(e) = &self.egpo {
            for (i, c) in e.cost_critics.iter().enumerate() {
                ck.put_mlp(&format!("{prefix}.cost_critic{i}"), &c.net);
                ck.put_mlp(&format!("{prefix}.cost_critic{i}_target"), &c.target);
                ck.put_adam(&format!("{prefix}.cost_critic{i}_opt"), &c.opt);
            }
            if let Ok(pid) = serde_json::to_string(&e.pid) {
                ck.set_meta(format!("{prefix}.pid"), pid);
            }
        }
        ck.set_meta(format!("{prefix}.updates"), self.updates);
        ck.set_meta(format!("{prefix}.obs_dim"), self.obs_dim);
        ck.set_meta(format!("{prefix}.act_dim"), self.act_dim);
        ck.put_rng(&format!("{prefix}.rng"), &self.rng);
    }

    /// Restores everything [`Sac::save_into`] stored; the nets must have the same shapes.
    ///
    /// # Errors
    /// [`Error::Format`] when an entry is missing or shaped for another student.
    pub fn restore_from(&mut self, ck: &crate::checkpoint::Checkpoint, prefix: &str) -> Result<()> {
        let (od, ad): (usize, usize) = (
            ck.meta(&format!("{prefix}.obs_dim"))?,
            ck.meta(&format!("{prefix}.act_dim"))?,
        );
        if (od, ad) != (self.obs_dim, self.act_dim) {
            return Err(Error::Format(format!(
                "checkpoint student is obs {od} / act {ad}, this one obs {} / act {}",
                self.obs_dim, self.act_dim
            )));
        }
        ck.get_mlp_into(&format!("{prefix}.actor"), &mut self.actor.net)?;
        ck.get_adam_into(&format!("{prefix}.actor_opt"), &mut self.actor_opt)?;
        for (i, c) in self.critics.iter_mut().enumerate() {
            ck.get_mlp_into(&format!("{prefix}.critic{i}"), &mut c.net)?;
            ck.get_mlp_into(&format!("{prefix}.critic{i}_target"), &mut c.target)?;
            ck.get_adam_into(&format!("{prefix}.critic{i}_opt"), &mut c.opt)?;
        }
        let mut la = [T::zero()];
        ck.get_into(&format!("{prefix}.log_alpha"), &mut la)?;
        self.log_alpha = la[0];
        ck.get_adam_into(&format!("{prefix}.alpha_opt"), &mut self.alpha_opt)?;
        if let Some(e) = &mut self.egpo {
            for (i, c) in e.cost_critics.iter_mut().enumerate() {
                ck.get_mlp_into(&format!("{prefix}.cost_critic{i}"), &mut c.net)?;
                ck.get_mlp_into(&format!("{prefix}.cost_critic{i}_target"), &mut c.target)?;
                ck.get_adam_into(&format!("{prefix}.cost_critic{i}_opt"), &mut c.opt)?;
            }
            let pid: String = ck.meta(&format!("{prefix}.pid"))?;
            e.pid = serde_json::from_str(&pid)
                .map_err(|err| Error::Format(format!("{prefix}.pid: {err}")))?;
        }
        self.updates = ck.meta(&format!("{prefix}.updates"))?;
        self.rng = ck.get_rng(&format!("{prefix}.rng"))?;
        Ok(())
    }

    /// Writes only the policy, as `policy.{l}.weight|bias` (the last layer's rows are
    /// `[mean; log_std]`): what a deployment or a Python script needs.
    ///
    /// # Errors
    /// [`Error::Io`] / [`Error::Format`] when the file cannot be written.
    pub fn save_policy(&self, path: &std::path::Path) -> Result<()> {
        self.policy_checkpoint().save(path)
    }

    /// The policy alone as a checkpoint (what [`Sac::save_policy`] writes).
    pub fn policy_checkpoint(&self) -> crate::checkpoint::Checkpoint {
        self.actor.checkpoint()
    }
}
