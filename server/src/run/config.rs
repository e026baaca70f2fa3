//! The run config every role reads (one TOML file for the embedded run and for
//! separate `ts2c arbiter|learner|worker` processes), and the builders that
//! turn it into each role's domain object.

use std::path::PathBuf;
use std::time::Duration;

use ts2c_core::bc::BcConfig;
use ts2c_core::ppo::PpoConfig;
use ts2c_core::{EnsembleConfig, RuleConfig, SacConfig, SquashedGaussian};
use ts2c_sim::Pendulum;
use ts2c_sim::driving::DrivingConfig;

use crate::error::{Result, ServiceError};
use crate::roles::arbiter::{Arbiter, ArbiterConfig};
use crate::roles::calibration::CalibrationConfig;
use crate::roles::checkpoint::RoleCheckpoint;
use crate::roles::learner::{Learner, LearnerConfig};
pub use crate::roles::task::Task;
use crate::roles::task::is_policy_file;
use crate::roles::worker::{Worker, WorkerEnv};
use crate::service::ExternalTeacherConfig;

/// The default run's value-gap threshold. The paper picks eps1 and eps2 so
/// that the intervention rate stays below 5% (Xue et al., ICLR 2023, appendix,
/// "Hyper-parameters"); with its 1.2 / 2.5 the default driving run intervened on
/// 10.0% of the steps after warmup, with 1.8 / 5.0 on 6.1%, with 3.6 / 5.0 on 3.2%
/// (docs/benchmarks.md, "the 5% rule").
pub const DEFAULT_EPS1: f64 = 3.6;
/// The default run's variance threshold; see [`DEFAULT_EPS1`].
pub const DEFAULT_EPS2: f64 = 5.0;

/// What a run trains.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The SAC student under the run's intervention rule: TS2C, EGPO,
    /// Importance Advising, or plain SAC with rule `none`. The roles, over zenoh.
    #[default]
    Guarded,
    /// PPO alone for `total_steps` (settings: `ppo`); no teacher, no roles.
    Ppo,
    /// Behaviour cloning of the run's teacher from `total_steps` steps of its
    /// demonstrations (settings: `bc`).
    Bc,
    /// The teacher alone drives `total_steps` training steps: its training cost and scores.
    Teacher,
}

impl Method {
    /// The config value.
    pub fn name(self) -> &'static str {
        match self {
            Self::Guarded => "guarded",
            Self::Ppo => "ppo",
            Self::Bc => "bc",
            Self::Teacher => "teacher",
        }
    }
}

/// Everything a run needs; every field has a default (the driving task with the
/// medium rule teacher and TS2C, sized for about 15 minutes on two cores).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    /// Run name: the run directory is `runs_dir/name` and zenoh keys are `ts2c/<name>/...`.
    /// Default `ts2c-driving`.
    pub name: String,
    /// Parent of run directories. Default `runs`.
    pub runs_dir: PathBuf,
    /// Task. Default driving.
    pub task: Task,
    /// The envs of `task = "remote"`: their widths (the clients step them).
    pub remote: RemoteTask,
    /// Teacher: `rule-low|rule-medium|rule-high` (driving), `pendulum-rule|pendulum-mediocre` (pendulum),
    /// or a policy checkpoint (`teachers/driving-medium.safetensors`) the arbiter hosts on either task.
    /// Default `rule-medium`.
    pub teacher: String,
    /// A policy teacher samples its actions during training, as the PPO policy it was
    /// trained as does; false: it acts with `tanh(mean)`. Evaluations are always
    /// deterministic. Default true.
    pub teacher_stochastic: bool,
    /// Intervention rule. Default TS2C with eps1 [`DEFAULT_EPS1`] and eps2
    /// [`DEFAULT_EPS2`], chosen as the paper chooses its 1.2 and 2.5: so that the
    /// rate of intervention after warmup stays below 5% (measured on this default run).
    pub rule: RuleConfig,
    /// TS2C's thresholds calibrated at the end of warmup to intervene on
    /// `takeover_rate` of the last warmup states. Default off: calibrated to 5%
    /// on driving, the uncertainty branch then took over 35% of the steps after
    /// warmup and the student scored 315.9, against 10% and 425.8 with the
    /// paper's thresholds (docs/benchmarks.md, "paper fidelity").
    pub calibration: CalibrationConfig,
    /// Environment steps in total, over all workers. Default 80,000.
    pub total_steps: u64,
    /// Sim workers sharing `total_steps` (each runs its share). Default 1.
    pub workers: usize,
    /// Envs per worker. Default 4.
    pub num_envs: usize,
    /// Warmup steps (teacher alone, ensemble training). Default 8,000 (the paper: 50k at 1M steps).
    pub warmup_steps: u64,
    /// Noise std on warmup actions. Default 0.5.
    pub warmup_noise_std: f64,
    /// The student. Default: `SacConfig::default()` (the paper's settings) with lr 3e-4 for
    /// actor, critics and alpha: at the paper's 1e-4 the student got nowhere within the
    /// 15-minute budget (measured: test reward -276 after 40k steps).
    pub sac: SacConfig,
    /// The teacher Q-ensemble.
    pub ensemble: EnsembleConfig,
    /// Keep training the ensemble after warmup, on every transition the run
    /// stores (the student's too). Default false: the paper trains it in warmup only.
    pub ensemble_after_warmup: bool,
    /// Transitions stored before the first student update. Default unset: when
    /// warmup ends (`warmup_steps`), as in Algorithm 1 of the paper, where the
    /// student learns only once the rule decides. Set it to learn from the
    /// teacher's warmup data too (or, with no warmup, to collect a first batch).
    pub learning_starts: Option<u64>,
    /// The learner holds acks while this many steps are stored but not yet trained on. Default 256.
    pub max_ahead: u64,
    /// New policy version every this many updates (published to the workers). Default 100.
    pub sync_every: u64,
    /// Learner checkpoint (student, optimisers, replay) every this many updates, and on
    /// SIGINT/SIGTERM; 0: only at the end and on signals. Default 10,000.
    pub checkpoint_every: u64,
    /// A worker publishes its unacknowledged transitions again after this many
    /// seconds without an ack (a restarted learner drops what it already has). Default 30.
    pub resend_after_s: f64,
    /// A worker slot that stores nothing for this many seconds before its share is in
    /// is reported missing (0: never). Default 300.
    pub worker_timeout_s: f64,
    /// What the run does about a missing worker: `wait` for it (reporting it again
    /// every `worker_timeout_s`) or `finish` without the rest of its share. Default wait.
    pub on_missing_worker: MissingWorker,
    /// Evaluate the student every this many env steps. Default 10,000.
    pub eval_every: u64,
    /// Evaluation episodes (driving: held-out seeds from 100). Default 10.
    pub eval_episodes: u64,
    /// Final evaluation episodes. Default 50 (driving: seeds 100..150).
    pub final_eval_episodes: u64,
    /// Driving episode horizon while training. Default 1000
    /// (`ts2c_sim::driving::TRAINING_HORIZON`; the paper's profile sets its 2000).
    pub horizon: u32,
    /// Replay capacity. Default 1,000,000.
    pub replay_capacity: usize,
    /// Seed of everything. Default 0.
    pub seed: u64,
    /// What trains: the guarded SAC student (the roles), or a baseline without a
    /// guard (`ppo`, `bc`, `teacher`) in this process. Default `guarded`.
    pub method: Method,
    /// PPO's settings for `method = "ppo"`. Default Stable-Baselines3's, with
    /// `n_steps` 512 (rollouts of 2048 steps over the default 4 envs).
    pub ppo: PpoConfig,
    /// Behaviour cloning's settings for `method = "bc"`. Default `BcConfig::default()`.
    pub bc: BcConfig,
    /// gRPC address of the embedded run (arbiter and learner, for remote clients
    /// and external teachers); empty: no listening socket. Default `127.0.0.1:50051`.
    pub grpc: String,
    /// TLS and the bearer token of this run's gRPC servers (none by default: loopback only).
    pub security: crate::grpc::SecurityConfig,
    /// Address of the Prometheus `/metrics` endpoint (e.g. `127.0.0.1:9464`); empty: none.
    /// Default empty.
    pub metrics: String,
    /// Address of the web page (`ts2c web`: live view and dashboard, e.g.
    /// `127.0.0.1:8080`) the embedded run serves too; empty: none. Default empty.
    pub web: String,
    /// How long the arbiter waits for an external teacher's answer (ms). Default 50.
    pub teacher_deadline_ms: u64,
    /// Action that drives when the external teacher is late or gone, e.g. `[0.0, -1.0]`
    /// (brake); empty: the run's own teacher answers. Default empty.
    pub teacher_fallback: Vec<f32>,
    /// The external teacher is a person: its recorded actions enter the
    /// ensemble's TD target as given, without the target noise a programmatic
    /// teacher's get (Eq. 8). Default false.
    pub human_teacher: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            name: "ts2c-driving".into(),
            runs_dir: "runs".into(),
            task: Task::Driving,
            remote: RemoteTask::default(),
            teacher: "rule-medium".into(),
            teacher_stochastic: true,
            rule: RuleConfig::Ts2c {
                eps1: DEFAULT_EPS1,
                eps2: DEFAULT_EPS2,
                samples: 0,
            },
            calibration: CalibrationConfig::default(),
            total_steps: 80_000,
            workers: 1,
            num_envs: 4,
            warmup_steps: 8_000,
            warmup_noise_std: 0.5,
            sac: SacConfig {
                actor_lr: 3e-4,
                critic_lr: 3e-4,
                alpha_lr: 3e-4,
                ..SacConfig::default()
            },
            ensemble: EnsembleConfig::default(),
            ensemble_after_warmup: false,
            learning_starts: None,
            max_ahead: 256,
            sync_every: 100,
            checkpoint_every: 10_000,
            resend_after_s: 30.0,
            worker_timeout_s: 300.0,
            on_missing_worker: MissingWorker::Wait,
            eval_every: 10_000,
            eval_episodes: 10,
            final_eval_episodes: 50,
            horizon: DrivingConfig::training().horizon,
            replay_capacity: 1_000_000,
            seed: 0,
            method: Method::Guarded,
            ppo: PpoConfig {
                n_steps: 512,
                ..PpoConfig::default()
            },
            bc: BcConfig::default(),
            grpc: "127.0.0.1:50051".into(),
            security: crate::grpc::SecurityConfig::default(),
            metrics: String::new(),
            web: String::new(),
            teacher_deadline_ms: 50,
            teacher_fallback: Vec::new(),
            human_teacher: false,
        }
    }
}

/// The envs of a remote task, which only the clients of `Env.Run` have.
/// Actions travel in `[-1, 1]` per dimension: the client maps them to its
/// env's bounds (the Python package reads them from the action space), so the
/// server needs the widths only.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RemoteTask {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
}

/// How long a role waits for one answer from the arbiter thread.
pub const ARBITER_TIMEOUT: Duration = Duration::from_secs(60);
/// How long a push may wait at the learner (including back-pressure).
pub const LEARNER_TIMEOUT: Duration = Duration::from_secs(600);

impl TrainConfig {
    /// The run directory.
    pub fn run_dir(&self) -> PathBuf {
        self.runs_dir.join(&self.name)
    }

    /// Transitions the learner stores before its first update: `learning_starts`,
    /// or the end of warmup when it is unset.
    pub fn learning_starts(&self) -> u64 {
        self.learning_starts.unwrap_or(self.warmup_steps)
    }

    /// Where the learner checkpoints itself (and resumes from).
    pub fn learner_checkpoint_dir(&self) -> PathBuf {
        self.run_dir().join("checkpoints").join("learner")
    }

    /// Where the arbiter checkpoints itself (and resumes from).
    pub fn arbiter_checkpoint_dir(&self) -> PathBuf {
        self.run_dir().join("checkpoints").join("arbiter")
    }

    /// Where a PPO run keeps its state (written at each evaluation).
    pub fn ppo_checkpoint(&self) -> PathBuf {
        self.run_dir().join("checkpoints").join("ppo.safetensors")
    }

    /// The file whose presence lets a stopped run of this config continue
    /// (`--resume`); `None` for methods that keep nothing to resume from (BC
    /// and the teacher alone: minutes long, they start again).
    pub fn resume_state(&self) -> Option<PathBuf> {
        match self.method {
            Method::Guarded => Some(self.learner_checkpoint_dir().join(Learner::STATE_FILE)),
            Method::Ppo => Some(self.ppo_checkpoint()),
            Method::Bc | Method::Teacher => None,
        }
    }

    /// Observation and action widths of the run's envs.
    pub fn dims(&self) -> (usize, usize) {
        self.task
            .dims()
            .unwrap_or((self.remote.obs_dim, self.remote.act_dim))
    }

    /// `num_envs` training envs of the task (driving: the training horizon and
    /// scenes, with the rule teacher per env when the teacher is one).
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a bad env config or unknown
    /// teacher, or a remote task (its clients have the envs).
    pub fn training_envs(&self) -> Result<WorkerEnv> {
        Ok(match self.task {
            Task::Remote => return Err(self.task.not_native()),
            Task::Pendulum => WorkerEnv::Pendulum(
                Pendulum::new(self.num_envs)
                    .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?,
            ),
            Task::Driving => WorkerEnv::driving(
                self.num_envs,
                DrivingConfig {
                    horizon: self.horizon,
                    ..DrivingConfig::training()
                },
                &self.teacher,
            )?,
        })
    }

    /// Steps each worker runs: its share of `total_steps`, in whole batches.
    pub fn worker_steps(&self) -> u64 {
        let per_worker = self.total_steps.div_ceil(self.workers.max(1) as u64);
        per_worker.div_ceil(self.num_envs.max(1) as u64) * self.num_envs.max(1) as u64
    }

    /// Env steps the learner waits for before the run is finished: every
    /// worker's share (a remote task's clients: `total_steps`).
    pub fn expected_steps(&self) -> u64 {
        if self.task == Task::Remote {
            return self.total_steps;
        }
        self.worker_steps() * self.workers.max(1) as u64
    }

    /// Checks what no single role would notice.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] naming the bad field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ServiceError::InvalidArgument(m));
        if self.name.is_empty() || self.name.contains(['/', '*', '$', '?', '#']) {
            return bad(format!(
                "name {:?} must be non-empty and free of / * $ ? #",
                self.name
            ));
        }
        if self.task == Task::Remote {
            self.validate_remote()?;
        } else if self.workers == 0 || self.num_envs == 0 {
            return bad("workers and num_envs must be at least 1".into());
        }
        if self.resend_after_s.is_nan() || self.resend_after_s <= 0.0 {
            return bad(format!(
                "resend_after_s {} must be positive",
                self.resend_after_s
            ));
        }
        if !(self.worker_timeout_s.is_finite() && self.worker_timeout_s >= 0.0) {
            return bad(format!(
                "worker_timeout_s {} must be 0 (never) or positive",
                self.worker_timeout_s
            ));
        }
        if self.total_steps == 0 || self.eval_every == 0 {
            return bad("total_steps and eval_every must be at least 1".into());
        }
        if self.teacher_deadline_ms == 0 {
            return bad("teacher_deadline_ms must be at least 1".into());
        }
        self.calibration.validate()?;
        match self.method {
            Method::Ppo => self.ppo.validate()?,
            Method::Bc => self.bc.validate()?,
            Method::Guarded | Method::Teacher => {}
        }
        if self.rule.needs_teacher_gaussian() && !is_policy_file(&self.teacher) {
            return bad(format!(
                "rule {:?} judges the teacher's own policy distribution: the teacher must be a \
                 policy file (e.g. teachers/driving-medium.safetensors), not {:?}",
                self.rule, self.teacher
            ));
        }
        self.task.check_teacher(&self.teacher, self.dims())
    }

    /// A remote task: widths named, no sim workers, gRPC for its clients.
    fn validate_remote(&self) -> Result<()> {
        let bad = |m: &str| Err(ServiceError::InvalidArgument(m.into()));
        if self.remote.obs_dim == 0 || self.remote.act_dim == 0 {
            return bad("a remote task names its envs' widths: remote.obs_dim and remote.act_dim");
        }
        if self.workers != 0 {
            return bad(
                "a remote task has no sim workers (its clients step the envs): set workers = 0",
            );
        }
        if self.method != Method::Guarded {
            return bad("a remote task trains the guarded SAC student (method = \"guarded\")");
        }
        if self.grpc.is_empty() {
            return bad("a remote task's clients join over gRPC (Env.Run): set grpc to an address");
        }
        Ok(())
    }

    /// How the arbiter uses an external teacher that dials in over gRPC.
    pub fn external_teacher(&self) -> ExternalTeacherConfig {
        ExternalTeacherConfig {
            deadline: Duration::from_millis(self.teacher_deadline_ms),
            fallback: (!self.teacher_fallback.is_empty()).then(|| self.teacher_fallback.clone()),
        }
    }

    /// The arbiter of this run (it hosts policy teachers and the pendulum
    /// rule teachers; driving rule teachers run in the workers).
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a bad config.
    pub fn arbiter(&self) -> Result<Arbiter> {
        self.validate()?;
        let (obs_dim, act_dim) = self.dims();
        let hosted =
            self.task
                .hosted_teacher(&self.teacher, self.teacher_stochastic, self.dims())?;
        let cfg = ArbiterConfig {
            run_id: self.name.clone(),
            obs_dim,
            act_dim,
            rule: self.rule.clone(),
            calibration: self.calibration.clone(),
            ensemble: self.ensemble.clone(),
            warmup_steps: self.warmup_steps,
            warmup_noise_std: self.warmup_noise_std,
            replay_capacity: if self.ensemble_after_warmup {
                self.replay_capacity.min(self.total_steps.max(1) as usize)
            } else {
                self.replay_capacity
                    .min(self.warmup_steps.max(1) as usize * 2)
            },
            train_after_warmup: self.ensemble_after_warmup,
            human_teacher: self.human_teacher,
            seed: self.seed,
            ..ArbiterConfig::default()
        };
        Arbiter::new(cfg, hosted)
    }

    /// The learner of this run.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a bad config.
    pub fn learner(&self) -> Result<Learner> {
        Learner::new(self.learner_config()?)
    }

    /// The learner's settings of this run.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a bad config.
    pub fn learner_config(&self) -> Result<LearnerConfig> {
        self.validate()?;
        let (obs_dim, act_dim) = self.dims();
        Ok(LearnerConfig {
            run_id: self.name.clone(),
            obs_dim,
            act_dim,
            sac: self.sac.clone(),
            replay_capacity: self.replay_capacity.min(self.total_steps.max(1) as usize),
            learning_starts: self.learning_starts(),
            max_ahead: self.max_ahead,
            sync_every: self.sync_every,
            seed: self.seed,
            budget_steps: Some(self.expected_steps()),
            ..LearnerConfig::default()
        })
    }

    /// Worker number `index` of this run (its envs and seed; its id `worker-<index>-<incarnation>`),
    /// acting with the learner's policy `actor` (version `version`).
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a bad config or a policy of another shape.
    pub fn worker(
        &self,
        index: usize,
        actor: SquashedGaussian<f32>,
        version: u64,
    ) -> Result<Worker> {
        self.validate()?;
        let env = self.training_envs()?;
        let seed = self.seed.wrapping_add(1_000_003 * index as u64);
        // The id names this incarnation: a restarted worker's seqs start again at 0, and
        // the learner must not take them for duplicates of its predecessor's.
        let incarnation = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_micros() as u64 & 0xff_ffff_ffff);
        let id = format!("{}{incarnation:010x}", worker_slot(index));
        Ok(Worker::new(&id, env, actor, version, seed)?
            .with_student_samples(self.rule.student_samples()))
    }
}

/// What a run does about a worker slot that stopped storing before its share was in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MissingWorker {
    /// Wait for it (a restarted worker takes the rest of its share), saying so.
    #[default]
    Wait,
    /// Finish without the rest of its share once the others are in.
    Finish,
}

/// The start of every id worker number `index` has had (`worker-<index>-`, then
/// the incarnation): what the learner stored under it belongs to that slot's share.
pub fn worker_slot(index: usize) -> String {
    format!("worker-{index}-")
}

/// Transitions in `stored_by_worker` (the learner's count per worker id) from
/// worker slot `index`, every incarnation together.
pub fn stored_from_slot<'a>(
    stored_by_worker: impl IntoIterator<Item = (&'a String, &'a u64)>,
    index: usize,
) -> u64 {
    let slot = worker_slot(index);
    stored_by_worker
        .into_iter()
        .filter(|(id, _)| id.starts_with(&slot))
        .map(|(_, n)| n)
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_slot_counts_its_own_incarnations_only() {
        let stored = [
            ("worker-1-00000000aa", 300),
            ("worker-1-00000000bb", 20),
            ("worker-10-00000000aa", 5_000),
            ("worker-0-00000000aa", 7),
            ("python-client", 11),
        ]
        .into_iter()
        .map(|(id, n)| (id.to_string(), n))
        .collect::<std::collections::HashMap<String, u64>>();
        assert_eq!(stored_from_slot(&stored, 1), 320);
        assert_eq!(stored_from_slot(&stored, 10), 5_000);
        assert_eq!(stored_from_slot(&stored, 2), 0);
    }

    #[test]
    fn the_student_starts_learning_when_warmup_ends_unless_told_otherwise() {
        let cfg = TrainConfig {
            warmup_steps: 3_000,
            ..TrainConfig::default()
        };
        assert_eq!(cfg.learner().unwrap().config().learning_starts, 3_000);
        let early = TrainConfig {
            learning_starts: Some(500),
            ..cfg
        };
        assert_eq!(early.learner().unwrap().config().learning_starts, 500);
    }

    #[test]
    fn a_remote_task_names_its_widths_has_no_workers_and_waits_for_total_steps() {
        let remote = TrainConfig {
            task: Task::Remote,
            remote: RemoteTask {
                obs_dim: 11,
                act_dim: 3,
            },
            teacher: "client".into(),
            workers: 0,
            total_steps: 5_000,
            ..TrainConfig::default()
        };
        remote.validate().unwrap();
        assert_eq!(remote.dims(), (11, 3));
        assert_eq!(remote.expected_steps(), 5_000);
        assert_eq!(remote.learner().unwrap().config().obs_dim, 11);
        assert!(remote.training_envs().is_err());
        let refused = |cfg: TrainConfig, what: &str| {
            let err = cfg.validate().unwrap_err().to_string();
            assert!(err.contains(what), "{err}");
        };
        refused(
            TrainConfig {
                workers: 1,
                ..remote.clone()
            },
            "workers = 0",
        );
        refused(
            TrainConfig {
                remote: RemoteTask::default(),
                ..remote.clone()
            },
            "remote.obs_dim",
        );
        refused(
            TrainConfig {
                grpc: String::new(),
                ..remote.clone()
            },
            "gRPC",
        );
        refused(
            TrainConfig {
                teacher: "rule-medium".into(),
                ..remote
            },
            "unknown teacher",
        );
    }

    #[test]
    fn the_training_horizon_is_the_scenes_one_setting() {
        assert_eq!(
            TrainConfig::default().horizon,
            ts2c_sim::driving::TRAINING_HORIZON
        );
        assert_eq!(
            DrivingConfig::training().horizon,
            ts2c_sim::driving::TRAINING_HORIZON
        );
    }
}
