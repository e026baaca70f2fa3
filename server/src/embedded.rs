//! The embedded run: arbiter, learner and a worker in one process, talking
//! through the same service handles the network front ends use, with the run
//! directory (`runs/<name>/`) a recorder writes as it goes.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use ts2c_core::{EnsembleConfig, PolicyCache, RuleConfig, SacConfig, SquashedGaussian};
use ts2c_proto::v1 as pb;
use ts2c_sim::driving::{self, DrivingConfig, RuleTeacher};
use ts2c_sim::pendulum_teacher::PendulumTeacher;
use ts2c_sim::{BatchedEnv, Pendulum, StepBatch};

use crate::arbiter::{Arbiter, ArbiterConfig, HostedTeacher};
use crate::error::{Result, ServiceError};
use crate::learner::{Learner, LearnerConfig};
use crate::learner_service::LearnerHandle;
use crate::service::ArbiterHandle;
use crate::worker::{EpisodeStats, Worker, WorkerEnv};

/// Which task a run trains on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// The rapier driving scenes (obs 259, act 2).
    Driving,
    /// gymnasium's Pendulum-v1 (obs 3, act 1).
    Pendulum,
}

/// Everything a run needs; every field has a default (the driving task with the
/// medium rule teacher and TS2C, sized for about 15 minutes on two cores).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    /// Run name: the run directory is `runs_dir/name`. Default `ts2c-driving`.
    pub name: String,
    /// Parent of run directories. Default `runs`.
    pub runs_dir: PathBuf,
    /// Task. Default driving.
    pub task: Task,
    /// Teacher: `rule-low|rule-medium|rule-high` (driving), `pendulum-rule|pendulum-mediocre` (pendulum).
    /// Default `rule-medium`.
    pub teacher: String,
    /// Intervention rule. Default TS2C (eps1 1.2, eps2 2.5).
    pub rule: RuleConfig,
    /// Environment steps in total. Default 40,000.
    pub total_steps: u64,
    /// Envs in the worker. Default 4.
    pub num_envs: usize,
    /// Warmup steps (teacher alone, ensemble training). Default 8,000 (the paper: 50k at 1M steps).
    pub warmup_steps: u64,
    /// Noise std on warmup actions. Default 0.5.
    pub warmup_noise_std: f64,
    /// The student.
    pub sac: SacConfig,
    /// The teacher Q-ensemble.
    pub ensemble: EnsembleConfig,
    /// Transitions before the first student update. Default 1,000.
    pub learning_starts: u64,
    /// Workers wait for acks beyond this many steps ahead of training. Default 256.
    pub max_ahead: u64,
    /// New policy version every this many updates (the worker fetches it). Default 100.
    pub sync_every: u64,
    /// Evaluate the student every this many env steps. Default 10,000.
    pub eval_every: u64,
    /// Evaluation episodes (driving: held-out seeds from 100). Default 10.
    pub eval_episodes: u64,
    /// Final evaluation episodes. Default 50 (driving: seeds 100..150).
    pub final_eval_episodes: u64,
    /// Driving episode horizon while training. Default 1000.
    pub horizon: u32,
    /// Replay capacity. Default 1,000,000.
    pub replay_capacity: usize,
    /// Seed of everything. Default 0.
    pub seed: u64,
    /// Serve the arbiter and learner over gRPC here while training (e.g. `127.0.0.1:50051`,
    /// so remote clients can join); empty: no listening socket. Default empty.
    pub grpc: String,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            name: "ts2c-driving".into(),
            runs_dir: "runs".into(),
            task: Task::Driving,
            teacher: "rule-medium".into(),
            rule: RuleConfig::ts2c(),
            total_steps: 40_000,
            num_envs: 4,
            warmup_steps: 8_000,
            warmup_noise_std: 0.5,
            sac: SacConfig::default(),
            ensemble: EnsembleConfig::default(),
            learning_starts: 1_000,
            max_ahead: 256,
            sync_every: 100,
            eval_every: 10_000,
            eval_episodes: 10,
            final_eval_episodes: 50,
            horizon: 1000,
            replay_capacity: 1_000_000,
            seed: 0,
            grpc: String::new(),
        }
    }
}

/// Test-time scores of a policy or teacher.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Score {
    /// Mean episode reward.
    pub reward: f64,
    /// Share of episodes that reached the goal (driving; 0 for pendulum).
    pub success: f64,
    /// Mean episode cost.
    pub cost: f64,
}

impl From<&driving::EvalSummary> for Score {
    fn from(s: &driving::EvalSummary) -> Self {
        Self {
            reward: s.mean_reward,
            success: s.success_rate,
            cost: s.mean_cost,
        }
    }
}

/// What a run did.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct RunReport {
    /// Environment steps.
    pub env_steps: u64,
    /// Student updates.
    pub updates: u64,
    /// Wall time (s).
    pub wall_s: f64,
    /// Env steps per second after warmup.
    pub steps_per_s_after_warmup: f64,
    /// Share of steps the teacher took over after warmup.
    pub takeover_rate: f64,
    /// Summed training cost.
    pub train_cost: f64,
    /// Transitions the learner stored with `takeover(s')` (penalised).
    pub penalised_transitions: u64,
    /// Final policy version.
    pub policy_version: u64,
    /// Teacher Q-ensemble updates (all in warmup unless configured otherwise).
    pub ensemble_updates: u64,
    /// Policy version the worker acted with at the end.
    pub worker_policy_version: u64,
    /// The student's final test score.
    pub student: Score,
    /// The teacher's test score.
    pub teacher: Score,
    /// The run directory.
    pub dir: PathBuf,
}

fn dims(task: Task) -> (usize, usize) {
    match task {
        Task::Driving => (driving::OBS_DIM, 2),
        Task::Pendulum => (3, 1),
    }
}

fn pendulum_teacher(name: &str) -> Result<PendulumTeacher> {
    match name {
        "pendulum-rule" => Ok(PendulumTeacher::default()),
        "pendulum-mediocre" => Ok(PendulumTeacher::mediocre()),
        other => Err(ServiceError::InvalidArgument(format!(
            "unknown pendulum teacher {other:?} (known: pendulum-rule, pendulum-mediocre)"
        ))),
    }
}

fn driving_config(cfg: &TrainConfig) -> DrivingConfig {
    DrivingConfig {
        horizon: cfg.horizon,
        ..DrivingConfig::training()
    }
}

/// Scores `act(obs, out)` (one env at a time) on held-out episodes.
fn evaluate(
    cfg: &TrainConfig,
    episodes: u64,
    mut act: impl FnMut(&[f32], &mut [f32]),
) -> Result<Score> {
    match cfg.task {
        Task::Driving => {
            let seeds = 100..100 + episodes.max(1);
            let s = driving::evaluate(
                &DrivingConfig::test(),
                seeds,
                |_, obs, a| act(obs, a),
                || {},
            )
            .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
            Ok(Score::from(&s))
        }
        Task::Pendulum => {
            let mut total = 0.0;
            for ep in 0..episodes.max(1) {
                let mut env =
                    Pendulum::new(1).map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
                let mut obs = [0.0f32; 3];
                env.reset(10_000 + ep, &mut obs);
                let mut out = StepBatch::default();
                let (mut unit, mut torque) = ([0.0f32], [0.0f32]);
                for _ in 0..ts2c_sim::pendulum::HORIZON {
                    act(&obs, &mut unit);
                    env.action_space().from_unit(&unit, &mut torque);
                    env.step(&torque, &mut out)
                        .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
                    total += f64::from(out.reward[0]);
                    obs.copy_from_slice(&out.obs);
                }
            }
            Ok(Score {
                reward: total / episodes.max(1) as f64,
                success: 0.0,
                cost: 0.0,
            })
        }
    }
}

fn evaluate_student(
    cfg: &TrainConfig,
    policy: &SquashedGaussian<f32>,
    episodes: u64,
) -> Result<Score> {
    let mut cache = PolicyCache::default();
    evaluate(cfg, episodes, |obs, a| {
        policy.deterministic(obs, 1, &mut cache, a)
    })
}

fn evaluate_teacher(cfg: &TrainConfig) -> Result<Score> {
    match cfg.task {
        Task::Driving => {
            let s = driving::evaluate_teacher(
                &DrivingConfig::test(),
                100..100 + cfg.final_eval_episodes.max(1),
                &cfg.teacher,
            )
            .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
            Ok(Score::from(&s))
        }
        Task::Pendulum => {
            let t = pendulum_teacher(&cfg.teacher)?;
            evaluate(cfg, cfg.final_eval_episodes, |obs, a| t.act(obs, 1, a))
        }
    }
}

/// One row of `metrics.csv`.
#[derive(Clone, Copy, Debug, Default)]
struct Row {
    step: u64,
    train_reward: f64,
    train_cost: f64,
    takeover_rate: f64,
    test: Score,
    alpha: f64,
    critic_loss: f64,
    actor_loss: f64,
}

const CSV_HEADER: &str = "step,train_reward,train_cost,takeover_rate,test_reward,test_success,test_cost,alpha,critic_loss,actor_loss";

fn io_err(path: &Path, e: std::io::Error) -> ServiceError {
    ServiceError::Transport(format!("{}: {e}", path.display()))
}

/// Runs all roles in this process until `total_steps`, writing the run directory.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for a bad config; I/O errors as [`ServiceError::Transport`].
///
/// # Cancel safety
/// Cancelling stops the run; the learner checkpoint of the last evaluation remains.
pub async fn train(cfg: &TrainConfig, mut progress: impl FnMut(&str)) -> Result<RunReport> {
    let start = Instant::now();
    let (obs_dim, act_dim) = dims(cfg.task);
    let dir = cfg.runs_dir.join(&cfg.name);
    std::fs::create_dir_all(dir.join("checkpoints")).map_err(|e| io_err(&dir, e))?;
    let resolved =
        toml::to_string_pretty(cfg).map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
    std::fs::write(dir.join("config.toml"), resolved).map_err(|e| io_err(&dir, e))?;

    let hosted = match cfg.task {
        Task::Pendulum => Some(HostedTeacher::Pendulum(pendulum_teacher(&cfg.teacher)?)),
        Task::Driving => {
            RuleTeacher::named(&cfg.teacher)
                .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
            None
        }
    };
    let arbiter_cfg = ArbiterConfig {
        run_id: cfg.name.clone(),
        obs_dim,
        act_dim,
        rule: cfg.rule.clone(),
        ensemble: cfg.ensemble.clone(),
        warmup_steps: cfg.warmup_steps,
        warmup_noise_std: cfg.warmup_noise_std,
        replay_capacity: cfg
            .replay_capacity
            .min(cfg.warmup_steps.max(1) as usize * 2),
        seed: cfg.seed,
        ..ArbiterConfig::default()
    };
    let arbiter = ArbiterHandle::spawn(Arbiter::new(arbiter_cfg, hosted)?, Duration::from_secs(60));
    let learner_cfg = LearnerConfig {
        run_id: cfg.name.clone(),
        obs_dim,
        act_dim,
        sac: cfg.sac.clone(),
        replay_capacity: cfg.replay_capacity.min(cfg.total_steps.max(1) as usize),
        learning_starts: cfg.learning_starts,
        max_ahead: cfg.max_ahead,
        sync_every: cfg.sync_every,
        seed: cfg.seed,
        ..LearnerConfig::default()
    };
    let learner = Learner::new(learner_cfg)?;
    let initial_policy = learner.student().actor.clone();
    let learner = LearnerHandle::spawn(learner, Duration::from_secs(600));
    let env = match cfg.task {
        Task::Pendulum => WorkerEnv::Pendulum(
            Pendulum::new(cfg.num_envs)
                .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?,
        ),
        Task::Driving => WorkerEnv::driving(cfg.num_envs, driving_config(cfg), &cfg.teacher)?,
    };
    let mut worker = Worker::new("embedded-0", &cfg.name, env, initial_policy, cfg.seed);
    let (stop_grpc, grpc_stopped) = tokio::sync::oneshot::channel::<()>();
    let grpc_task = if cfg.grpc.is_empty() {
        None
    } else {
        let addr: std::net::SocketAddr = cfg.grpc.parse().map_err(|e| {
            ServiceError::InvalidArgument(format!("grpc address {:?}: {e}", cfg.grpc))
        })?;
        let (listener, local) = crate::grpc::bind(addr).await?;
        progress(&format!("gRPC arbiter and learner on {local}"));
        let services = crate::grpc::Services {
            arbiter: Some(arbiter.clone()),
            learner: Some(learner.clone()),
            teacher: None,
        };
        Some(tokio::spawn(crate::grpc::serve(
            services,
            listener,
            async {
                let _ = grpc_stopped.await;
            },
        )))
    };

    let csv_path = dir.join("metrics.csv");
    let mut csv = std::fs::File::create(&csv_path).map_err(|e| io_err(&csv_path, e))?;
    writeln!(csv, "{CSV_HEADER}").map_err(|e| io_err(&csv_path, e))?;
    let mut window: Vec<EpisodeStats> = Vec::new();
    let mut rows: Vec<Row> = Vec::new();
    let (mut steps, mut next_eval, mut takeovers_after, mut steps_after) =
        (0u64, cfg.eval_every, 0u64, 0u64);
    let mut train_cost = 0.0;
    let (mut gap_sum, mut var_sum, mut decided) = (0.0f64, 0.0f64, 0u64);
    let mut ensemble_updates = 0;
    let mut warmup_end: Option<Instant> = None;
    let n = cfg.num_envs as u64;
    while steps < cfg.total_steps {
        let req = worker.propose();
        let resp = arbiter.decide(&req).await?;
        let out = worker.apply(&req, &resp)?;
        ensemble_updates = resp.ensemble_updates;
        if resp.warmup {
            arbiter.observe(out.transitions.clone()).await?;
        } else {
            warmup_end.get_or_insert_with(Instant::now);
            takeovers_after += out.takeovers as u64;
            steps_after += n;
            for d in &resp.decisions {
                gap_sum += d.mean_dq;
                var_sum += d.q_student_var;
                decided += 1;
            }
        }
        if !out.transitions.is_empty() {
            let push = pb::PushTransitionsRequest {
                run_id: cfg.name.clone(),
                transitions: crate::convert::transitions_to_wire(&out.transitions),
            };
            learner.push(&push).await?;
        }
        train_cost += out.episodes.iter().map(|e| e.cost).sum::<f64>();
        window.extend(out.episodes);
        steps += n;
        let evaluating = steps >= next_eval || steps >= cfg.total_steps;
        // Sync the worker every 50 steps, and before each evaluation so it scores the newest policy.
        if evaluating || steps % (n * 50) == 0 {
            let policy = learner.policy(worker.policy_version()).await?;
            worker.set_policy(&policy)?;
        }
        if evaluating {
            next_eval += cfg.eval_every;
            let test = evaluate_student(cfg, worker.policy(), cfg.eval_episodes)?;
            let stats = learner.stats().await?;
            let recent = &window[window.len().saturating_sub(20)..];
            let k = recent.len().max(1) as f64;
            let row = Row {
                step: steps,
                train_reward: recent.iter().map(|e| e.reward).sum::<f64>() / k,
                train_cost: recent.iter().map(|e| e.cost).sum::<f64>() / k,
                takeover_rate: recent.iter().map(|e| e.takeover_rate).sum::<f64>() / k,
                test,
                alpha: stats.alpha,
                critic_loss: stats.critic_loss,
                actor_loss: stats.actor_loss,
            };
            writeln!(
                csv,
                "{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.6},{:.6},{:.6}",
                row.step,
                row.train_reward,
                row.train_cost,
                row.takeover_rate,
                row.test.reward,
                row.test.success,
                row.test.cost,
                row.alpha,
                row.critic_loss,
                row.actor_loss
            )
            .map_err(|e| io_err(&csv_path, e))?;
            csv.flush().map_err(|e| io_err(&csv_path, e))?;
            rows.push(row);
            write_plots(&dir, &rows)?;
            let k = decided.max(1) as f64;
            progress(&format!(
                "step {steps}/{}  test reward {:.1}  success {:.2}  takeover {:.3}  mean dQ {:.3}  var Q {:.3}  updates {}  {:.0}s",
                cfg.total_steps,
                test.reward,
                test.success,
                row.takeover_rate,
                gap_sum / k,
                var_sum / k,
                stats.updates,
                start.elapsed().as_secs_f64()
            ));
            (gap_sum, var_sum, decided) = (0.0, 0.0, 0);
        }
    }
    let final_student = evaluate_student(cfg, worker.policy(), cfg.final_eval_episodes)?;
    let teacher = evaluate_teacher(cfg)?;
    let stats = learner.stats().await?;
    let policy = learner.policy(0).await?;
    std::fs::write(
        dir.join("checkpoints").join("policy.safetensors"),
        &policy.safetensors,
    )
    .map_err(|e| io_err(&dir, e))?;
    let after_s = warmup_end.map_or(0.0, |t| t.elapsed().as_secs_f64());
    let report = RunReport {
        env_steps: steps,
        updates: stats.updates,
        wall_s: start.elapsed().as_secs_f64(),
        steps_per_s_after_warmup: if after_s > 0.0 {
            steps_after as f64 / after_s
        } else {
            0.0
        },
        takeover_rate: if steps_after > 0 {
            takeovers_after as f64 / steps_after as f64
        } else {
            0.0
        },
        train_cost,
        penalised_transitions: stats.takeover_next,
        policy_version: stats.policy_version,
        ensemble_updates,
        worker_policy_version: worker.policy_version(),
        student: final_student,
        teacher,
        dir: dir.clone(),
    };
    write_report(&dir, cfg, &report)?;
    let _ = stop_grpc.send(());
    if let Some(task) = grpc_task {
        let _ = task.await;
    }
    Ok(report)
}

/// The three curves of a run as PNG files: test reward, training cost and takeover rate against steps.
fn write_plots(dir: &Path, rows: &[Row]) -> Result<()> {
    let xs: Vec<f64> = rows.iter().map(|r| r.step as f64).collect();
    let curves: [(&str, &str, Vec<f64>); 3] = [
        (
            "test_reward.png",
            "TEST REWARD",
            rows.iter().map(|r| r.test.reward).collect(),
        ),
        (
            "train_cost.png",
            "TRAINING COST PER EPISODE",
            rows.iter().map(|r| r.train_cost).collect(),
        ),
        (
            "takeover_rate.png",
            "TAKEOVER RATE",
            rows.iter().map(|r| r.takeover_rate).collect(),
        ),
    ];
    for (file, title, ys) in curves {
        ts2c_sim::plot::line_plot(title, &xs, &ys, &dir.join(file))
            .map_err(|e| ServiceError::Transport(format!("{file}: {e}")))?;
    }
    Ok(())
}

fn write_report(dir: &Path, cfg: &TrainConfig, r: &RunReport) -> Result<()> {
    let path = dir.join("report.md");
    let text = format!(
        "# Run {name}\n\n\
         Task {task:?}, teacher `{teacher}`, rule {rule:?}, {steps} env steps ({warmup} warmup), \
         {updates} student updates, {wall:.0} s wall ({sps:.1} env steps/s after warmup).\n\n\
         Training: takeover rate after warmup {to:.3}, total training cost {cost:.1}, \
         {pen} transitions penalised for a takeover at s'.\n\
         Per-evaluation metrics: `metrics.csv` (plots: `test_reward.png`, `train_cost.png`, \
         `takeover_rate.png`); resolved config: `config.toml`; \
         policy: `checkpoints/policy.safetensors`.\n\n\
         ## Test scores ({eps} held-out episodes)\n\n\
         | | reward | success | cost |\n|---|---|---|---|\n\
         | student | {sr:.1} | {ss:.2} | {sc:.2} |\n\
         | teacher | {tr:.1} | {ts:.2} | {tc:.2} |\n",
        name = cfg.name,
        task = cfg.task,
        teacher = cfg.teacher,
        rule = cfg.rule,
        steps = r.env_steps,
        warmup = cfg.warmup_steps,
        updates = r.updates,
        wall = r.wall_s,
        sps = r.steps_per_s_after_warmup,
        to = r.takeover_rate,
        cost = r.train_cost,
        pen = r.penalised_transitions,
        eps = cfg.final_eval_episodes,
        sr = r.student.reward,
        ss = r.student.success,
        sc = r.student.cost,
        tr = r.teacher.reward,
        ts = r.teacher.success,
        tc = r.teacher.cost,
    );
    std::fs::write(&path, text).map_err(|e| io_err(&path, e))
}
