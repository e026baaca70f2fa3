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
    /// Envs that only remote clients have (gymnasium, MuJoCo, a robot), over
    /// `Env.Run`; the config names their dimensions, the clients run the
    /// evaluations.
    Remote,
}

/// Pendulum-v1's observation and action widths.
const PENDULUM_DIMS: (usize, usize) = (3, 1);

/// The teacher of a remote task that the client brings: its action comes
/// with each state (`EnvReport.teacher_action`).
pub const CLIENT_TEACHER: &str = "client";

impl Task {
    /// Every task, in the order the docs list them.
    pub const ALL: [Task; 3] = [Task::Driving, Task::Pendulum, Task::Remote];

    /// The task's name in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Driving => "driving",
            Self::Pendulum => "pendulum",
            Self::Remote => "remote",
        }
    }

    /// Observation and action dimensions of a built-in task; `None` for a
    /// remote one, whose config names them.
    pub fn dims(self) -> Option<(usize, usize)> {
        match self {
            Self::Driving => Some((driving::OBS_DIM, 2)),
            Self::Pendulum => Some(PENDULUM_DIMS),
            Self::Remote => None,
        }
    }

    /// The dimensions of a task this process can step itself.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a remote task.
    pub fn native_dims(self) -> Result<(usize, usize)> {
        self.dims().ok_or_else(|| self.not_native())
    }

    /// The refusal of what needs the task's envs in this process.
    pub fn not_native(self) -> ServiceError {
        ServiceError::InvalidArgument(format!(
            "the {self} task's envs are its clients' (Env.Run): nothing here steps them"
        ))
    }

    /// Held-out seeds that evaluations draw their episodes from (none for a
    /// remote task: its clients choose theirs).
    pub fn test_seeds(self) -> Range<u64> {
        match self {
            Self::Driving => driving::TEST_SEEDS,
            Self::Pendulum => ts2c_sim::pendulum::TEST_SEEDS,
            Self::Remote => 0..0,
        }
    }

    /// Names of the task's built-in teachers, best first.
    pub fn teacher_names(self) -> &'static [&'static str] {
        match self {
            Self::Driving => &driving::teacher::TEACHER_NAMES,
            Self::Pendulum => &pendulum_teacher::NAMES,
            Self::Remote => &[CLIENT_TEACHER],
        }
    }

    /// Checks that `name` is one of the task's teachers: a built-in name, or
    /// a policy checkpoint (`*.safetensors`) of observations and actions `dims`.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] listing the known names, or saying
    /// why the policy file does not fit.
    pub fn check_teacher(self, name: &str, dims: (usize, usize)) -> Result<()> {
        if self.teacher_policy(name, dims)?.is_some() || self.teacher_names().contains(&name) {
            return Ok(());
        }
        Err(ServiceError::InvalidArgument(format!(
            "unknown teacher {name:?} for {} (known: {}, or a policy file *.safetensors)",
            self.name(),
            self.teacher_names().join(", ")
        )))
    }

    /// The teacher policy `name` names when it is a checkpoint (`*.safetensors`,
    /// e.g. `teachers/driving-medium.safetensors`), loaded and checked to act on
    /// `dims`; `None` for a built-in name.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] when the file does not load or is of other dimensions.
    pub fn teacher_policy(
        self,
        name: &str,
        (od, ad): (usize, usize),
    ) -> Result<Option<SquashedGaussian<f32>>> {
        if !is_policy_file(name) {
            return Ok(None);
        }
        let policy = SquashedGaussian::<f32>::load(std::path::Path::new(name))
            .map_err(|e| ServiceError::InvalidArgument(format!("teacher {name}: {e}")))?;
        if (policy.obs_dim(), policy.act_dim()) != (od, ad) {
            return Err(ServiceError::InvalidArgument(format!(
                "teacher {name} is obs {} / act {}, {self} needs obs {od} / act {ad}",
                policy.obs_dim(),
                policy.act_dim()
            )));
        }
        Ok(Some(policy))
    }

    /// The teacher `name` as the arbiter hosts it, or `None` when it runs with the
    /// environment instead (driving rule teachers read the scene, not the
    /// observation; a remote client's own teacher comes with each state). A
    /// policy teacher of observations and actions `dims` samples its actions
    /// when `stochastic`.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for an unknown name or an unfit policy file.
    pub fn hosted_teacher(
        self,
        name: &str,
        stochastic: bool,
        dims: (usize, usize),
    ) -> Result<Option<HostedTeacher>> {
        if let Some(policy) = self.teacher_policy(name, dims)? {
            return Ok(Some(HostedTeacher::Policy { policy, stochastic }));
        }
        self.check_teacher(name, dims)?;
        match self {
            Self::Driving | Self::Remote => Ok(None),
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

/// Whether the teacher `name` names a policy checkpoint (`*.safetensors`),
/// hosted by the arbiter, rather than a built-in teacher.
pub fn is_policy_file(name: &str) -> bool {
    name.ends_with(".safetensors")
}

/// Test-time scores of a policy or teacher on a task's held-out episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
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
    /// A policy checkpoint: it samples its actions when `stochastic` (as the
    /// PPO policy it was trained as acts), else acts with `tanh(mean)`.
    Policy {
        /// The policy.
        policy: SquashedGaussian<f32>,
        /// Sample actions instead of `tanh(mean)`.
        stochastic: bool,
    },
    /// The rule-based Pendulum controller.
    Pendulum(PendulumTeacher),
}

impl HostedTeacher {
    /// Observation and action dimensions the teacher acts on.
    pub fn dims(&self) -> (usize, usize) {
        match self {
            Self::Policy { policy, .. } => (policy.obs_dim(), policy.act_dim()),
            Self::Pendulum(_) => PENDULUM_DIMS,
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
            Self::Policy { policy, .. } => {
                policy.sample_k(obs, batch, k, cache, rng, out);
                true
            }
            Self::Pendulum(_) => false,
        }
    }

    /// The policy's pre-squash Gaussian at each state into `mean` and `std`;
    /// false (nothing written) for the rule-based controller, which has none.
    pub fn gaussian(
        &self,
        obs: &[f32],
        batch: usize,
        cache: &mut PolicyCache<f32>,
        mean: &mut Vec<f32>,
        std: &mut Vec<f32>,
    ) -> bool {
        match self {
            Self::Policy { policy, .. } => {
                policy.gaussian(obs, batch, cache, mean, std);
                true
            }
            Self::Pendulum(_) => false,
        }
    }

    /// Writes `[batch, act_dim]` actions for `[batch, obs_dim]` observations
    /// (a stochastic policy draws them from `rng`).
    pub fn act(
        &self,
        obs: &[f32],
        batch: usize,
        cache: &mut PolicyCache<f32>,
        rng: &mut impl rand::Rng,
        out: &mut [f32],
    ) {
        match self {
            Self::Policy {
                policy,
                stochastic: true,
            } => {
                policy.sample(obs, batch, cache, rng);
                out.copy_from_slice(&cache.action()[..out.len()]);
            }
            Self::Policy { policy, .. } => policy.deterministic(obs, batch, cache, out),
            Self::Pendulum(t) => t.act(obs, batch, out),
        }
    }
}
