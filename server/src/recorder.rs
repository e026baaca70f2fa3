//! The recorder and evaluator of a run: listens to `ts2c/<run>/metrics` and
//! the learner's status, tests the current student on held-out episodes every
//! `eval_every` steps, and writes `runs/<name>/` (resolved config,
//! `metrics.csv`, plots, the final policy and `report.md`).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use ts2c_core::PolicyCache;
use ts2c_proto::v1 as pb;
use ts2c_sim::driving::{self, DrivingConfig};
use ts2c_sim::{BatchedEnv, Pendulum, StepBatch};

use crate::bus::{self, Keys, WorkerCounters};
use crate::config::{Task, TrainConfig, pendulum_teacher};
use crate::error::{Result, ServiceError};
use crate::worker::EpisodeStats;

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
    /// Environment steps the learner stored.
    pub env_steps: u64,
    /// Student updates.
    pub updates: u64,
    /// Wall time (s) from the recorder's start.
    pub wall_s: f64,
    /// Env steps per second after warmup (all workers).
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
    /// Lowest policy version a worker acted with at its end.
    pub worker_policy_version: u64,
    /// Transition batches workers had to publish again (a missing ack).
    pub resent_batches: u64,
    /// The student's final test score.
    pub student: Score,
    /// The teacher's test score.
    pub teacher: Score,
    /// The run directory.
    pub dir: std::path::PathBuf,
}

/// What the recorder tells whoever watches the run.
#[derive(Clone, Copy, Debug)]
pub enum Progress<'a> {
    /// Env steps the learner has stored so far, of the total.
    Steps(u64, u64),
    /// A line worth printing (an evaluation, the final scores).
    Line(&'a str),
}

/// Scores `act(obs, out)` (one env at a time) on held-out episodes.
fn evaluate(
    cfg: &TrainConfig,
    episodes: u64,
    mut act: impl FnMut(&[f32], &mut [f32]),
) -> Result<Score> {
    let bad = |e: String| ServiceError::InvalidArgument(e);
    match cfg.task {
        Task::Driving => {
            let seeds = 100..100 + episodes.max(1);
            let s = driving::evaluate(
                &DrivingConfig::test(),
                seeds,
                |_, obs, a| act(obs, a),
                || {},
            )
            .map_err(|e| bad(e.to_string()))?;
            Ok(Score::from(&s))
        }
        Task::Pendulum => {
            let mut total = 0.0;
            for ep in 0..episodes.max(1) {
                let mut env = Pendulum::new(1).map_err(|e| bad(e.to_string()))?;
                let mut obs = [0.0f32; 3];
                env.reset(10_000 + ep, &mut obs);
                let mut out = StepBatch::default();
                let (mut unit, mut torque) = ([0.0f32], [0.0f32]);
                for _ in 0..ts2c_sim::pendulum::HORIZON {
                    act(&obs, &mut unit);
                    env.action_space().from_unit(&unit, &mut torque);
                    env.step(&torque, &mut out)
                        .map_err(|e| bad(e.to_string()))?;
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

/// The student's deterministic policy on `episodes` held-out episodes.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] when the policy bytes or the config are bad.
pub fn evaluate_student(cfg: &TrainConfig, policy: &pb::Policy, episodes: u64) -> Result<Score> {
    let actor = crate::worker::decode_policy(policy)?;
    let mut cache = PolicyCache::default();
    evaluate(cfg, episodes, |obs, a| {
        actor.deterministic(obs, 1, &mut cache, a)
    })
}

/// The run's teacher on the final evaluation's episodes.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for an unknown teacher.
pub fn evaluate_teacher(cfg: &TrainConfig) -> Result<Score> {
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

/// Runs `f` on a blocking thread (evaluations take seconds of CPU).
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T> + Send + 'static) -> Result<T> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ServiceError::Transport(format!("evaluation thread: {e}")))?
}

/// Metrics samples queued while the recorder evaluates.
const METRICS_QUEUE: usize = 16_384;

/// How long the recorder waits, once the learner has finished, for workers' final counters.
const WORKERS_DONE_WAIT: Duration = Duration::from_secs(10);

/// Records and evaluates run `cfg` until the learner reports it finished, then
/// scores the student and the teacher and writes the report. With `resume`,
/// rows already in `metrics.csv` are kept and new ones appended.
///
/// # Errors
/// I/O errors as [`ServiceError::Transport`]; [`ServiceError::Unavailable`]
/// when the learner's policy cannot be fetched.
///
/// # Cancel safety
/// Cancelling stops recording; what was written stays (rows are flushed as they come).
pub async fn run_recorder(
    session: &zenoh::Session,
    cfg: &TrainConfig,
    resume: bool,
    mut progress: impl FnMut(Progress<'_>),
) -> Result<RunReport> {
    let start = Instant::now();
    let keys = Keys::new(&cfg.name);
    let dir = cfg.run_dir();
    std::fs::create_dir_all(dir.join("checkpoints")).map_err(|e| io_err(&dir, e))?;
    let resolved =
        toml::to_string_pretty(cfg).map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
    std::fs::write(dir.join("config.toml"), resolved).map_err(|e| io_err(&dir, e))?;
    // Deep enough that publishers never wait while an evaluation runs.
    let metrics = bus::subscribe_all(session, &keys.metrics(), METRICS_QUEUE).await?;
    let status = bus::subscribe_latest(session, &keys.learner_status()).await?;

    let csv_path = dir.join("metrics.csv");
    let mut rows: Vec<Row> = if resume {
        read_rows(&csv_path)
    } else {
        Vec::new()
    };
    let mut csv = if rows.is_empty() {
        let mut f = std::fs::File::create(&csv_path).map_err(|e| io_err(&csv_path, e))?;
        writeln!(f, "{CSV_HEADER}").map_err(|e| io_err(&csv_path, e))?;
        f
    } else {
        std::fs::OpenOptions::new()
            .append(true)
            .open(&csv_path)
            .map_err(|e| io_err(&csv_path, e))?
    };
    let mut episodes: Vec<EpisodeStats> = Vec::new();
    let mut workers: BTreeMap<String, WorkerCounters> = BTreeMap::new();
    // Steady-state speed: the workers' counters after warmup, first and latest.
    let mut after_warmup_since: Option<(Instant, u64)> = None;
    let mut after_warmup_last = (Instant::now(), 0u64);
    let mut next_eval = cfg.eval_every;
    while next_eval <= rows.last().map_or(0, |r| r.step) {
        next_eval += cfg.eval_every;
    }
    let mut last = pb::LearnerStats::default();
    let mut finished_at: Option<Instant> = None;
    loop {
        let waiting_for_workers = finished_at.is_some_and(|t| {
            t.elapsed() < WORKERS_DONE_WAIT
                && workers.values().filter(|w| w.done).count() < cfg.workers
        });
        if finished_at.is_some() && !waiting_for_workers {
            break;
        }
        tokio::select! {
            () = tokio::time::sleep(Duration::from_millis(200)), if finished_at.is_some() => {}
            sample = metrics.recv_async() => {
                let Ok(sample) = sample else { break };
                let m: pb::Metrics = match bus::decode(&sample, "Metrics") {
                    Ok(m) => m,
                    Err(e) => {
                        tracing::warn!(error = %e, "ignoring a metrics sample");
                        continue;
                    }
                };
                match m.kind.as_str() {
                    "episode" => {
                        let v = |k: &str| m.values.get(k).copied().unwrap_or(0.0);
                        episodes.push(EpisodeStats {
                            reward: v("reward"),
                            cost: v("cost"),
                            length: v("length") as u64,
                            takeover_rate: v("takeover_rate"),
                        });
                    }
                    "worker" => {
                        let c = WorkerCounters::from_metrics(&m);
                        workers.insert(m.source.clone(), c);
                        let after: u64 = workers.values().map(|w| w.steps_after_warmup).sum();
                        if after > 0 {
                            let now = Instant::now();
                            after_warmup_since.get_or_insert((now, after));
                            after_warmup_last = (now, after);
                        }
                    }
                    _ => {}
                }
            }
            sample = status.recv_async() => {
                let Ok(sample) = sample else { break };
                let Ok(stats) = bus::decode::<pb::LearnerStats>(&sample, "LearnerStats") else { continue };
                progress(Progress::Steps(stats.env_steps.min(cfg.expected_steps()), cfg.expected_steps()));
                // Rows every eval_every steps while training, and one with the final policy.
                let due = (stats.env_steps >= next_eval && stats.env_steps < cfg.expected_steps())
                    || (stats.finished && finished_at.is_none());
                if due && stats.env_steps > rows.last().map_or(0, |r| r.step) {
                    while next_eval <= stats.env_steps {
                        next_eval += cfg.eval_every;
                    }
                    let row = evaluate_row(session, &keys, cfg, &stats, &episodes).await?;
                    append_row(&mut csv, &csv_path, &row)?;
                    rows.push(row);
                    write_plots(&dir, &rows)?;
                    let line = format!(
                        "step {}/{}  test reward {:.1}  success {:.2}  cost {:.2}  takeover {:.3}  updates {}  {:.0}s",
                        row.step, cfg.total_steps, row.test.reward, row.test.success, row.test.cost,
                        row.takeover_rate, stats.updates, start.elapsed().as_secs_f64()
                    );
                    progress(Progress::Line(&line));
                }
                if stats.finished && finished_at.is_none() {
                    finished_at = Some(Instant::now());
                }
                last = stats;
            }
        }
    }
    if finished_at.is_none() {
        return Err(ServiceError::Unavailable(
            "the run's subscriptions closed before the learner finished".into(),
        ));
    }
    let policy = bus::fetch_policy(session, &keys).await?;
    std::fs::write(
        dir.join("checkpoints").join("policy.safetensors"),
        &policy.safetensors,
    )
    .map_err(|e| io_err(&dir, e))?;
    let (student, teacher) = {
        let (c1, c2, p) = (cfg.clone(), cfg.clone(), policy.clone());
        let student = blocking(move || evaluate_student(&c1, &p, c1.final_eval_episodes));
        let teacher = blocking(move || evaluate_teacher(&c2));
        let (s, t) = tokio::join!(student, teacher);
        (s?, t?)
    };
    let after: u64 = workers.values().map(|w| w.steps_after_warmup).sum();
    let takeovers: u64 = workers.values().map(|w| w.takeovers_after_warmup).sum();
    let steps_per_s_after_warmup = after_warmup_since.map_or(0.0, |(t0, s0)| {
        let (t1, s1) = after_warmup_last;
        let secs = t1.duration_since(t0).as_secs_f64();
        if secs > 0.0 {
            s1.saturating_sub(s0) as f64 / secs
        } else {
            0.0
        }
    });
    let report = RunReport {
        env_steps: last.env_steps,
        updates: last.updates,
        wall_s: start.elapsed().as_secs_f64(),
        steps_per_s_after_warmup,
        takeover_rate: if after > 0 {
            takeovers as f64 / after as f64
        } else {
            0.0
        },
        train_cost: episodes.iter().map(|e| e.cost).sum(),
        penalised_transitions: last.takeover_next,
        policy_version: policy.version,
        ensemble_updates: workers
            .values()
            .map(|w| w.ensemble_updates)
            .max()
            .unwrap_or(0),
        worker_policy_version: workers
            .values()
            .map(|w| w.policy_version)
            .min()
            .unwrap_or(0),
        resent_batches: workers.values().map(|w| w.resent).sum(),
        student,
        teacher,
        dir: dir.clone(),
    };
    write_report(&dir, cfg, &report)?;
    let line = format!(
        "final ({} episodes): student reward {:.1} success {:.2} cost {:.2} | teacher reward {:.1} success {:.2} cost {:.2}",
        cfg.final_eval_episodes,
        student.reward,
        student.success,
        student.cost,
        teacher.reward,
        teacher.success,
        teacher.cost
    );
    progress(Progress::Line(&line));
    Ok(report)
}

/// Tests the learner's current policy and summarises the last 20 training episodes.
async fn evaluate_row(
    session: &zenoh::Session,
    keys: &Keys,
    cfg: &TrainConfig,
    stats: &pb::LearnerStats,
    episodes: &[EpisodeStats],
) -> Result<Row> {
    let policy = bus::fetch_policy(session, keys).await?;
    let c = cfg.clone();
    let test = blocking(move || evaluate_student(&c, &policy, c.eval_episodes)).await?;
    let recent = &episodes[episodes.len().saturating_sub(20)..];
    let k = recent.len().max(1) as f64;
    Ok(Row {
        step: stats.env_steps,
        train_reward: recent.iter().map(|e| e.reward).sum::<f64>() / k,
        train_cost: recent.iter().map(|e| e.cost).sum::<f64>() / k,
        takeover_rate: recent.iter().map(|e| e.takeover_rate).sum::<f64>() / k,
        test,
        alpha: stats.alpha,
        critic_loss: stats.critic_loss,
        actor_loss: stats.actor_loss,
    })
}

/// The rows of an existing `metrics.csv` (none when it is missing or not ours).
fn read_rows(path: &Path) -> Vec<Row> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    let mut lines = text.lines();
    if lines.next() != Some(CSV_HEADER) {
        return Vec::new();
    }
    lines
        .filter_map(|l| {
            let v: Vec<f64> = l
                .split(',')
                .map(str::parse)
                .collect::<std::result::Result<_, _>>()
                .ok()?;
            (v.len() == 10).then(|| Row {
                step: v[0] as u64,
                train_reward: v[1],
                train_cost: v[2],
                takeover_rate: v[3],
                test: Score {
                    reward: v[4],
                    success: v[5],
                    cost: v[6],
                },
                alpha: v[7],
                critic_loss: v[8],
                actor_loss: v[9],
            })
        })
        .collect()
}

fn append_row(csv: &mut std::fs::File, path: &Path, row: &Row) -> Result<()> {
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
    .and_then(|()| csv.flush())
    .map_err(|e| io_err(path, e))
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
         policy: `checkpoints/policy.safetensors`; learner checkpoint: `checkpoints/learner/`.\n\n\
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
