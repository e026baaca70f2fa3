//! The batched environment trait every scene implements, so a worker drives a
//! rapier scene, Pendulum or a remote gymnasium env the same way.

use crate::error::Result;

/// A box `[low, high]` per dimension.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BoxSpace {
    /// Lower bounds.
    pub low: Vec<f32>,
    /// Upper bounds.
    pub high: Vec<f32>,
}

impl BoxSpace {
    /// The same bounds on every one of `dim` dimensions.
    pub fn uniform(dim: usize, low: f32, high: f32) -> Self {
        Self {
            low: vec![low; dim],
            high: vec![high; dim],
        }
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Maps policy actions in `[-1, 1]` onto this box, row by row (SB3's unscale).
    pub fn from_unit(&self, unit: &[f32], out: &mut [f32]) {
        let d = self.dim();
        for (i, (o, u)) in out.iter_mut().zip(unit).enumerate() {
            let (lo, hi) = (self.low[i % d], self.high[i % d]);
            *o = lo + (u.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
        }
    }
}

/// The result of stepping every env of a batch once; buffers are reused between steps.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StepBatch {
    /// The true next observation `s'` of each env, `[n, obs_dim]` (the final one when an episode ended).
    pub next_obs: Vec<f32>,
    /// The observation to act on next: `s'`, or the first observation of the new
    /// episode where one ended (envs reset themselves), `[n, obs_dim]`.
    pub obs: Vec<f32>,
    /// Rewards, `[n]`.
    pub reward: Vec<f32>,
    /// Safety costs, `[n]`.
    pub cost: Vec<f32>,
    /// The episode reached a terminal state, `[n]`.
    pub terminated: Vec<bool>,
    /// The episode was cut by the horizon, `[n]`.
    pub truncated: Vec<bool>,
}

impl StepBatch {
    /// Sizes every buffer for `n` envs of `obs_dim`.
    pub fn resize(&mut self, n: usize, obs_dim: usize) {
        self.next_obs.resize(n * obs_dim, 0.0);
        self.obs.resize(n * obs_dim, 0.0);
        self.reward.resize(n, 0.0);
        self.cost.resize(n, 0.0);
        self.terminated.resize(n, false);
        self.truncated.resize(n, false);
    }
}

/// N environments stepped together.
pub trait BatchedEnv: Send {
    /// Number of envs in the batch.
    fn num_envs(&self) -> usize;

    /// Observation space of one env.
    fn observation_space(&self) -> &BoxSpace;

    /// Action space of one env (in env units; policies act in `[-1, 1]`, see [`BoxSpace::from_unit`]).
    fn action_space(&self) -> &BoxSpace;

    /// Starts a new episode in every env; env `i`'s episodes are seeded from
    /// `(seed, i)` so runs are reproducible. Writes `[n, obs_dim]` observations.
    fn reset(&mut self, seed: u64, obs: &mut [f32]);

    /// Applies `[n, act_dim]` actions; envs whose episode ended reset themselves.
    ///
    /// # Errors
    /// [`crate::Error::BadAction`] on a wrong length or a non-finite action,
    /// [`crate::Error::NotReset`] before the first reset.
    fn step(&mut self, actions: &[f32], out: &mut StepBatch) -> Result<()>;
}

/// Checks an action batch's length and finiteness.
pub(crate) fn check_actions(actions: &[f32], n: usize, act_dim: usize) -> Result<()> {
    if actions.len() != n * act_dim {
        return Err(crate::Error::BadAction(format!(
            "{} values for {n} envs of {act_dim} actions",
            actions.len()
        )));
    }
    if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
        return Err(crate::Error::BadAction(format!(
            "action[{i}] is not finite"
        )));
    }
    Ok(())
}
