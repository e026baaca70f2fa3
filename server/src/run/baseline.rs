//! The methods without a guard, run in this process and written to a run
//! directory like a guarded run's (`config.toml`, `metrics.csv`, plots,
//! `report.md`, `checkpoints/policy.safetensors`), so the paper's comparisons
//! read every method the same way:
//!
//! - `ppo`: PPO alone on the task for `total_steps` (resumable from
//!   `checkpoints/ppo.safetensors`, written at each evaluation);
//! - `bc`: behaviour cloning of the run's teacher, from the demonstrations it
//!   gives while it drives `total_steps` training steps; at each evaluation the
//!   clone has trained `bc.epochs` passes over every demonstration so far;
//! - `teacher`: the teacher alone drives `total_steps` training steps (its
//!   training reward and cost), its test score is every row's.
//!
//! Each stops at its next evaluation when `stop` is set.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use ts2c_core::bc::Bc;
use ts2c_core::{PolicyCache, SquashedGaussian};
use ts2c_sim::StepBatch;
use ts2c_sim::train_ppo::PpoRun;

use super::config::{Method, TrainConfig};
use super::evaluate::{self, Actor};
use super::recorder::{Progress, check_fresh_run_dir, evaluate_teacher};
use super::report::{self, Row, RunReport};
use crate::error::{Result, ServiceError};
use crate::roles::task::{HostedTeacher, Score};
use crate::roles::worker::{DecisionCounts, WorkerEnv};

/// Training episodes a row's train reward and cost average over (as a guarded run's).
const RECENT_EPISODES: usize = 20;

fn failed(what: &str, e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Internal(format!("{what}: {e}"))
}

/// Runs `cfg.method` (not `guarded`) to the end, or until `stop` is set.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for a bad config, an occupied run directory
/// (without `resume`) or a guarded method; [`ServiceError::Unavailable`] when
/// stopped; training and evaluation errors.
pub fn train_unguarded(
    cfg: &TrainConfig,
    resume: bool,
    stop: &AtomicBool,
    progress: &mut impl FnMut(Progress<'_>),
) -> Result<RunReport> {
    cfg.validate()?;
    if cfg.method == Method::Guarded {
        return Err(ServiceError::InvalidArgument(
            "the guarded method runs the roles: `ts2c_server::run::train`".into(),
        ));
    }
    let mut run = RunDir::open(cfg, resume)?;
    if matches!(cfg.method, Method::Bc | Method::Teacher) && !run.rows.is_empty() {
        return Err(ServiceError::InvalidArgument(format!(
            "{}: a {} run keeps no demonstrations to resume from; move it away and start afresh",
            run.dir.display(),
            cfg.method.name()
        )));
    }
    match cfg.method {
        Method::Ppo => train_ppo(cfg, &mut run, stop, progress)?,
        Method::Bc => train_bc(cfg, &mut run, stop, progress)?,
        Method::Teacher => drive_teacher(cfg, &mut run, stop, progress)?,
        Method::Guarded => unreachable!("refused above"),
    }
    run.finish(cfg, progress)
}

/// The run directory being written, with the rows so far.
struct RunDir {
    dir: PathBuf,
    csv_path: PathBuf,
    csv: std::fs::File,
    rows: Vec<Row>,
    start: Instant,
    /// The policy the final evaluation scores (none for the teacher alone).
    policy: Option<SquashedGaussian<f32>>,
    episodes: u64,
    train_cost_total: f64,
    updates: u64,
}

impl RunDir {
    fn open(cfg: &TrainConfig, resume: bool) -> Result<Self> {
        let dir = cfg.run_dir();
        // The learner's directory, so that a guarded run of the same name excludes it too.
        super::dir_lock::hold(&cfg.learner_checkpoint_dir(), "trainer")?;
        if !resume {
            check_fresh_run_dir(&dir)?;
        }
        let (csv_path, csv, rows) = report::open_run_dir(cfg, resume)?;
        Ok(Self {
            dir,
            csv_path,
            csv,
            rows,
            start: Instant::now(),
            policy: None,
            episodes: 0,
            train_cost_total: 0.0,
            updates: 0,
        })
    }

    fn last_step(&self) -> u64 {
        self.rows.last().map_or(0, |r| r.step)
    }

    /// Appends an evaluation row and says so.
    fn row(&mut self, row: Row, progress: &mut dyn FnMut(Progress<'_>)) -> Result<()> {
        report::append_row(&mut self.csv, &self.csv_path, &row)?;
        progress(Progress::Line(&format!(
            "step {}  test reward {:.1}  success {:.2}  cost {:.2}  train reward {:.1}  cost {:.2}  {:.0}s",
            row.step,
            row.test.reward,
            row.test.success,
            row.test.cost,
            row.train_reward,
            row.train_cost,
            self.start.elapsed().as_secs_f64()
        )));
        self.rows.push(row);
        Ok(())
    }

    /// The row of an evaluation while the teacher drives (BC and the teacher alone).
    fn teacher_row(
        &mut self,
        at: Stretch<'_>,
        test: Score,
        progress: &mut dyn FnMut(Progress<'_>),
    ) -> Result<()> {
        let (train_reward, train_cost) = at.episodes.recent_means();
        self.episodes = at.episodes.finished;
        self.train_cost_total = at.episodes.cost_total;
        let row = Row {
            step: at.step,
            train_reward,
            train_cost,
            episode_takeover_rate: 1.0,
            test,
            cost_after_warmup: at.episodes.cost_total,
            decisions: DecisionCounts {
                always: at.step,
                ..DecisionCounts::default()
            },
            ..Row::default()
        };
        self.row(row, progress)
    }

    /// Saves the policy, scores it and the teacher, writes plots and `report.md`.
    fn finish(
        self,
        cfg: &TrainConfig,
        progress: &mut impl FnMut(Progress<'_>),
    ) -> Result<RunReport> {
        let teacher = evaluate_teacher(cfg)?;
        let student = match &self.policy {
            Some(p) => {
                let path = self.dir.join("checkpoints").join("policy.safetensors");
                p.save(&path)?;
                score(cfg, p, cfg.final_eval_episodes)?
            }
            None => teacher,
        };
        report::write_plots(&self.dir, cfg, &self.rows)?;
        let steps = self.last_step();
        let r = RunReport {
            env_steps: steps,
            updates: self.updates,
            wall_s: self.start.elapsed().as_secs_f64(),
            steps_per_s_after_warmup: 0.0,
            takeover_rate_after_warmup: if cfg.method == Method::Teacher {
                1.0
            } else {
                0.0
            },
            train_cost: self.train_cost_total,
            train_cost_warmup: 0.0,
            train_cost_after_warmup: self.train_cost_total,
            decisions: self.rows.last().map(|r| r.decisions).unwrap_or_default(),
            penalised_transitions: 0,
            takeover_starts: 0,
            human_actions: 0,
            human_takeovers: 0,
            episodes: self.episodes,
            egpo_lambda: 0.0,
            policy_version: 0,
            ensemble_updates: 0,
            eps1: 0.0,
            eps2: 0.0,
            worker_policy_version: 0,
            resent_batches: 0,
            student,
            teacher,
            dir: self.dir.clone(),
        };
        report::write_unguarded_report(&self.dir, cfg, &r)?;
        report::write_report_json(&self.dir, &r)?;
        progress(Progress::Line(&report::final_line(
            cfg,
            cfg.method.name(),
            &r,
        )));
        Ok(r)
    }
}

/// Scores `policy` (deterministically) on the first `episodes` held-out episodes.
fn score(cfg: &TrainConfig, policy: &SquashedGaussian<f32>, episodes: u64) -> Result<Score> {
    let seeds = evaluate::test_seeds(cfg.task, episodes);
    let s = evaluate::evaluate(cfg.task, &Actor::Policy(policy), seeds, None)?;
    Ok(Score::from(&s))
}

/// The step of the first evaluation after `step`.
fn next_eval(cfg: &TrainConfig, step: u64) -> u64 {
    (step / cfg.eval_every + 1) * cfg.eval_every
}

fn train_ppo(
    cfg: &TrainConfig,
    run: &mut RunDir,
    stop: &AtomicBool,
    progress: &mut impl FnMut(Progress<'_>),
) -> Result<()> {
    let mut envs = cfg.training_envs()?;
    let state = cfg.ppo_checkpoint();
    if !run.rows.is_empty() && !state.exists() {
        return Err(ServiceError::InvalidArgument(format!(
            "{} holds rows but no {}: nothing to resume from",
            run.dir.display(),
            state.display()
        )));
    }
    let mut ppo = if !run.rows.is_empty() {
        let ppo = PpoRun::load(envs.env(), cfg.ppo.clone(), &state)
            .map_err(|e| failed(&format!("resuming {}", state.display()), e))?;
        progress(Progress::Line(&format!(
            "resuming PPO at step {}",
            ppo.steps()
        )));
        ppo
    } else {
        PpoRun::new(envs.env(), cfg.ppo.clone(), cfg.seed).map_err(|e| failed("ppo", e))?
    };
    // A stop between a row and the state it follows repeats that stretch, never loses a row.
    let mut due = next_eval(cfg, run.last_step().max(ppo.steps()));
    while ppo.steps() < cfg.total_steps {
        let stats = ppo
            .rollout_and_update(envs.env())
            .map_err(|e| failed("ppo", e))?;
        progress(Progress::Steps(stats.steps, cfg.total_steps));
        if stats.steps >= due || stats.steps >= cfg.total_steps {
            due = next_eval(cfg, stats.steps);
            let policy = ppo.policy().map_err(|e| failed("ppo policy", e))?;
            let row = Row {
                step: stats.steps,
                train_reward: stats.train_return,
                train_cost: stats.train_cost,
                test: score(cfg, &policy, cfg.eval_episodes)?,
                cost_after_warmup: stats.train_cost_total,
                decisions: DecisionCounts {
                    student: stats.steps,
                    ..DecisionCounts::default()
                },
                ..Row::default()
            };
            run.row(row, progress)?;
            ppo.save(&state)
                .map_err(|e| failed(&format!("writing {}", state.display()), e))?;
            run.episodes = stats.episodes;
            run.train_cost_total = stats.train_cost_total;
            if stop.load(Ordering::Relaxed) {
                return Err(stopped(&state));
            }
        }
    }
    // Gradient steps: n_epochs passes of minibatches over each rollout.
    let rollout = cfg.ppo.n_steps * cfg.num_envs;
    let per_rollout = cfg.ppo.n_epochs as u64 * rollout.div_ceil(cfg.ppo.batch_size) as u64;
    run.updates = ppo.steps() / rollout as u64 * per_rollout;
    run.policy = Some(ppo.policy().map_err(|e| failed("ppo policy", e))?);
    Ok(())
}

fn stopped(state: &Path) -> ServiceError {
    ServiceError::Unavailable(format!(
        "interrupted; resume with --resume (state in {})",
        state.display()
    ))
}

/// The run's teacher acting on a batch of training envs: a rule teacher reads
/// its scenes, a hosted one (a policy file, the Pendulum controller) the
/// observations; a policy teacher samples when `teacher_stochastic`.
struct TeacherAtEnvs {
    hosted: Option<HostedTeacher>,
    cache: PolicyCache<f32>,
}

impl TeacherAtEnvs {
    fn new(cfg: &TrainConfig) -> Result<Self> {
        Ok(Self {
            hosted: cfg
                .task
                .hosted_teacher(&cfg.teacher, cfg.teacher_stochastic, cfg.dims())?,
            cache: PolicyCache::default(),
        })
    }

    fn act(
        &mut self,
        envs: &mut WorkerEnv,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
        out: &mut Vec<f32>,
    ) -> Result<()> {
        if envs.teacher_actions(out) {
            return Ok(());
        }
        let Some(t) = &self.hosted else {
            return Err(ServiceError::InvalidArgument(
                "the teacher acts neither on the scenes nor on observations".into(),
            ));
        };
        let (od, ad) = t.dims();
        let n = obs.len() / od;
        out.resize(n * ad, 0.0);
        t.act(obs, n, &mut self.cache, rng, out);
        Ok(())
    }
}

/// Training episodes in progress and the recent finished ones.
struct Episodes {
    running: Vec<(f64, f64)>,
    recent: std::collections::VecDeque<(f64, f64)>,
    finished: u64,
    cost_total: f64,
}

impl Episodes {
    fn new(n: usize) -> Self {
        Self {
            running: vec![(0.0, 0.0); n],
            recent: std::collections::VecDeque::new(),
            finished: 0,
            cost_total: 0.0,
        }
    }

    /// Adds one step of every env; returns which envs ended an episode.
    fn step(&mut self, out: &StepBatch) -> Vec<bool> {
        let mut ended = vec![false; self.running.len()];
        for (i, ep) in self.running.iter_mut().enumerate() {
            ep.0 += f64::from(out.reward[i]);
            ep.1 += f64::from(out.cost[i]);
            if out.terminated[i] || out.truncated[i] {
                ended[i] = true;
                self.finished += 1;
                self.cost_total += ep.1;
                self.recent.push_back(*ep);
                if self.recent.len() > RECENT_EPISODES {
                    self.recent.pop_front();
                }
                *ep = (0.0, 0.0);
            }
        }
        ended
    }

    fn recent_means(&self) -> (f64, f64) {
        let n = self.recent.len().max(1) as f64;
        (
            self.recent.iter().map(|e| e.0).sum::<f64>() / n,
            self.recent.iter().map(|e| e.1).sum::<f64>() / n,
        )
    }
}

/// What [`drive_with_teacher`] hands over at each evaluation step.
struct Stretch<'a> {
    /// Env steps so far.
    step: u64,
    /// Observations since the last evaluation, `[rows, obs_dim]`.
    obs: &'a [f32],
    /// The teacher's actions at them, `[rows, act_dim]`.
    actions: &'a [f32],
    /// The training episodes so far.
    episodes: &'a Episodes,
}

/// Drives the training envs with the teacher for `total_steps`, executing its
/// actions plus `N(0, noise^2)`; at each evaluation step and at the end calls
/// `at_eval` with the demonstrations since the last call.
///
/// # Errors
/// [`ServiceError::Unavailable`] when `at_eval` returns false before the end
/// (a stop: these runs keep no demonstrations to resume from).
fn drive_with_teacher(
    cfg: &TrainConfig,
    noise: f64,
    mut at_eval: impl FnMut(Stretch<'_>, &mut dyn FnMut(Progress<'_>)) -> Result<bool>,
    progress: &mut impl FnMut(Progress<'_>),
) -> Result<()> {
    let mut envs = cfg.training_envs()?;
    let mut teacher = TeacherAtEnvs::new(cfg)?;
    let n = cfg.num_envs;
    let (od, ad) = cfg.dims();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xdeb0);
    let jitter = Normal::new(0.0, noise.max(0.0))
        .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
    let space = envs.env().action_space().clone();
    let mut obs = vec![0.0; n * od];
    envs.env().reset(cfg.seed, &mut obs);
    let (mut demo_obs, mut demo_act) = (Vec::new(), Vec::new());
    let mut label = Vec::new();
    let (mut executed, mut scaled) = (vec![0.0; n * ad], vec![0.0; n * ad]);
    let mut out = StepBatch::default();
    let mut episodes = Episodes::new(n);
    let (mut steps, mut due) = (0, next_eval(cfg, 0));
    while steps < cfg.total_steps {
        teacher.act(&mut envs, &obs, &mut rng, &mut label)?;
        for (e, l) in executed.iter_mut().zip(&label) {
            *e = (l + jitter.sample(&mut rng) as f32).clamp(-1.0, 1.0);
        }
        demo_obs.extend_from_slice(&obs);
        demo_act.extend_from_slice(&label);
        space.from_unit(&executed, &mut scaled);
        envs.env()
            .step(&scaled, &mut out)
            .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
        for (i, ended) in episodes.step(&out).into_iter().enumerate() {
            if ended {
                envs.episode_started(i);
            }
        }
        obs.copy_from_slice(&out.obs);
        steps += n as u64;
        progress(Progress::Steps(steps, cfg.total_steps));
        if steps >= due || steps >= cfg.total_steps {
            due = next_eval(cfg, steps);
            let stretch = Stretch {
                step: steps,
                obs: &demo_obs,
                actions: &demo_act,
                episodes: &episodes,
            };
            let go_on = at_eval(stretch, progress)?;
            demo_obs.clear();
            demo_act.clear();
            if !go_on && steps < cfg.total_steps {
                return Err(ServiceError::Unavailable(format!(
                    "interrupted at step {steps}; a {} run cannot resume, start it afresh",
                    cfg.method.name()
                )));
            }
        }
    }
    Ok(())
}

fn train_bc(
    cfg: &TrainConfig,
    run: &mut RunDir,
    stop: &AtomicBool,
    progress: &mut impl FnMut(Progress<'_>),
) -> Result<()> {
    let (od, ad) = cfg.dims();
    let mut clone: Bc<f32> = Bc::new(od, ad, cfg.bc.clone(), cfg.seed)?;
    let (mut all_obs, mut all_act) = (Vec::new(), Vec::new());
    let mut shuffle = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xbc);
    drive_with_teacher(
        cfg,
        0.0,
        |at, progress| {
            all_obs.extend_from_slice(at.obs);
            all_act.extend_from_slice(at.actions);
            run.updates += fit(&mut clone, &all_obs, &all_act, &mut shuffle)?.0;
            let test = score(cfg, &clone.actor, cfg.eval_episodes)?;
            run.teacher_row(at, test, progress)?;
            Ok(!stop.load(Ordering::Relaxed))
        },
        progress,
    )?;
    run.policy = Some(clone.actor);
    Ok(())
}

/// The teacher's demonstrations over `cfg.total_steps` training steps of
/// `cfg.num_envs` envs, executing its actions plus `N(0, noise^2)` (DART, Laskey
/// et al. 2017: the clone sees states off the teacher's path) and recording the
/// clean ones: observations `[rows, obs_dim]` and actions `[rows, act_dim]`.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for an unknown teacher or a bad noise.
pub fn demonstrations(cfg: &TrainConfig, noise: f64) -> Result<(Vec<f32>, Vec<f32>)> {
    let (mut obs, mut act) = (Vec::new(), Vec::new());
    drive_with_teacher(
        cfg,
        noise,
        |at, _| {
            obs.extend_from_slice(at.obs);
            act.extend_from_slice(at.actions);
            Ok(true)
        },
        &mut |_| {},
    )?;
    Ok((obs, act))
}

/// `epochs` passes of shuffled minibatches over the demonstrations; returns
/// the steps taken and the last minibatch's negative log-likelihood.
///
/// # Errors
/// [`ServiceError::Core`] on demonstrations of other dimensions.
pub fn fit(
    clone: &mut Bc<f32>,
    obs: &[f32],
    act: &[f32],
    shuffle: &mut ChaCha8Rng,
) -> Result<(u64, f64)> {
    let (od, ad) = (clone.actor.obs_dim(), clone.actor.act_dim());
    let mut order: Vec<usize> = (0..act.len() / ad).collect();
    let (mut mb_obs, mut mb_act) = (Vec::new(), Vec::new());
    let (mut steps, mut nll) = (0, 0.0);
    for _ in 0..clone.config.epochs {
        rand::seq::SliceRandom::shuffle(order.as_mut_slice(), shuffle);
        for chunk in order.chunks(clone.config.batch_size) {
            mb_obs.clear();
            mb_act.clear();
            for &r in chunk {
                mb_obs.extend_from_slice(&obs[r * od..(r + 1) * od]);
                mb_act.extend_from_slice(&act[r * ad..(r + 1) * ad]);
            }
            nll = clone.step(&mb_obs, &mb_act, chunk.len())?;
            steps += 1;
        }
    }
    Ok((steps, nll))
}

fn drive_teacher(
    cfg: &TrainConfig,
    run: &mut RunDir,
    stop: &AtomicBool,
    progress: &mut impl FnMut(Progress<'_>),
) -> Result<()> {
    let test = evaluate_teacher(&TrainConfig {
        final_eval_episodes: cfg.eval_episodes,
        ..cfg.clone()
    })?;
    drive_with_teacher(
        cfg,
        0.0,
        |at, progress| {
            run.teacher_row(at, test, progress)?;
            Ok(!stop.load(Ordering::Relaxed))
        },
        progress,
    )
}
