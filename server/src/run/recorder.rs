//! The recorder and evaluator of a run: listens to `ts2c/<run>/metrics` and
//! the learner's status, tests the current student on held-out episodes every
//! `eval_every` steps (publishing each test as an "eval" metric), and writes
//! `runs/<name>/` (resolved config, `metrics.csv`, plots, the final policy and
//! `report.md`).
//!
//! A remote task's envs are its clients': there the recorder asks for each
//! evaluation on `ts2c/<run>/eval` (every `Env.Run` answer carries it), and
//! the test episodes the clients' test and teacher sessions report make the row.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use ts2c_proto::v1 as pb;

use super::config::TrainConfig;
use super::evaluate::{self, Actor};
use super::report::{self, Row, RunReport};
use crate::error::{Result, ServiceError};
use crate::roles::task::{Score, Task};
use crate::roles::worker::{EpisodeStats, WorkerCounters};
use crate::service::EvalDue;
use crate::wire;
use crate::zenoh::Keys;
use crate::zenoh::pubsub::{
    AllSubscriber, LatestSubscriber, decode, fetch_policy, publish, subscribe_all, subscribe_latest,
};

/// What the recorder tells whoever watches the run.
#[derive(Clone, Copy, Debug)]
pub enum Progress<'a> {
    /// Env steps the learner has stored so far, of the total.
    Steps(u64, u64),
    /// A line worth printing (an evaluation, the final scores).
    Line(&'a str),
}

/// Metrics samples queued while the recorder evaluates.
const METRICS_QUEUE: usize = 16_384;
/// How long the recorder waits, once the learner has finished, for workers' final counters.
const WORKERS_DONE_WAIT: Duration = Duration::from_secs(10);
/// Training episodes a row summarises.
const RECENT_EPISODES: usize = 20;
/// The `source` of the recorder's metrics.
const SOURCE: &str = "recorder";

/// Scores the student's policy `policy` (deterministic) on `episodes` held-out episodes.
///
/// # Errors
/// [`ServiceError::Core`] when the bytes hold no policy; evaluation errors.
pub fn evaluate_student(cfg: &TrainConfig, policy: &pb::Policy, episodes: u64) -> Result<Score> {
    let actor = wire::status::decode_policy(policy)?;
    let seeds = evaluate::test_seeds(cfg.task, episodes);
    let s = evaluate::evaluate(cfg.task, &Actor::Policy(&actor), seeds, None)?;
    Ok(Score::from(&s))
}

/// Scores the run's teacher (deterministically, a policy teacher too) on the
/// final evaluation's episodes.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] for an unknown teacher.
pub fn evaluate_teacher(cfg: &TrainConfig) -> Result<Score> {
    let seeds = evaluate::test_seeds(cfg.task, cfg.final_eval_episodes);
    let policy = cfg.task.teacher_policy(&cfg.teacher, cfg.dims())?;
    let actor = match &policy {
        Some(p) => Actor::Policy(p),
        None => Actor::Teacher(&cfg.teacher),
    };
    let s = evaluate::evaluate(cfg.task, &actor, seeds, None)?;
    Ok(Score::from(&s))
}

/// Runs `f` on a blocking thread (evaluations take seconds of CPU).
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T> + Send + 'static) -> Result<T> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ServiceError::Internal(format!("evaluation thread: {e}")))?
}

/// Records and evaluates run `cfg` until the learner reports it finished, then
/// scores the student and the teacher and writes the report. With `resume`,
/// rows already in `metrics.csv` are kept and new ones appended.
///
/// # Errors
/// I/O errors; a `metrics.csv` that is not ours when resuming;
/// [`ServiceError::Unavailable`] when the learner's policy cannot be fetched.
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
    let mut recorder = Recorder::open(session, cfg, resume).await?;
    recorder.record(start, &mut progress).await?;
    recorder.finish(start, &mut progress).await
}

/// Steady-state speed: the workers' summed steps after warmup, first and latest seen.
#[derive(Default)]
struct AfterWarmupSpeed {
    first: Option<(Instant, u64)>,
    last: Option<(Instant, u64)>,
}

impl AfterWarmupSpeed {
    fn see(&mut self, steps: u64) {
        if steps > 0 {
            let now = Instant::now();
            self.first.get_or_insert((now, steps));
            self.last = Some((now, steps));
        }
    }

    fn steps_per_s(&self) -> f64 {
        let (Some((t0, s0)), Some((t1, s1))) = (self.first, self.last) else {
            return 0.0;
        };
        let secs = t1.duration_since(t0).as_secs_f64();
        if secs > 0.0 {
            s1.saturating_sub(s0) as f64 / secs
        } else {
            0.0
        }
    }
}

/// An evaluation a remote task's recorder waits for, and the test episodes in so far.
struct PendingEval {
    due: EvalDue,
    stats: pb::LearnerStats,
    student: Vec<EpisodeStats>,
    teacher: Vec<EpisodeStats>,
    asked_at: Instant,
    /// When it was asked first or last counted an episode.
    news_at: Instant,
    /// When the wait was last reported.
    warned_at: Option<Instant>,
}

impl PendingEval {
    fn complete(&self) -> bool {
        self.student.len() >= self.due.episodes as usize
            && self.teacher.len() >= self.due.teacher_episodes as usize
    }

    /// What the clients are asked: the evaluation with the episodes counted so
    /// far, so that a client restarted in its middle runs only the rest.
    fn asked(&self) -> EvalDue {
        let counted = |episodes: &[EpisodeStats]| u32::try_from(episodes.len()).unwrap_or(u32::MAX);
        EvalDue {
            episodes_in: counted(&self.student),
            teacher_episodes_in: counted(&self.teacher),
            ..self.due
        }
    }

    /// Says, now and then, that the run waits for this evaluation while none
    /// of its test episodes comes in (clients that run none would otherwise
    /// leave a run waiting in silence).
    fn warn_if_silent(&mut self, stats: &pb::LearnerStats) {
        let silent = self.news_at.elapsed();
        if silent < EVAL_SILENT_WARNING
            || self
                .warned_at
                .is_some_and(|t| t.elapsed() < EVAL_WAIT_REPEAT)
        {
            return;
        }
        self.warned_at = Some(Instant::now());
        let teacher = if self.due.teacher_episodes > 0 {
            format!(
                " and {} of {} of the teacher",
                self.teacher.len(),
                self.due.teacher_episodes
            )
        } else {
            String::new()
        };
        let counted = format!(
            "{} of {} test episodes{teacher} in, none for {} s",
            self.student.len(),
            self.due.episodes,
            silent.as_secs()
        );
        let how = "clients run them with ts2c.evaluate (ts2c.train and ts2c.run do) or a \
                   Session in mode \"test\"";
        if stats.finished {
            tracing::warn!(
                step = self.due.step,
                env_steps = stats.env_steps,
                updates = stats.updates,
                "the learner has finished: its updates stopped at the budget's {}; the run \
                 waits for the remote envs' evaluation at step {}: {counted}; {how}",
                stats.updates,
                self.due.step
            );
        } else {
            tracing::warn!(
                step = self.due.step,
                "the evaluation at step {} waits for the remote envs: {counted}; training \
                 goes on and the row comes once they are in; {how}",
                self.due.step
            );
        }
    }
}

/// A pending remote evaluation none of whose episodes came in for this long is reported.
const EVAL_SILENT_WARNING: Duration = Duration::from_secs(15);
/// How often a silent evaluation is reported again.
const EVAL_WAIT_REPEAT: Duration = Duration::from_secs(60);

/// How often a pending evaluation is asked for again (for env hosts that
/// joined after it was first asked).
const EVAL_REPEAT: Duration = Duration::from_secs(1);

/// The mean of test episodes (no goal to reach: success 0).
fn score_of(episodes: &[EpisodeStats]) -> Score {
    let n = episodes.len().max(1) as f64;
    Score {
        reward: episodes.iter().map(|e| e.reward).sum::<f64>() / n,
        success: 0.0,
        cost: episodes.iter().map(|e| e.cost).sum::<f64>() / n,
    }
}

/// A run being recorded.
struct Recorder<'a> {
    session: &'a zenoh::Session,
    cfg: &'a TrainConfig,
    keys: Keys,
    dir: PathBuf,
    csv_path: PathBuf,
    csv: std::fs::File,
    rows: Vec<Row>,
    metrics: AllSubscriber,
    status: LatestSubscriber,
    episodes: Vec<EpisodeStats>,
    workers: BTreeMap<String, WorkerCounters>,
    speed: AfterWarmupSpeed,
    next_eval: u64,
    last: pb::LearnerStats,
    finished_at: Option<Instant>,
    pending: Option<PendingEval>,
    /// A remote task's final scores (student, teacher), from its clients.
    remote_final: Option<(Score, Score)>,
}

impl<'a> Recorder<'a> {
    /// Writes the resolved config, opens `metrics.csv` and subscribes.
    async fn open(session: &'a zenoh::Session, cfg: &'a TrainConfig, resume: bool) -> Result<Self> {
        let keys = Keys::new(&cfg.name);
        let dir = cfg.run_dir();
        let (csv_path, csv, rows) = report::open_run_dir(cfg, resume)?;
        let last_step = rows.last().map_or(0, |r| r.step);
        Ok(Self {
            // Deep enough that publishers never wait while an evaluation runs.
            metrics: subscribe_all(session, &keys.metrics(), METRICS_QUEUE).await?,
            status: subscribe_latest(session, &keys.learner_status()).await?,
            next_eval: (last_step / cfg.eval_every + 1) * cfg.eval_every,
            session,
            cfg,
            keys,
            dir,
            csv_path,
            csv,
            rows,
            episodes: Vec::new(),
            workers: BTreeMap::new(),
            speed: AfterWarmupSpeed::default(),
            last: pb::LearnerStats::default(),
            finished_at: None,
            pending: None,
            remote_final: None,
        })
    }

    /// Whether the learner finished and every worker reported done (or the wait ran out).
    fn done(&self) -> bool {
        self.finished_at.is_some_and(|t| {
            t.elapsed() >= WORKERS_DONE_WAIT
                || self.workers.values().filter(|w| w.done).count() >= self.cfg.workers
        })
    }

    /// Records metrics and evaluates until the run is [`Recorder::done`].
    async fn record(
        &mut self,
        start: Instant,
        progress: &mut impl FnMut(Progress<'_>),
    ) -> Result<()> {
        while !self.done() {
            tokio::select! {
                () = tokio::time::sleep(Duration::from_millis(200)), if self.finished_at.is_some() => {}
                sample = self.metrics.recv_async() => {
                    let Ok(sample) = sample else { break };
                    let counted = match decode::<pb::Metrics>(&sample, "Metrics") {
                        Ok(m) => self.note(&m),
                        Err(e) => {
                            tracing::warn!(error = %e, "ignoring a metrics sample");
                            false
                        }
                    };
                    if self.pending.as_ref().is_some_and(PendingEval::complete) {
                        self.complete_remote_eval(start, progress).await?;
                    } else if counted {
                        self.ask_pending_eval().await?;
                    }
                }
                sample = self.status.recv_async() => {
                    let Ok(sample) = sample else { break };
                    let Ok(stats) = decode::<pb::LearnerStats>(&sample, "LearnerStats") else { continue };
                    self.on_status(stats, start, progress).await?;
                }
            }
        }
        if self.finished_at.is_none() {
            return Err(ServiceError::Unavailable(
                "the run's subscriptions closed before the learner finished".into(),
            ));
        }
        Ok(())
    }

    /// Takes note of one metrics message (episodes and worker counters); true
    /// when it was a test episode counted for the pending evaluation.
    fn note(&mut self, m: &pb::Metrics) -> bool {
        match m.kind.as_str() {
            wire::metrics::KIND_EPISODE => self.episodes.push(wire::metrics::episode_stats(m)),
            wire::metrics::KIND_TEST_EPISODE => {
                let (e, teacher) = wire::metrics::test_episode_stats(m);
                match &mut self.pending {
                    Some(p) if p.due.step == m.step => {
                        let (got, wanted) = if teacher {
                            (&mut p.teacher, p.due.teacher_episodes)
                        } else {
                            (&mut p.student, p.due.episodes)
                        };
                        if got.len() < wanted as usize {
                            got.push(e);
                            p.news_at = Instant::now();
                            return true;
                        }
                    }
                    _ => tracing::debug!(step = m.step, "a test episode for no pending evaluation"),
                }
            }
            wire::metrics::KIND_WORKER => {
                self.workers
                    .insert(m.source.clone(), wire::metrics::worker_counters(m));
                self.speed
                    .see(self.workers.values().map(|w| w.steps_after_warmup).sum());
            }
            _ => {}
        }
        false
    }

    /// Asks the clients for the pending evaluation, with the episodes counted so far.
    async fn ask_pending_eval(&mut self) -> Result<()> {
        if let Some(p) = &mut self.pending {
            p.asked_at = Instant::now();
            let msg = wire::env::eval_due(&p.asked());
            publish(self.session, &self.keys.eval(), &msg).await?;
        }
        Ok(())
    }

    /// Shows progress; evaluates every `eval_every` steps and once with the final policy.
    async fn on_status(
        &mut self,
        stats: pb::LearnerStats,
        start: Instant,
        progress: &mut impl FnMut(Progress<'_>),
    ) -> Result<()> {
        let expected = self.cfg.expected_steps();
        progress(Progress::Steps(stats.env_steps.min(expected), expected));
        let finishing = stats.finished && self.finished_at.is_none();
        let due = (stats.env_steps >= self.next_eval && stats.env_steps < expected) || finishing;
        if self.cfg.task == Task::Remote {
            return self.on_remote_status(stats, due, progress).await;
        }
        if due && stats.env_steps > self.rows.last().map_or(0, |r| r.step) {
            self.schedule_next_eval(stats.env_steps);
            let policy = fetch_policy(self.session, &self.keys).await?;
            let c = self.cfg.clone();
            let test = blocking(move || evaluate_student(&c, &policy, c.eval_episodes)).await?;
            self.add_row(&stats, test, start, progress).await?;
        }
        if finishing {
            self.finished_at = Some(Instant::now());
        }
        self.last = stats;
        Ok(())
    }

    /// The next evaluation: the first multiple of `eval_every` past `step`.
    fn schedule_next_eval(&mut self, step: u64) {
        while self.next_eval <= step {
            self.next_eval += self.cfg.eval_every;
        }
    }

    /// A remote task's status: asks the clients for an evaluation when one is
    /// due (and none is pending), again every [`EVAL_REPEAT`] while it is.
    async fn on_remote_status(
        &mut self,
        stats: pb::LearnerStats,
        due: bool,
        progress: &mut impl FnMut(Progress<'_>),
    ) -> Result<()> {
        let last_row = self.rows.last().map_or(0, |r| r.step);
        let wanted = stats.finished || (due && stats.env_steps > last_row);
        if self.pending.is_none() && self.remote_final.is_none() && wanted {
            self.schedule_next_eval(stats.env_steps);
            let final_eval = stats.finished;
            let episodes = if final_eval {
                self.cfg.final_eval_episodes
            } else {
                self.cfg.eval_episodes
            };
            let due = EvalDue {
                step: stats.env_steps.max(1),
                episodes: episodes.clamp(1, u64::from(u32::MAX)) as u32,
                teacher_episodes: if final_eval { episodes as u32 } else { 0 },
                final_eval,
                ..EvalDue::default()
            };
            progress(Progress::Line(&format!(
                "step {}: waiting for {} test episodes{} from the remote envs",
                due.step,
                due.episodes,
                if final_eval {
                    format!(" and {} of the teacher", due.teacher_episodes)
                } else {
                    String::new()
                }
            )));
            self.pending = Some(PendingEval {
                due,
                stats: stats.clone(),
                student: Vec::new(),
                teacher: Vec::new(),
                asked_at: Instant::now() - EVAL_REPEAT,
                news_at: Instant::now(),
                warned_at: None,
            });
        }
        if let Some(p) = &mut self.pending {
            p.warn_if_silent(&stats);
        }
        if self
            .pending
            .as_ref()
            .is_some_and(|p| p.asked_at.elapsed() >= EVAL_REPEAT)
        {
            self.ask_pending_eval().await?;
        }
        self.last = stats;
        Ok(())
    }

    /// A remote evaluation is in: its row, and (the final one) the run's scores.
    async fn complete_remote_eval(
        &mut self,
        start: Instant,
        progress: &mut impl FnMut(Progress<'_>),
    ) -> Result<()> {
        let Some(p) = self.pending.take() else {
            return Ok(());
        };
        let test = score_of(&p.student);
        if p.due.step > self.rows.last().map_or(0, |r| r.step) {
            self.add_row(&p.stats, test, start, progress).await?;
            // A remote task's teachers are its runs' policies saved early: one per evaluation.
            let policy = fetch_policy(self.session, &self.keys).await?;
            let path = self
                .dir
                .join("checkpoints")
                .join(format!("policy-{}.safetensors", p.due.step));
            std::fs::write(&path, &policy.safetensors).map_err(|e| ServiceError::io(&path, e))?;
        }
        let cleared = EvalDue::default();
        publish(
            self.session,
            &self.keys.eval(),
            &wire::env::eval_due(&cleared),
        )
        .await?;
        if p.due.final_eval {
            self.remote_final = Some((test, score_of(&p.teacher)));
            self.finished_at = Some(Instant::now());
        }
        Ok(())
    }

    /// Appends the row of a test at `stats` (publishing its score) and shows it.
    async fn add_row(
        &mut self,
        stats: &pb::LearnerStats,
        test: Score,
        start: Instant,
        progress: &mut impl FnMut(Progress<'_>),
    ) -> Result<()> {
        let m = wire::metrics::evaluation(&self.cfg.name, SOURCE, stats.env_steps, &test);
        publish(self.session, &self.keys.metrics(), &m).await?;
        let row = self.row(stats, test);
        report::append_row(&mut self.csv, &self.csv_path, &row)?;
        self.rows.push(row);
        report::write_plots(&self.dir, self.cfg, &self.rows)?;
        let line = format!(
            "step {}/{}  test reward {:.1}  success {:.2}  cost {:.2}  episode takeover {:.3}  updates {}  {:.0}s",
            row.step,
            self.cfg.total_steps,
            row.test.reward,
            row.test.success,
            row.test.cost,
            row.episode_takeover_rate,
            stats.updates,
            start.elapsed().as_secs_f64()
        );
        progress(Progress::Line(&line));
        Ok(())
    }

    /// The row of a test at `stats`: the score with the last training episodes,
    /// and the learner's counts of the transitions it stored.
    fn row(&self, stats: &pb::LearnerStats, test: Score) -> Row {
        let recent = &self.episodes[self.episodes.len().saturating_sub(RECENT_EPISODES)..];
        let mean = |f: fn(&EpisodeStats) -> f64| {
            recent.iter().map(f).sum::<f64>() / recent.len().max(1) as f64
        };
        Row {
            step: stats.env_steps,
            train_reward: mean(|e| e.reward),
            train_cost: mean(|e| e.cost),
            episode_takeover_rate: mean(|e| e.takeover_rate),
            test,
            alpha: stats.alpha,
            critic_loss: stats.critic_loss,
            actor_loss: stats.actor_loss,
            cost_warmup: stats.cost_warmup,
            cost_after_warmup: stats.cost_after_warmup,
            decisions: wire::status::learner_decisions(stats),
        }
    }

    /// The workers' latest counters, summed.
    fn worker_totals(&self) -> WorkerCounters {
        self.workers
            .values()
            .fold(WorkerCounters::default(), |t, w| WorkerCounters {
                steps: t.steps + w.steps,
                steps_after_warmup: t.steps_after_warmup + w.steps_after_warmup,
                takeovers_after_warmup: t.takeovers_after_warmup + w.takeovers_after_warmup,
                decisions: t.decisions.plus(w.decisions),
                cost_warmup: t.cost_warmup + w.cost_warmup,
                cost_after_warmup: t.cost_after_warmup + w.cost_after_warmup,
                ensemble_updates: t.ensemble_updates.max(w.ensemble_updates),
                eps1: if w.steps_after_warmup > 0 {
                    w.eps1
                } else {
                    t.eps1
                },
                eps2: if w.steps_after_warmup > 0 {
                    w.eps2
                } else {
                    t.eps2
                },
                policy_version: if t.steps == 0 {
                    w.policy_version
                } else {
                    t.policy_version.min(w.policy_version)
                },
                resent: t.resent + w.resent,
                done: t.done && w.done,
            })
    }

    /// Saves the final policy, scores student and teacher, writes `report.md`.
    async fn finish(
        self,
        start: Instant,
        progress: &mut impl FnMut(Progress<'_>),
    ) -> Result<RunReport> {
        let policy = fetch_policy(self.session, &self.keys).await?;
        let policy_path = self.dir.join("checkpoints").join("policy.safetensors");
        std::fs::write(&policy_path, &policy.safetensors)
            .map_err(|e| ServiceError::io(&policy_path, e))?;
        let (student, teacher) = if let Some(scores) = self.remote_final {
            scores
        } else {
            let (c1, c2, p) = (self.cfg.clone(), self.cfg.clone(), policy.clone());
            let student = blocking(move || evaluate_student(&c1, &p, c1.final_eval_episodes));
            let teacher = blocking(move || evaluate_teacher(&c2));
            let (s, t) = tokio::join!(student, teacher);
            (s?, t?)
        };
        let report = self.report(start, policy.version, student, teacher);
        report::write_report(&self.dir, self.cfg, &report)?;
        report::write_report_json(&self.dir, &report)?;
        if self.cfg.task == Task::Remote {
            let done = EvalDue {
                run_finished: true,
                ..EvalDue::default()
            };
            publish(self.session, &self.keys.eval(), &wire::env::eval_due(&done)).await?;
        }
        progress(Progress::Line(&report::final_line(
            self.cfg, "student", &report,
        )));
        Ok(report)
    }

    fn report(
        &self,
        start: Instant,
        policy_version: u64,
        student: Score,
        teacher: Score,
    ) -> RunReport {
        let totals = self.worker_totals();
        // Counted by the learner over the transitions it stored (once each,
        // across restarts and resumes); the workers' counters start again at zero.
        let decisions = wire::status::learner_decisions(&self.last);
        let after = decisions.steps() - decisions.warmup;
        RunReport {
            env_steps: self.last.env_steps,
            updates: self.last.updates,
            wall_s: start.elapsed().as_secs_f64(),
            steps_per_s_after_warmup: self.speed.steps_per_s(),
            takeover_rate_after_warmup: if after > 0 {
                decisions.interventions() as f64 / after as f64
            } else {
                0.0
            },
            train_cost: self.last.cost_warmup + self.last.cost_after_warmup,
            train_cost_warmup: self.last.cost_warmup,
            train_cost_after_warmup: self.last.cost_after_warmup,
            decisions,
            penalised_transitions: self.last.takeover_next,
            takeover_starts: self.last.takeover_starts,
            human_actions: self.last.human_actions,
            human_takeovers: self.last.human_takeovers,
            episodes: self.last.episodes,
            egpo_lambda: self.last.egpo_lambda,
            policy_version,
            ensemble_updates: totals.ensemble_updates,
            eps1: totals.eps1,
            eps2: totals.eps2,
            worker_policy_version: totals.policy_version,
            resent_batches: totals.resent,
            student,
            teacher,
            dir: self.dir.clone(),
        }
    }
}

/// Refuses to start a fresh run over a directory that already has one.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] when `dir` holds a `metrics.csv`.
pub fn check_fresh_run_dir(dir: &Path) -> Result<()> {
    if dir.join("metrics.csv").exists() {
        return Err(ServiceError::InvalidArgument(format!(
            "{} already holds a run: resume it (`ts2c train --resume`, or a role without --fresh), \
             move it away, or name this run differently (`--set name=...`)",
            dir.display()
        )));
    }
    Ok(())
}
