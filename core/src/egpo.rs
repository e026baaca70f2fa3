//! Expert Guided Policy Optimization (Peng et al., CoRL 2021, "Safe Driving via
//! Expert Guided Policy Optimization"), the action-based baseline of the TS2C paper:
//! its student is SAC with two additions, both here as settings and state.
//!
//! - A conservative (CQL-style) term on the steps the teacher took over:
//!   each reward critic minimises `0.5 mse(Q(s, a_b), y) - beta mean(T(s) (Q(s, a_b) - Q(s, a_s)))`,
//!   raising the teacher's executed action over the student's rejected proposal.
//! - A cost critic pair on the intervention cost (1 where a takeover begins) and a
//!   Lagrangian multiplier `lambda` set by a PID controller (Stooke et al., ICML 2020)
//!   on the mean takeover count of recent training episodes against `cost_limit`;
//!   the actor minimises `(alpha log pi - Q(s, a) + lambda Qc(s, a)) / (1 + lambda)`.
//!
//! The values are the TS2C paper's appendix table for EGPO (beta 3.0, PID 5 /
//! 0.01 / 0.1, limit 20) and EGPO's released training script (5 recent episodes,
//! normalised actor loss, lambda starting at 1e-8).

use std::collections::VecDeque;

use crate::error::{Error, Result};

/// EGPO's settings, with the TS2C paper's values.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct EgpoConfig {
    /// Temperature beta of the conservative term. Default 3.0.
    pub cql_beta: f64,
    /// Takeovers per episode the PID controller holds the mean to. Default 20.
    pub cost_limit: f64,
    /// Proportional gain. Default 5.
    pub kp: f64,
    /// Integral gain. Default 0.01.
    pub ki: f64,
    /// Derivative gain. Default 0.1.
    pub kd: f64,
    /// Finished training episodes whose takeover counts are averaged. Default 5.
    pub recent_episodes: usize,
    /// Divide the actor loss by `1 + lambda`, so a large multiplier does not
    /// swamp the learning rate. Default true.
    pub normalize_actor: bool,
}

impl Default for EgpoConfig {
    fn default() -> Self {
        Self {
            cql_beta: 3.0,
            cost_limit: 20.0,
            kp: 5.0,
            ki: 0.01,
            kd: 0.1,
            recent_episodes: 5,
            normalize_actor: true,
        }
    }
}

impl EgpoConfig {
    /// Checks ranges.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the offending field.
    pub fn validate(&self) -> Result<()> {
        let bad = |msg: &str| Err(Error::InvalidConfig(format!("egpo: {msg}")));
        for (name, v) in [
            ("cql_beta", self.cql_beta),
            ("cost_limit", self.cost_limit),
            ("kp", self.kp),
            ("ki", self.ki),
            ("kd", self.kd),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(&format!("{name} must be finite and not negative"));
            }
        }
        if self.recent_episodes == 0 {
            return bad("recent_episodes must be positive");
        }
        Ok(())
    }
}

/// The multiplier before any episode has finished (EGPO's initial value).
pub const INITIAL_LAMBDA: f64 = 1e-8;

/// PID control of the Lagrangian multiplier on the mean episode takeover count
/// (Stooke et al., ICML 2020, Algorithm 2, without the optional smoothing):
/// `e = J - limit`, `I = max(0, I + ki e)`, `D = max(0, J - J_prev)`,
/// `lambda = max(0, kp e + I + kd D)`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PidLagrangian {
    /// The multiplier the actor loss uses now.
    pub lambda: f64,
    /// The integral term `I`.
    pub integral: f64,
    /// The mean cost `J` at the previous update (the derivative's reference).
    pub previous_cost: Option<f64>,
    /// Takeover counts of the most recent finished episodes, oldest first.
    pub recent: VecDeque<f64>,
}

impl Default for PidLagrangian {
    fn default() -> Self {
        Self {
            lambda: INITIAL_LAMBDA,
            integral: 0.0,
            previous_cost: None,
            recent: VecDeque::new(),
        }
    }
}

impl PidLagrangian {
    /// Records a finished episode's takeover count and moves the multiplier;
    /// returns the new multiplier.
    pub fn observe_episode(&mut self, config: &EgpoConfig, episode_cost: f64) -> f64 {
        self.recent.push_back(episode_cost);
        while self.recent.len() > config.recent_episodes {
            self.recent.pop_front();
        }
        let cost = self.recent.iter().sum::<f64>() / self.recent.len() as f64;
        let error = cost - config.cost_limit;
        self.integral = (self.integral + config.ki * error).max(0.0);
        let derivative = self.previous_cost.map_or(0.0, |p| (cost - p).max(0.0));
        self.previous_cost = Some(cost);
        self.lambda = (config.kp * error + self.integral + config.kd * derivative).max(0.0);
        self.lambda
    }

    /// The mean takeover count the controller last saw (0 before any episode).
    pub fn recent_cost(&self) -> f64 {
        self.previous_cost.unwrap_or(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_multiplier_follows_hand_computed_pid_steps() {
        let c = EgpoConfig {
            recent_episodes: 2,
            ..EgpoConfig::default()
        };
        let mut pid = PidLagrangian::default();
        // J = 30: e = 10, I = 0.1, no derivative yet: 5 * 10 + 0.1.
        assert!((pid.observe_episode(&c, 30.0) - 50.1).abs() < 1e-12);
        // J = (30 + 40) / 2 = 35: e = 15, I = 0.25, D = 5: 75 + 0.25 + 0.5.
        assert!((pid.observe_episode(&c, 40.0) - 75.75).abs() < 1e-12);
        // J = (40 + 0) / 2 = 20: e = 0, I stays 0.25, D = 0 (cost fell).
        assert!((pid.observe_episode(&c, 0.0) - 0.25).abs() < 1e-12);
        // J = 0: e = -20, I = max(0, 0.25 - 0.2) = 0.05, output -99.95 clipped to 0.
        assert_eq!(pid.observe_episode(&c, 0.0), 0.0);
        assert!((pid.integral - 0.05).abs() < 1e-12);
        assert_eq!(pid.recent.len(), 2);
    }

    #[test]
    fn negative_gains_are_refused() {
        let c = EgpoConfig {
            ki: -1.0,
            ..EgpoConfig::default()
        };
        assert!(c.validate().is_err());
        assert!(EgpoConfig::default().validate().is_ok());
    }
}
