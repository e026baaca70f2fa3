//! Pendulum with gymnasium's Pendulum-v1 dynamics, exactly (f64 state, f32 observations).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{BatchedEnv, BoxSpace, StepBatch, check_actions};
use crate::error::{Error, Result};

/// Gravity g (gymnasium's default `g=10.0`).
pub const GRAVITY: f64 = 10.0;
/// Pole mass m.
pub const MASS: f64 = 1.0;
/// Pole length l.
pub const LENGTH: f64 = 1.0;
/// Time step dt (s).
pub const DT: f64 = 0.05;
/// Angular speed limit (rad/s).
pub const MAX_SPEED: f64 = 8.0;
/// Torque limit.
pub const MAX_TORQUE: f64 = 2.0;
/// Steps before truncation (gymnasium's TimeLimit).
pub const HORIZON: u32 = 200;
/// Held-out evaluation seeds: episode `i` of an evaluation starts from seed `TEST_SEEDS.start + i`
/// (training episodes draw from seeds below it).
pub const TEST_SEEDS: std::ops::Range<u64> = 10_000..10_050;

/// `((x + pi) mod 2 pi) - pi` with Python's floored modulo.
pub fn angle_normalize(x: f64) -> f64 {
    (x + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
}

/// One step of Pendulum-v1 from `(theta, theta_dot)` with torque `u`: the new
/// state and the reward `-(norm(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2)`, in gymnasium's order
/// (the cost uses the old state; the new speed is clipped before it moves the angle).
pub fn pendulum_step(state: [f64; 2], u: f64) -> ([f64; 2], f64) {
    let [th, thdot] = state;
    let u = u.clamp(-MAX_TORQUE, MAX_TORQUE);
    let cost = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * (u * u);
    let new_thdot = thdot
        + (3.0 * GRAVITY / (2.0 * LENGTH) * th.sin() + 3.0 / (MASS * LENGTH * LENGTH) * u) * DT;
    let new_thdot = new_thdot.clamp(-MAX_SPEED, MAX_SPEED);
    let new_th = th + new_thdot * DT;
    ([new_th, new_thdot], -cost)
}

/// The observation `[cos theta, sin theta, theta_dot]` as float32, as gymnasium returns it.
pub fn pendulum_obs(state: [f64; 2]) -> [f32; 3] {
    [
        state[0].cos() as f32,
        state[0].sin() as f32,
        state[1] as f32,
    ]
}

/// N independent pendulums.
#[derive(Clone, Debug)]
pub struct Pendulum {
    states: Vec<[f64; 2]>,
    steps: Vec<u32>,
    rngs: Vec<ChaCha8Rng>,
    obs_space: BoxSpace,
    act_space: BoxSpace,
}

impl Pendulum {
    /// `n` pendulums, not yet reset.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] when `n` is zero.
    pub fn new(n: usize) -> Result<Self> {
        if n == 0 {
            return Err(Error::InvalidConfig(
                "pendulum batch needs at least one env".into(),
            ));
        }
        Ok(Self {
            states: Vec::new(),
            steps: vec![0; n],
            rngs: Vec::new(),
            obs_space: BoxSpace {
                low: vec![-1.0, -1.0, -MAX_SPEED as f32],
                high: vec![1.0, 1.0, MAX_SPEED as f32],
            },
            act_space: BoxSpace::uniform(1, -MAX_TORQUE as f32, MAX_TORQUE as f32),
        })
    }

    /// Overrides env `i`'s state (as the reference does with `env.unwrapped.state`).
    pub fn set_state(&mut self, i: usize, state: [f64; 2]) {
        self.states[i] = state;
    }

    /// Env `i`'s state `[theta, theta_dot]`.
    pub fn state(&self, i: usize) -> [f64; 2] {
        self.states[i]
    }

    fn reset_one(&mut self, i: usize) -> [f32; 3] {
        let rng = &mut self.rngs[i];
        let th = rng.random_range(-std::f64::consts::PI..=std::f64::consts::PI);
        let thdot = rng.random_range(-1.0..=1.0);
        self.states[i] = [th, thdot];
        self.steps[i] = 0;
        pendulum_obs(self.states[i])
    }
}

impl BatchedEnv for Pendulum {
    fn num_envs(&self) -> usize {
        self.steps.len()
    }

    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }

    fn action_space(&self) -> &BoxSpace {
        &self.act_space
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let n = self.num_envs();
        self.rngs = (0..n as u64)
            .map(|i| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                rng.set_stream(i);
                rng
            })
            .collect();
        self.states = vec![[0.0, 0.0]; n];
        for i in 0..n {
            let o = self.reset_one(i);
            obs[i * 3..(i + 1) * 3].copy_from_slice(&o);
        }
    }

    fn step(&mut self, actions: &[f32], out: &mut StepBatch) -> Result<()> {
        let n = self.num_envs();
        if self.states.len() != n {
            return Err(Error::NotReset);
        }
        check_actions(actions, n, 1)?;
        out.resize(n, 3);
        for (i, &u) in actions.iter().enumerate() {
            let (state, reward) = pendulum_step(self.states[i], f64::from(u));
            self.states[i] = state;
            self.steps[i] += 1;
            let o = pendulum_obs(state);
            out.next_obs[i * 3..(i + 1) * 3].copy_from_slice(&o);
            out.reward[i] = reward as f32;
            out.cost[i] = 0.0;
            out.terminated[i] = false;
            out.truncated[i] = self.steps[i] >= HORIZON;
            let next = if out.truncated[i] {
                self.reset_one(i)
            } else {
                o
            };
            out.obs[i * 3..(i + 1) * 3].copy_from_slice(&next);
        }
        Ok(())
    }
}
