//! The tasks a run trains on, their dimensions and held-out seeds, and the one
//! registry of teacher names per task: which teachers exist, and which of
//! them the arbiter hosts (from observations) or the worker runs (reading the scene).

use std::ops::Range;

use ts2c_core::{PolicyCache, SquashedGaussian};
use ts2c_sim::driving;
use ts2c_sim::pendulum_teacher::{self, PendulumTeacher};

use crate::error::{Result, ServiceError};

/// Which task a run trains on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// The rapier driving scenes (obs 259, act 2).
    Driving,
    /// gymnasium's Pendulum-v1 (obs 3, act 1).
    Pendulum,
}

impl Task {
    /// Every task, in the order the docs list them.
    pub const ALL: [Task; 2] = [Task::Driving, Task::Pendulum];

    /// The task's name in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Driving => "driving",
            Self::Pendulum => "pendulum",
        }
    }

    /// Observation and action dimensions.
    pub fn dims(self) -> (usize, usize) {
        match self {
            Self::Driving => (driving::OBS_DIM, 2),
            Self::Pendulum => (3, 1),
        }
    }

    /// Held-out seeds that evaluations draw their episodes from.
    pub fn test_seeds(self) -> Range<u64> {
        match self {
            Self::Driving => driving::TEST_SEEDS,
            Self::Pendulum => ts2c_sim::pendulum::TEST_SEEDS,
        }
    }

    /// Names of the task's built-in teachers, best first.
    pub fn teacher_names(self) -> &'static [&'static str] {
        match self {
            Self::Driving => &driving::teacher::TEACHER_NAMES,
            Self::Pendulum => &pendulum_teacher::NAMES,
        }
    }

    /// Checks that `name` is one of the task's teachers.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] listing the known names.
    pub fn check_teacher(self, name: &str) -> Result<()> {
        if self.teacher_names().contains(&name) {
            return Ok(());
        }
        Err(ServiceError::InvalidArgument(format!(
            "unknown teacher {name:?} for {} (known: {})",
            self.name(),
            self.teacher_names().join(", ")
        )))
    }

    /// The teacher `name` as the arbiter hosts it, or `None` when it runs with the
    /// environment instead (driving rule teachers read the scene, not the observation).
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for an unknown name.
    pub fn hosted_teacher(self, name: &str) -> Result<Option<HostedTeacher>> {
        self.check_teacher(name)?;
        match self {
            Self::Driving => Ok(None),
            Self::Pendulum => PendulumTeacher::named(name)
                .map(|t| Some(HostedTeacher::Pendulum(t)))
                .map_err(|e| ServiceError::InvalidArgument(e.to_string())),
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Task {
    type Err = ServiceError;

    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| ServiceError::InvalidArgument(format!("unknown task {s:?}")))
    }
}

/// Test-time scores of a policy or teacher on a task's held-out episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Score {
    /// Mean episode reward.
    pub reward: f64,
    /// Share of episodes that reached the goal (driving; 0 for pendulum).
    pub success: f64,
    /// Mean episode cost.
    pub cost: f64,
}

/// A teacher the arbiter can run itself, from observations alone.
pub enum HostedTeacher {
    /// A policy checkpoint, driven deterministically (`tanh(mean)`).
    Policy(SquashedGaussian<f32>),
    /// The rule-based Pendulum controller.
    Pendulum(PendulumTeacher),
}

impl HostedTeacher {
    /// Observation and action dimensions the teacher acts on.
    pub fn dims(&self) -> (usize, usize) {
        match self {
            Self::Policy(p) => (p.obs_dim(), p.act_dim()),
            Self::Pendulum(_) => Task::Pendulum.dims(),
        }
    }

    /// `k` draws per state from the teacher's policy, `[batch, k, act_dim]`
    /// into `out`; false (nothing drawn) for a deterministic teacher, whose
    /// expectation is its action.
    pub fn sample_k(
        &self,
        obs: &[f32],
        batch: usize,
        k: usize,
        cache: &mut PolicyCache<f32>,
        rng: &mut impl rand::Rng,
        out: &mut Vec<f32>,
    ) -> bool {
        match self {
            Self::Policy(p) => {
                p.sample_k(obs, batch, k, cache, rng, out);
                true
            }
            Self::Pendulum(_) => false,
        }
    }

    /// Writes `[batch, act_dim]` actions for `[batch, obs_dim]` observations.
    pub fn act(&self, obs: &[f32], batch: usize, cache: &mut PolicyCache<f32>, out: &mut [f32]) {
        match self {
            Self::Policy(p) => p.deterministic(obs, batch, cache, out),
            Self::Pendulum(t) => t.act(obs, batch, out),
        }
    }
}
