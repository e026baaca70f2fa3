//! The teacher's Q-ensemble: N critics with their own init, Adam and target net,
//! all regressing to one shared target (Xue et al., ICLR 2023, Eq. 8).
//!
//! `y = r + gamma (1 - d) mean_j Qtarget_j(s', a')`, with `a'` the teacher's
//! action at `s'` plus clipped Gaussian noise, or the recorded next action when
//! the teacher cannot be queried (a human). Members are trained and evaluated in
//! parallel; one [`QEnsemble::evaluate`] call answers a whole batch of (s, a)
//! pairs with per-member values, their mean and variance.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::adam::{Adam, AdamConfig};
use crate::batch::{Batch, concat_rows};
use crate::error::{Error, Result};
use crate::mlp::{Mlp, MlpCache, MlpShape};
use crate::real::Real;
use crate::sac::polyak_update;

/// Hyper-parameters of the teacher Q-ensemble.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct EnsembleConfig {
    /// Number of members N. Default 10 (the paper's table).
    pub members: usize,
    /// Hidden widths of each member. Default [256, 256].
    pub hidden: Vec<usize>,
    /// Discount gamma. Default 0.99.
    pub gamma: f64,
    /// Polyak rate of the member targets. Default 0.005.
    pub tau: f64,
    /// Adam settings of each member (lr default 1e-4).
    pub adam: AdamConfig,
    /// Std of the Gaussian noise added to the teacher's action at `s'`. Default 0.5
    /// (the paper's table; the authors' public command uses 0.3).
    pub target_noise_std: f64,
    /// Minibatch size of an ensemble update. Default 256.
    pub batch_size: usize,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        Self {
            members: 10,
            hidden: vec![256, 256],
            gamma: 0.99,
            tau: 0.005,
            adam: AdamConfig::default(),
            target_noise_std: 0.5,
            batch_size: 256,
        }
    }
}

/// A teacher queried in batches: writes `[batch, act_dim]` actions for
/// `[batch, obs_dim]` observations.
pub type TeacherFn<'a, T> = dyn FnMut(&[T], usize, &mut [T]) + 'a;

/// Where the next action `a'` of the ensemble target comes from.
pub enum NextAction<'a, T> {
    /// Ask the teacher at `s'`; the ensemble adds its noise and clips to [-1, 1].
    Teacher(&'a mut TeacherFn<'a, T>),
    /// A programmatic teacher's actions recorded at `s'` (`[batch, act_dim]`):
    /// the same noise and clipping as [`NextAction::Teacher`], so the target
    /// follows Eq. 8 whether the teacher is queried here or ran elsewhere.
    RecordedTeacher(&'a [T]),
    /// Use these recorded actions as they are (`[batch, act_dim]`): a human
    /// teacher's, whose own variability is the noise.
    Recorded(&'a [T]),
}

/// Per-member values for a batch of (s, a) pairs and their statistics across members.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EnsembleValues {
    /// Number of members.
    pub members: usize,
    /// Number of (s, a) pairs.
    pub batch: usize,
    /// `Q_i(s_b, a_b)` at `[i * batch + b]`.
    pub per_member: Vec<f64>,
    /// `mean_i Q_i(s_b, a_b)`, `[batch]`.
    pub mean: Vec<f64>,
    /// `var_i Q_i(s_b, a_b)` (population variance, ddof 0), `[batch]`.
    pub var: Vec<f64>,
}

impl EnsembleValues {
    /// Member `i`'s values, `[batch]`.
    pub fn member(&self, i: usize) -> &[f64] {
        &self.per_member[i * self.batch..(i + 1) * self.batch]
    }
}

/// What one ensemble update measured.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct EnsembleStats {
    /// Mean over members of `mse(Q_i(s, a), y)`.
    pub loss: f64,
    /// Mean over members and batch of `Q_i(s, a)` before the step.
    pub mean_q: f64,
}

/// One member: online net, target, optimiser and working buffers.
#[derive(Clone, Debug)]
pub struct Member<T> {
    /// The online critic.
    pub net: Mlp<T>,
    /// Its Polyak-averaged target.
    pub target: Mlp<T>,
    /// Its optimiser.
    pub opt: Adam<T>,
    cache: MlpCache<T>,
    grads: Vec<T>,
    d_q: Vec<T>,
}

/// The teacher Q-ensemble.
#[derive(Clone, Debug)]
pub struct QEnsemble<T> {
    /// Hyper-parameters.
    pub config: EnsembleConfig,
    /// The members.
    pub members: Vec<Member<T>>,
    /// Updates done so far.
    pub updates: u64,
    /// Noise source of the target actions.
    pub rng: ChaCha8Rng,
    obs_dim: usize,
    act_dim: usize,
    next_action: Vec<T>,
    y: Vec<T>,
}

impl<T: Real> Member<T> {
    fn q(
        &mut self,
        net_is_target: bool,
        obs: &[T],
        act: &[T],
        dims: (usize, usize),
        batch: usize,
    ) -> &[T] {
        let net = if net_is_target {
            &self.target
        } else {
            &self.net
        };
        let input = self.cache.input_mut(net.shape(), batch);
        concat_rows(input, obs, dims.0, act, dims.1, batch);
        net.forward_cached(&mut self.cache)
    }
}

impl<T: Real> QEnsemble<T> {
    /// A fresh ensemble for `obs_dim + act_dim` inputs; `seed` fixes every member's init.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] on zero members or a bad width.
    pub fn new(obs_dim: usize, act_dim: usize, config: EnsembleConfig, seed: u64) -> Result<Self> {
        if config.members == 0 {
            return Err(Error::InvalidConfig(
                "ensemble needs at least one member".into(),
            ));
        }
        if config.target_noise_std.is_nan()
            || config.target_noise_std < 0.0
            || !(0.0..=1.0).contains(&config.gamma)
        {
            return Err(Error::InvalidConfig(format!(
                "bad ensemble config {config:?}"
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let shape = MlpShape::new(obs_dim + act_dim, &config.hidden, 1)?;
        let members = (0..config.members)
            .map(|_| {
                let net = Mlp::new(shape.clone(), &mut rng);
                let n = net.params().len();
                Member {
                    target: net.clone(),
                    net,
                    opt: Adam::new(config.adam, n),
                    cache: MlpCache::default(),
                    grads: vec![T::zero(); n],
                    d_q: Vec::new(),
                }
            })
            .collect();
        Ok(Self {
            config,
            members,
            updates: 0,
            rng,
            obs_dim,
            act_dim,
            next_action: Vec::new(),
            y: Vec::new(),
        })
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Evaluates every member on `batch` pairs `(obs[b], act[b])` in one parallel pass.
    ///
    /// # Errors
    /// [`Error::Shape`] when `obs` or `act` is not `batch` rows of the right width.
    pub fn evaluate(
        &mut self,
        obs: &[T],
        act: &[T],
        batch: usize,
        out: &mut EnsembleValues,
    ) -> Result<()> {
        if obs.len() != batch * self.obs_dim || act.len() != batch * self.act_dim {
            return Err(Error::Shape(format!(
                "ensemble query of {batch} pairs needs {} obs and {} action values, got {} and {}",
                batch * self.obs_dim,
                batch * self.act_dim,
                obs.len(),
                act.len()
            )));
        }
        let dims = (self.obs_dim, self.act_dim);
        let _flush = crate::parallel::FlushDenormals::new();
        crate::parallel::map(&mut self.members, |m| {
            m.q(false, obs, act, dims, batch);
        });
        self.collect(batch, out);
        Ok(())
    }

    /// Member values, mean and variance for pairs `(obs[state_of_row[r]], act[r])`
    /// over `states` observations: the first layer's observation part is
    /// computed once per state, not once per pair (the rules ask about several
    /// actions in each state).
    ///
    /// # Errors
    /// [`Error::Shape`] when the slices do not fit `states`, the rows or the ensemble.
    pub fn evaluate_shared_obs(
        &mut self,
        obs: &[T],
        states: usize,
        act: &[T],
        state_of_row: &[usize],
        out: &mut EnsembleValues,
    ) -> Result<()> {
        let rows = state_of_row.len();
        if obs.len() != states * self.obs_dim
            || act.len() != rows * self.act_dim
            || state_of_row.iter().any(|&s| s >= states)
        {
            return Err(Error::Shape(format!(
                "ensemble query of {rows} pairs over {states} states needs {} obs and {} action \
                 values and states below {states}, got {} and {}",
                states * self.obs_dim,
                rows * self.act_dim,
                obs.len(),
                act.len()
            )));
        }
        let _flush = crate::parallel::FlushDenormals::new();
        crate::parallel::map(&mut self.members, |m| {
            m.net
                .forward_shared_obs(obs, states, act, state_of_row, &mut m.cache);
        });
        self.collect(rows, out);
        Ok(())
    }

    /// Gathers the members' outputs of the last pass over `batch` rows into `out`.
    fn collect(&self, batch: usize, out: &mut EnsembleValues) {
        let n = self.members.len();
        out.members = n;
        out.batch = batch;
        out.per_member.clear();
        for m in &self.members {
            out.per_member
                .extend(m.cache.output().iter().map(|v| v.to_f64_lossy()));
        }
        out.mean.clear();
        out.var.clear();
        for b in 0..batch {
            let mean = (0..n).map(|i| out.per_member[i * batch + b]).sum::<f64>() / n as f64;
            let var = (0..n)
                .map(|i| (out.per_member[i * batch + b] - mean).powi(2))
                .sum::<f64>()
                / n as f64;
            out.mean.push(mean);
            out.var.push(var);
        }
    }

    /// The shared target `y = r + ((1 - d) gamma) mean_j Qtarget_j(s', a')` for `batch`,
    /// with `a'` from `next` (noised and clipped unless it is a human's recorded action).
    ///
    /// # Errors
    /// [`Error::Shape`] when the batch or recorded actions have the wrong size.
    pub fn target(&mut self, batch: &Batch<T>, next: NextAction<'_, T>) -> Result<&[T]> {
        batch.validate()?;
        if batch.obs_dim != self.obs_dim || batch.act_dim != self.act_dim {
            return Err(Error::Shape(format!(
                "batch is obs {} / act {}, the ensemble is obs {} / act {}",
                batch.obs_dim, batch.act_dim, self.obs_dim, self.act_dim
            )));
        }
        let n_act = batch.size * self.act_dim;
        self.next_action.resize(n_act, T::zero());
        let noisy = match next {
            NextAction::Teacher(teacher) => {
                teacher(&batch.next_obs, batch.size, &mut self.next_action);
                true
            }
            NextAction::RecordedTeacher(actions) | NextAction::Recorded(actions) => {
                if actions.len() != n_act {
                    return Err(Error::Shape(format!(
                        "recorded next actions: {} values, expected {n_act}",
                        actions.len()
                    )));
                }
                self.next_action.copy_from_slice(actions);
                matches!(next, NextAction::RecordedTeacher(_))
            }
        };
        if noisy {
            let std = self.config.target_noise_std;
            for a in &mut self.next_action {
                let noise: f64 = self.rng.sample(StandardNormal);
                *a = (*a + T::of(std * noise)).max(-T::one()).min(T::one());
            }
        }
        let dims = (self.obs_dim, self.act_dim);
        let (next_obs, next_action, size) = (&batch.next_obs, &self.next_action, batch.size);
        let _flush = crate::parallel::FlushDenormals::new();
        crate::parallel::map(&mut self.members, |m| {
            m.q(true, next_obs, next_action, dims, size);
        });
        let n = T::of(self.members.len() as f64);
        let gamma = T::of(self.config.gamma);
        self.y.clear();
        for b in 0..size {
            let mean_next = self.members.iter().map(|m| m.cache.output()[b]).sum::<T>() / n;
            self.y
                .push(batch.reward[b] + ((T::one() - batch.terminated[b]) * gamma) * mean_next);
        }
        Ok(&self.y)
    }

    /// One update of every member toward the shared target, then Polyak averaging.
    ///
    /// # Errors
    /// [`Error::Shape`] when the batch or recorded actions have the wrong size.
    pub fn update(&mut self, batch: &Batch<T>, next: NextAction<'_, T>) -> Result<EnsembleStats> {
        self.target(batch, next)?;
        let dims = (self.obs_dim, self.act_dim);
        let (y, tau) = (&self.y, self.config.tau);
        let _flush = crate::parallel::FlushDenormals::new();
        let per_member: Vec<(f64, f64)> = crate::parallel::map(&mut self.members, |m| {
            let q = m
                .q(false, &batch.obs, &batch.action, dims, batch.size)
                .to_vec();
            let scale = T::of(2.0 / batch.size as f64);
            m.d_q.clear();
            m.d_q
                .extend(q.iter().zip(y).map(|(q, y)| (*q - *y) * scale));
            let d_q = std::mem::take(&mut m.d_q);
            m.net.backward(&mut m.cache, &d_q, Some(&mut m.grads), None);
            m.d_q = d_q;
            m.opt.step(m.net.params_mut(), &m.grads);
            polyak_update(m.target.params_mut(), m.net.params(), tau);
            let mean_q = q.iter().map(|v| v.to_f64_lossy()).sum::<f64>() / q.len() as f64;
            (crate::sac::mse(&q, y), mean_q)
        });
        self.updates += 1;
        let n = per_member.len() as f64;
        Ok(EnsembleStats {
            loss: per_member.iter().map(|p| p.0).sum::<f64>() / n,
            mean_q: per_member.iter().map(|p| p.1).sum::<f64>() / n,
        })
    }
}

impl<T: Real> QEnsemble<T> {
    /// Stores every member, target and optimiser state, counters and the RNG under `prefix`.
    pub fn save_into(&self, ck: &mut crate::checkpoint::Checkpoint, prefix: &str) {
        for (i, m) in self.members.iter().enumerate() {
            ck.put_mlp(&format!("{prefix}.member{i}"), &m.net);
            ck.put_mlp(&format!("{prefix}.member{i}_target"), &m.target);
            ck.put_adam(&format!("{prefix}.member{i}_opt"), &m.opt);
        }
        ck.set_meta(format!("{prefix}.members"), self.members.len());
        ck.set_meta(format!("{prefix}.updates"), self.updates);
        ck.put_rng(&format!("{prefix}.rng"), &self.rng);
    }

    /// Restores what [`QEnsemble::save_into`] stored; shapes and member count must match.
    ///
    /// # Errors
    /// [`Error::Format`] when an entry is missing or shaped for another ensemble.
    pub fn restore_from(&mut self, ck: &crate::checkpoint::Checkpoint, prefix: &str) -> Result<()> {
        let n: usize = ck.meta(&format!("{prefix}.members"))?;
        if n != self.members.len() {
            return Err(Error::Format(format!(
                "checkpoint ensemble has {n} members, this one {}",
                self.members.len()
            )));
        }
        for (i, m) in self.members.iter_mut().enumerate() {
            ck.get_mlp_into(&format!("{prefix}.member{i}"), &mut m.net)?;
            ck.get_mlp_into(&format!("{prefix}.member{i}_target"), &mut m.target)?;
            ck.get_adam_into(&format!("{prefix}.member{i}_opt"), &mut m.opt)?;
        }
        self.updates = ck.meta(&format!("{prefix}.updates"))?;
        self.rng = ck.get_rng(&format!("{prefix}.rng"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_batch() -> Batch<f64> {
        Batch {
            size: 2,
            obs_dim: 1,
            act_dim: 1,
            obs: vec![0.5, -0.5],
            action: vec![0.2, -0.1],
            next_teacher_action: vec![0.0, 0.0],
            reward: vec![1.0, -2.0],
            cost: vec![0.0, 0.0],
            next_obs: vec![0.1, 0.3],
            terminated: vec![0.0, 1.0],
            takeover_next: vec![0.0, 0.0],
            student_action: vec![0.0, 0.0],
            takeover: vec![0.0, 0.0],
            takeover_start: vec![0.0, 0.0],
        }
    }

    #[test]
    fn target_is_reward_plus_discounted_member_mean() {
        let config = EnsembleConfig {
            members: 3,
            hidden: vec![4],
            target_noise_std: 0.0,
            ..EnsembleConfig::default()
        };
        let mut ens: QEnsemble<f64> = QEnsemble::new(1, 1, config, 5).unwrap();
        let batch = tiny_batch();
        let recorded = [0.7, -0.4];
        // Hand computation: evaluate each target net on (s', a') directly.
        let mut cache = MlpCache::default();
        let mean_next: f64 = ens
            .members
            .iter()
            .map(|m| m.target.forward(&[0.1, 0.7], 1, &mut cache)[0])
            .sum::<f64>()
            / 3.0;
        let y = ens
            .target(&batch, NextAction::Recorded(&recorded))
            .unwrap()
            .to_vec();
        assert!((y[0] - (1.0 + 0.99 * mean_next)).abs() < 1e-12);
        assert!((y[1] - -2.0).abs() < 1e-12, "terminal: y = r");
        // The teacher path with zero noise asks the callback and clips to [-1, 1].
        let mut asked = 0;
        let mut teacher = |_obs: &[f64], n: usize, out: &mut [f64]| {
            asked += n;
            out.copy_from_slice(&[0.7, -3.0]);
        };
        let y2 = ens
            .target(&batch, NextAction::Teacher(&mut teacher))
            .unwrap()
            .to_vec();
        assert_eq!(asked, 2);
        assert!((y2[0] - y[0]).abs() < 1e-12);
    }

    #[test]
    fn a_recorded_teacher_action_gets_the_same_target_noise_as_a_queried_one() {
        let config = EnsembleConfig {
            members: 2,
            hidden: vec![4],
            target_noise_std: 0.5,
            ..EnsembleConfig::default()
        };
        let batch = tiny_batch();
        let recorded = [0.2, -0.4];
        let ens = || QEnsemble::<f64>::new(1, 1, config.clone(), 5).unwrap();
        let (mut a, mut b, mut c) = (ens(), ens(), ens());
        let mut teacher = |_obs: &[f64], _n: usize, out: &mut [f64]| out.copy_from_slice(&recorded);
        let queried = a
            .target(&batch, NextAction::Teacher(&mut teacher))
            .unwrap()
            .to_vec();
        let recorded_teacher = b
            .target(&batch, NextAction::RecordedTeacher(&recorded))
            .unwrap()
            .to_vec();
        let human = c
            .target(&batch, NextAction::Recorded(&recorded))
            .unwrap()
            .to_vec();
        assert_eq!(queried, recorded_teacher, "same noise draws, same target");
        assert!(
            (human[0] - queried[0]).abs() > 1e-9,
            "a human's action is used as given: {human:?} vs {queried:?}"
        );
    }

    #[test]
    fn evaluate_reports_member_mean_and_variance() {
        let config = EnsembleConfig {
            members: 4,
            hidden: vec![3],
            ..EnsembleConfig::default()
        };
        let mut ens: QEnsemble<f64> = QEnsemble::new(2, 1, config, 1).unwrap();
        let obs = [0.1, 0.2, -0.3, 0.4];
        let act = [0.5, -0.5];
        let mut v = EnsembleValues::default();
        ens.evaluate(&obs, &act, 2, &mut v).unwrap();
        let mut cache = MlpCache::default();
        for b in 0..2 {
            let input = [obs[2 * b], obs[2 * b + 1], act[b]];
            let q: Vec<f64> = ens
                .members
                .iter()
                .map(|m| m.net.forward(&input, 1, &mut cache)[0])
                .collect();
            let mean = q.iter().sum::<f64>() / 4.0;
            let var = q.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 4.0;
            assert!((v.mean[b] - mean).abs() < 1e-12 && (v.var[b] - var).abs() < 1e-12);
            assert!((v.member(2)[b] - q[2]).abs() < 1e-12);
        }
        assert!(ens.evaluate(&obs, &act[..1], 2, &mut v).is_err());
    }

    #[test]
    fn shared_observation_pass_equals_the_plain_one() {
        let config = EnsembleConfig {
            members: 3,
            hidden: vec![5, 4],
            ..EnsembleConfig::default()
        };
        let mut ens: QEnsemble<f64> = QEnsemble::new(3, 2, config, 7).unwrap();
        let obs = [0.1, 0.2, -0.3, 0.4, -0.5, 0.6];
        let act = [0.5, -0.5, 0.9, 0.1, -0.2, 0.3, 0.0, 1.0];
        let state_of_row = [1, 0, 1, 0];
        let mut shared = EnsembleValues::default();
        ens.evaluate_shared_obs(&obs, 2, &act, &state_of_row, &mut shared)
            .unwrap();
        let repeated: Vec<f64> = state_of_row
            .iter()
            .flat_map(|&s| obs[3 * s..3 * s + 3].to_vec())
            .collect();
        let mut plain = EnsembleValues::default();
        ens.evaluate(&repeated, &act, 4, &mut plain).unwrap();
        for (a, b) in shared.per_member.iter().zip(&plain.per_member) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        assert_eq!((shared.members, shared.batch), (3, 4));
        assert!(
            ens.evaluate_shared_obs(&obs, 2, &act, &[0, 1, 2, 0], &mut shared)
                .is_err()
        );
    }

    #[test]
    fn members_learn_a_constant_target() {
        let config = EnsembleConfig {
            members: 2,
            hidden: vec![8],
            gamma: 0.0,
            adam: AdamConfig {
                lr: 1e-2,
                ..AdamConfig::default()
            },
            ..EnsembleConfig::default()
        };
        let mut ens: QEnsemble<f64> = QEnsemble::new(1, 1, config, 2).unwrap();
        let batch = tiny_batch();
        let first = ens
            .update(&batch, NextAction::Recorded(&[0.0, 0.0]))
            .unwrap()
            .loss;
        let mut last = first;
        for _ in 0..300 {
            last = ens
                .update(&batch, NextAction::Recorded(&[0.0, 0.0]))
                .unwrap()
                .loss;
        }
        assert!(last < 1e-3 * first.max(1.0), "loss {first} -> {last}");
    }
}
