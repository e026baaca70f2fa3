//! A rule-based Pendulum teacher: energy pumping to swing up, a PD law to
//! balance. It reads only the observation `[cos, sin, theta_dot]`, so a
//! process without the environment (the arbiter) can host it.

/// Gains of the swing-up controller; lower `pump` and `balance` make a worse teacher.
///
/// Mean return over 20 seeded episodes: default -154, [`PendulumTeacher::mediocre`] -549
/// (zero torque: about -1200; SAC after 20k steps: about -140).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PendulumTeacher {
    /// Energy-pumping gain (torque per unit of energy error and speed). Default 0.5.
    pub pump: f32,
    /// Proportional gain of the balance law (torque per rad). Default 6.
    pub balance: f32,
    /// Derivative gain of the balance law (torque per rad/s). Default 1.5.
    pub damping: f32,
    /// Angle from upright under which it balances instead of pumping (rad). Default 0.6.
    pub capture: f32,
}

impl Default for PendulumTeacher {
    fn default() -> Self {
        Self {
            pump: 0.5,
            balance: 6.0,
            damping: 1.5,
            capture: 0.6,
        }
    }
}

/// The names of the built-in Pendulum teachers, best first.
pub const NAMES: [&str; 2] = ["pendulum-rule", "pendulum-mediocre"];

impl PendulumTeacher {
    /// The built-in teacher called `name` (one of [`NAMES`]).
    ///
    /// # Errors
    /// [`crate::Error::UnknownTeacher`] for any other name.
    pub fn named(name: &str) -> crate::Result<Self> {
        match name {
            "pendulum-rule" => Ok(Self::default()),
            "pendulum-mediocre" => Ok(Self::mediocre()),
            other => Err(crate::Error::UnknownTeacher(other.to_string())),
        }
    }

    /// A deliberately mediocre setting (slow swing-up, soft balance), like the paper's low teacher.
    pub fn mediocre() -> Self {
        Self {
            pump: 0.15,
            balance: 4.0,
            damping: 0.8,
            capture: 0.4,
        }
    }

    /// Actions in `[-1, 1]` (torque / 2) for `batch` observations `[cos, sin, theta_dot]`.
    pub fn act(&self, obs: &[f32], batch: usize, out: &mut [f32]) {
        for b in 0..batch {
            let (c, s, thdot) = (obs[3 * b], obs[3 * b + 1], obs[3 * b + 2]);
            let theta = s.atan2(c); // 0 is upright
            let torque = if theta.abs() < self.capture {
                -self.balance * theta - self.damping * thdot
            } else {
                // E = 0.5 thdot^2 + 15 cos(theta) (the dynamics' 3g/2l = 15); upright at rest is 15.
                let energy = 0.5 * thdot * thdot + 15.0 * c;
                let push = if thdot.abs() < 1e-3 {
                    1.0
                } else {
                    thdot.signum()
                };
                self.pump * (15.0 - energy) * push
            };
            out[b] = (torque / 2.0).clamp(-1.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{BatchedEnv, StepBatch};
    use crate::pendulum::Pendulum;

    fn episode_return(teacher: &PendulumTeacher, seed: u64) -> f64 {
        let mut env = Pendulum::new(1).unwrap();
        let mut obs = [0.0f32; 3];
        env.reset(seed, &mut obs);
        let mut out = StepBatch::default();
        let (mut unit, mut act, mut ret) = ([0.0f32], [0.0f32], 0.0);
        for _ in 0..200 {
            teacher.act(&obs, 1, &mut unit);
            env.action_space().from_unit(&unit, &mut act);
            env.step(&act, &mut out).unwrap();
            ret += f64::from(out.reward[0]);
            obs.copy_from_slice(&out.obs);
        }
        ret
    }

    #[test]
    fn swings_up_and_the_mediocre_setting_is_worse() {
        let good: f64 = (0..5)
            .map(|s| episode_return(&PendulumTeacher::default(), s))
            .sum::<f64>()
            / 5.0;
        let poor: f64 = (0..5)
            .map(|s| episode_return(&PendulumTeacher::mediocre(), s))
            .sum::<f64>()
            / 5.0;
        // A zero-torque policy scores about -1200 on average.
        assert!(good > -400.0, "default teacher {good}");
        assert!(poor < good, "mediocre {poor} vs default {good}");
    }
}
