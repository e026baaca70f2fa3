//! What a run writes into its directory: `metrics.csv` (one [`Row`] per
//! evaluation), the PNG plots, `report.md` and the [`RunReport`] that
//! `ts2c train` prints as JSON.
//!
//! Two takeover rates, not to be confused: `episode_takeover_rate` in
//! `metrics.csv` is the mean, over the last 20 training episodes, of each
//! episode's share of teacher steps (warmup episodes included);
//! `takeover_rate_after_warmup` in the report is post-warmup takeovers over
//! post-warmup steps, over every stored step (the learner's count).

use std::io::Write;
use std::path::{Path, PathBuf};

use super::config::TrainConfig;
use crate::error::{Result, ServiceError};
use crate::roles::task::Score;
use crate::roles::worker::DecisionCounts;

/// What a run did: printed by `ts2c train` as JSON and kept as `report.json`
/// in the run directory (whose presence marks the run finished).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct RunReport {
    /// Environment steps the learner stored.
    pub env_steps: u64,
    /// Student updates.
    pub updates: u64,
    /// Wall time (s) from the recorder's start.
    pub wall_s: f64,
    /// Env steps per second after warmup (all workers).
    pub steps_per_s_after_warmup: f64,
    /// Teacher takeovers after warmup over steps after warmup (every stored step).
    pub takeover_rate_after_warmup: f64,
    /// Training cost of every stored step: `train_cost_warmup` plus
    /// `train_cost_after_warmup` for a guarded run (the learner's count, exact
    /// across resumes), the rollouts' sum for PPO and BC.
    pub train_cost: f64,
    /// Training cost of the stored steps decided in warmup (the learner's count:
    /// every step once, across restarts and resumes).
    pub train_cost_warmup: f64,
    /// Training cost of the stored steps decided after warmup (as `train_cost_warmup`).
    pub train_cost_after_warmup: f64,
    /// The run's stored env steps by what decided them (the learner's count).
    pub decisions: DecisionCounts,
    /// Transitions the learner stored with `takeover(s')`: penalised for an
    /// intervention of the rule at `s'` (never for warmup).
    pub penalised_transitions: u64,
    /// Final policy version.
    pub policy_version: u64,
    /// Stored transitions where a takeover began (EGPO's intervention cost).
    pub takeover_starts: u64,
    /// Training episodes that ended in the stored transitions.
    pub episodes: u64,
    /// Stored transitions whose teacher action was a person's (the web page's teacher).
    pub human_actions: u64,
    /// Stored transitions a person took over with the takeover key, not the rule.
    pub human_takeovers: u64,
    /// EGPO's Lagrangian multiplier at the end (0 for other methods).
    pub egpo_lambda: f64,
    /// Teacher Q-ensemble updates (all in warmup unless configured otherwise).
    pub ensemble_updates: u64,
    /// The TS2C value-gap threshold the rule decided with after warmup
    /// (calibrated, or as configured; 0 for other rules).
    pub eps1: f64,
    /// The TS2C variance threshold, likewise.
    pub eps2: f64,
    /// Lowest policy version a worker acted with at its end.
    pub worker_policy_version: u64,
    /// Transition batches workers had to publish again (a missing ack).
    pub resent_batches: u64,
    /// The student's final test score.
    pub student: Score,
    /// The teacher's test score.
    pub teacher: Score,
    /// The run directory.
    pub dir: PathBuf,
}

/// One row of `metrics.csv`, written after each evaluation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Row {
    /// Env steps the learner had stored.
    pub step: u64,
    /// Mean reward of the last 20 training episodes.
    pub train_reward: f64,
    /// Mean cost of the last 20 training episodes.
    pub train_cost: f64,
    /// Mean per-episode takeover share of the last 20 training episodes.
    pub episode_takeover_rate: f64,
    /// The student's test score.
    pub test: Score,
    /// Entropy temperature.
    pub alpha: f64,
    /// Last critic loss.
    pub critic_loss: f64,
    /// Last actor loss.
    pub actor_loss: f64,
    /// Training cost so far over the stored steps decided in warmup (the learner's count).
    pub cost_warmup: f64,
    /// Training cost so far over the stored steps decided after warmup (the learner's count).
    pub cost_after_warmup: f64,
    /// The run's stored env steps so far by what decided them (the learner's count).
    pub decisions: DecisionCounts,
}

/// The header of `metrics.csv`; a file with another one is not ours to append
/// to. After the scores and losses come the cost split and the decision counts
/// ([`DecisionCounts::value_names`]), both cumulative since the run started.
pub fn csv_header() -> String {
    let mut header = "step,train_reward,train_cost,episode_takeover_rate,test_reward,test_success,test_cost,alpha,critic_loss,actor_loss,cost_warmup,cost_after_warmup".to_string();
    for name in DecisionCounts::value_names() {
        header.push(',');
        header.push_str(&name);
    }
    header
}

/// The first decision count's column; they and the step are integers.
const COUNTS_FROM: usize = 12;
/// Values in a row.
const COLUMNS: usize = COUNTS_FROM + 9;
/// Values in a row of the files written before the `decided_human` column
/// (read as 0); resuming such a run rewrites the file with the column.
const COLUMNS_BEFORE_HUMAN: usize = COLUMNS - 1;

impl Row {
    fn values(&self) -> [f64; COLUMNS] {
        let d = self.decisions.named();
        [
            self.step as f64,
            self.train_reward,
            self.train_cost,
            self.episode_takeover_rate,
            self.test.reward,
            self.test.success,
            self.test.cost,
            self.alpha,
            self.critic_loss,
            self.actor_loss,
            self.cost_warmup,
            self.cost_after_warmup,
            d[0].1 as f64,
            d[1].1 as f64,
            d[2].1 as f64,
            d[3].1 as f64,
            d[4].1 as f64,
            d[5].1 as f64,
            d[6].1 as f64,
            d[7].1 as f64,
            d[8].1 as f64,
        ]
    }

    fn from_values(v: &[f64; COLUMNS]) -> Self {
        Self {
            step: v[0] as u64,
            train_reward: v[1],
            train_cost: v[2],
            episode_takeover_rate: v[3],
            test: Score {
                reward: v[4],
                success: v[5],
                cost: v[6],
            },
            alpha: v[7],
            critic_loss: v[8],
            actor_loss: v[9],
            cost_warmup: v[10],
            cost_after_warmup: v[11],
            decisions: DecisionCounts::from_values(std::array::from_fn(|i| {
                v[COUNTS_FROM + i] as u64
            })),
        }
    }
}

/// The rows of an existing `metrics.csv` (none when it is missing).
///
/// # Errors
/// [`ServiceError::InvalidArgument`] when the file is not a `metrics.csv` of
/// this version (another header, a malformed line): resuming must not overwrite it.
pub fn read_rows(path: &Path) -> Result<Vec<Row>> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(ServiceError::io(path, e)),
    };
    let bad = |what: String| ServiceError::InvalidArgument(format!("{}: {what}", path.display()));
    let mut lines = text.lines();
    let header = csv_header();
    let older = header
        .strip_suffix(",decided_human")
        .unwrap_or(&header)
        .to_string();
    let width = match lines.next() {
        Some(h) if h == header => COLUMNS,
        Some(h) if h == older => COLUMNS_BEFORE_HUMAN,
        _ => {
            return Err(bad(format!(
                "header is not {header:?}; move the file away to resume"
            )));
        }
    };
    lines
        .enumerate()
        .map(|(i, line)| {
            let mut values: Vec<f64> = line
                .split(',')
                .map(str::parse)
                .collect::<std::result::Result<_, _>>()
                .map_err(|e| bad(format!("line {}: {e}", i + 2)))?;
            if values.len() != width {
                return Err(bad(format!("line {}: not {width} values", i + 2)));
            }
            values.resize(COLUMNS, 0.0);
            let values: [f64; COLUMNS] = values
                .try_into()
                .map_err(|_| bad(format!("line {}: not {COLUMNS} values", i + 2)))?;
            Ok(Row::from_values(&values))
        })
        .collect()
}

/// Opens `metrics.csv` for appending after `rows` (writing the header when there are none).
///
/// # Errors
/// [`ServiceError::Io`].
pub fn open_csv(path: &Path, rows: &[Row]) -> Result<std::fs::File> {
    let io = |e| ServiceError::io(path, e);
    let current = std::fs::read_to_string(path)
        .map(|t| t.lines().next() == Some(csv_header().as_str()))
        .unwrap_or(false);
    if rows.is_empty() || !current {
        // A new file, or one of an older layout: (re)written whole, in this one.
        let mut f = std::fs::File::create(path).map_err(io)?;
        writeln!(f, "{}", csv_header()).map_err(io)?;
        for row in rows {
            append_row(&mut f, path, row)?;
        }
        return Ok(f);
    }
    std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(io)
}

/// Appends `row` to `csv` and flushes it.
///
/// # Errors
/// [`ServiceError::Io`].
pub fn append_row(csv: &mut std::fs::File, path: &Path, row: &Row) -> Result<()> {
    let line: Vec<String> = row
        .values()
        .iter()
        .enumerate()
        .map(|(i, v)| {
            if i == 0 || i >= COUNTS_FROM {
                format!("{v}")
            } else {
                format!("{v:.6}")
            }
        })
        .collect();
    writeln!(csv, "{}", line.join(","))
        .and_then(|()| csv.flush())
        .map_err(|e| ServiceError::io(path, e))
}

/// The three curves of a run (PNG and SVG, drawn by [`crate::plot`] as the
/// experiments' figures are): test reward, training cost per episode and
/// episode takeover rate against steps.
///
/// # Errors
/// [`ServiceError::Io`] when a file cannot be written.
pub fn write_plots(dir: &Path, cfg: &TrainConfig, rows: &[Row]) -> Result<()> {
    use crate::plot::{Figure, Panel, Series};
    let xs: Vec<f64> = rows.iter().map(|r| r.step as f64).collect();
    let curves: [(&str, &str, Vec<f64>); 3] = [
        (
            "test_reward",
            "test reward",
            rows.iter().map(|r| r.test.reward).collect(),
        ),
        (
            "train_cost",
            "training cost per episode",
            rows.iter().map(|r| r.train_cost).collect(),
        ),
        (
            "takeover_rate",
            "episode takeover rate",
            rows.iter().map(|r| r.episode_takeover_rate).collect(),
        ),
    ];
    for (file, what, ys) in curves {
        Figure {
            title: format!("{}: {what}", cfg.name),
            x_label: "environment steps".into(),
            y_label: what.into(),
            panels: vec![Panel {
                title: format!(
                    "{} on {}, teacher {}",
                    cfg.method.name(),
                    cfg.task,
                    cfg.teacher
                ),
                series: vec![Series {
                    label: "student".into(),
                    x: xs.clone(),
                    mean: ys,
                    std: Vec::new(),
                }],
                reference: None,
            }],
        }
        .write(&dir.join(file))?;
    }
    Ok(())
}

/// Creates the run directory and its `checkpoints/`, writes the resolved
/// `config.toml` and opens `metrics.csv`: with `resume`, after the rows it
/// holds (returned), else afresh.
///
/// # Errors
/// [`ServiceError::Io`]; [`ServiceError::InvalidArgument`] for a foreign `metrics.csv`.
pub fn open_run_dir(cfg: &TrainConfig, resume: bool) -> Result<(PathBuf, std::fs::File, Vec<Row>)> {
    let dir = cfg.run_dir();
    let checkpoints = dir.join("checkpoints");
    std::fs::create_dir_all(&checkpoints).map_err(|e| ServiceError::io(&checkpoints, e))?;
    let resolved =
        toml::to_string_pretty(cfg).map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
    let config_path = dir.join("config.toml");
    std::fs::write(&config_path, resolved).map_err(|e| ServiceError::io(&config_path, e))?;
    let csv_path = dir.join("metrics.csv");
    let rows = if resume {
        read_rows(&csv_path)?
    } else {
        Vec::new()
    };
    let csv = open_csv(&csv_path, &rows)?;
    Ok((csv_path, csv, rows))
}

/// The file of a finished run's [`RunReport`], written last.
pub const REPORT_JSON: &str = "report.json";

/// Writes [`REPORT_JSON`] (through a temporary file, so a file there is whole).
///
/// # Errors
/// [`ServiceError::Io`].
pub fn write_report_json(dir: &Path, r: &RunReport) -> Result<()> {
    let text = serde_json::to_string_pretty(r)
        .map_err(|e| ServiceError::InvalidArgument(e.to_string()))?;
    write_whole(&dir.join(REPORT_JSON), text)
}

/// Writes `bytes` to `path` through a temporary file of this process's own, so
/// that a reader, or a second sweep writing the same file at the same moment,
/// never sees it cut short: a run's report marks it finished, and an
/// experiment's summary is rebuilt by every sweep of it.
///
/// # Errors
/// [`ServiceError::Io`].
pub fn write_whole(path: &Path, bytes: impl AsRef<[u8]>) -> Result<()> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!("{name}.{}.tmp", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| ServiceError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| ServiceError::io(path, e))
}

/// Reads a finished run's [`REPORT_JSON`]; `None` when the run has not finished.
///
/// # Errors
/// [`ServiceError::Io`]; [`ServiceError::InvalidArgument`] for a file that does not parse.
pub fn read_report_json(dir: &Path) -> Result<Option<RunReport>> {
    let path = dir.join(REPORT_JSON);
    match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| ServiceError::InvalidArgument(format!("{}: {e}", path.display()))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(ServiceError::io(&path, e)),
    }
}

/// Writes `report.md`: the run in a paragraph, then student and teacher side by side.
///
/// # Errors
/// [`ServiceError::Io`].
pub fn write_report(dir: &Path, cfg: &TrainConfig, r: &RunReport) -> Result<()> {
    let path = dir.join("report.md");
    let text = format!(
        "# Run {name}\n\n\
         Task {task}, teacher `{teacher}`, rule {rule:?}, {steps} env steps ({warmup} warmup), \
         {updates} student updates, {wall:.0} s wall ({sps:.1} env steps/s after warmup).\n\n\
         Training: takeover rate after warmup {to:.3} (takeovers over stored steps), \
         training cost {cost_w:.1} in warmup and {cost_a:.1} after, {pen} transitions marked \
         takeover(s') for an intervention of the rule at s' and penalised by lambda = {lambda} \
         ({iv} interventions after warmup; warmup steps are not interventions and carry no penalty).\n\n\
         Decisions ({decided} env steps): {branches}{thresholds}.{egpo}{human}\n\n\
         Per-evaluation metrics: `metrics.csv` (plots: `test_reward.png`, `train_cost.png`, \
         `takeover_rate.png`; its `episode_takeover_rate` is the mean per-episode share over \
         the last 20 episodes, warmup included); resolved config: `config.toml`; \
         policy: `checkpoints/policy.safetensors`; learner checkpoint: `checkpoints/learner/`.\n\n\
         {scores}",
        name = cfg.name,
        task = cfg.task,
        teacher = cfg.teacher,
        rule = cfg.rule,
        steps = r.env_steps,
        warmup = cfg.warmup_steps,
        updates = r.updates,
        wall = r.wall_s,
        sps = r.steps_per_s_after_warmup,
        to = r.takeover_rate_after_warmup,
        cost_w = r.train_cost_warmup,
        cost_a = r.train_cost_after_warmup,
        pen = r.penalised_transitions,
        lambda = cfg.sac.intervention_penalty,
        iv = r.decisions.interventions(),
        // The value thresholds mean something only to TS2C's rule.
        thresholds = match cfg.rule {
            ts2c_core::RuleConfig::Ts2c { .. } => format!(
                "; TS2C thresholds after warmup: eps1 {:.4}, eps2 {:.4} ({})",
                r.eps1,
                r.eps2,
                if cfg.calibration.takeover_rate > 0.0 {
                    format!(
                        "calibrated to intervene on {:.0}% of the last warmup states",
                        100.0 * cfg.calibration.takeover_rate
                    )
                } else {
                    "as configured".to_string()
                }
            ),
            _ => String::new(),
        },
        egpo = match &cfg.sac.egpo {
            Some(e) => format!(
                " EGPO: {starts} takeovers begun over {episodes} training episodes \
                 ({per:.1} per episode; the PID multiplier holds the mean of the last {recent} to \
                 {limit}), final multiplier {lambda:.4}.",
                starts = r.takeover_starts,
                episodes = r.episodes,
                per = r.takeover_starts as f64 / r.episodes.max(1) as f64,
                recent = e.recent_episodes,
                limit = e.cost_limit,
                lambda = r.egpo_lambda,
            ),
            None => String::new(),
        },
        human = if r.human_actions + r.human_takeovers > 0 {
            format!(
                " A person taught: {} stored transitions carry a person's action as the \
                 teacher's, {} of them taken over with the takeover key (not by the rule).",
                r.human_actions, r.human_takeovers
            )
        } else {
            String::new()
        },
        decided = r.decisions.steps(),
        branches = r
            .decisions
            .named()
            .iter()
            .map(|(name, n)| format!("{name} {n}"))
            .collect::<Vec<_>>()
            .join(", "),
        scores = score_table(cfg, "student", r),
    );
    std::fs::write(&path, text).map_err(|e| ServiceError::io(&path, e))
}

/// The progress line of the final scores: the learner (named `learner`) and the teacher.
pub fn final_line(cfg: &TrainConfig, learner: &str, r: &RunReport) -> String {
    let (s, t) = (&r.student, &r.teacher);
    format!(
        "final ({} episodes): {learner} reward {:.1} success {:.2} cost {:.2} | teacher reward {:.1} success {:.2} cost {:.2}",
        cfg.final_eval_episodes, s.reward, s.success, s.cost, t.reward, t.success, t.cost
    )
}

/// The test-score section of `report.md`: the learner (named `learner`) beside the teacher.
fn score_table(cfg: &TrainConfig, learner: &str, r: &RunReport) -> String {
    let (s, t) = (&r.student, &r.teacher);
    format!(
        "## Test scores ({} held-out episodes)\n\n\
         | | reward | success | cost |\n|---|---|---|---|\n\
         | {learner} | {:.1} | {:.2} | {:.2} |\n\
         | teacher | {:.1} | {:.2} | {:.2} |\n",
        cfg.final_eval_episodes, s.reward, s.success, s.cost, t.reward, t.success, t.cost
    )
}

/// Writes `report.md` for a method without a guard (`ppo`, `bc`, `teacher`).
///
/// # Errors
/// [`ServiceError::Io`].
pub fn write_unguarded_report(dir: &Path, cfg: &TrainConfig, r: &RunReport) -> Result<()> {
    let path = dir.join("report.md");
    let what = match cfg.method {
        super::config::Method::Ppo => format!(
            "PPO alone (no teacher): {} env steps, {} gradient steps",
            r.env_steps, r.updates
        ),
        super::config::Method::Bc => format!(
            "behaviour cloning of the teacher from its demonstrations over {} env steps \
             (the teacher drove them all; {} gradient steps)",
            r.env_steps, r.updates
        ),
        _ => format!(
            "the teacher alone drove {} env steps; its test score is every row's",
            r.env_steps
        ),
    };
    let text = format!(
        "# Run {name}\n\n\
         Task {task}, method {method}, teacher `{teacher}`: {what}, {wall:.0} s wall.\n\n\
         Training: {episodes} episodes, training cost {cost:.1} in total.\n\n\
         Per-evaluation metrics: `metrics.csv` (plots: `test_reward.png`, `train_cost.png`); \
         resolved config: `config.toml`; policy: `checkpoints/policy.safetensors`.\n\n\
         {scores}",
        name = cfg.name,
        task = cfg.task,
        method = cfg.method.name(),
        teacher = cfg.teacher,
        wall = r.wall_s,
        episodes = r.episodes,
        cost = r.train_cost,
        scores = score_table(cfg, cfg.method.name(), r),
    );
    std::fs::write(&path, text).map_err(|e| ServiceError::io(&path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_read_back_and_a_foreign_csv_is_refused_not_truncated() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.csv");
        let row = Row {
            step: 100,
            train_reward: 1.5,
            test: Score {
                reward: 2.5,
                success: 0.5,
                cost: 0.25,
            },
            ..Row::default()
        };
        let mut csv = open_csv(&path, &[]).unwrap();
        append_row(&mut csv, &path, &row).unwrap();
        assert_eq!(read_rows(&path).unwrap(), vec![row]);
        std::fs::write(&path, "step,reward\n1,2\n").unwrap();
        assert!(read_rows(&path).is_err());
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "step,reward\n1,2\n"
        );
        assert!(read_rows(&dir.path().join("none.csv")).unwrap().is_empty());
    }

    #[test]
    fn a_csv_from_before_the_human_column_reads_and_is_rewritten_on_resume() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.csv");
        let header = csv_header();
        let older = header.strip_suffix(",decided_human").unwrap();
        // A row as the files committed before the column were written: 20 values.
        let line = "400,-1200.5,0.000000,1.000000,-1500.2,0.000000,0.000000,0.100000,2.000000,-1.000000,0.000000,0.000000,300,60,30,10,0,0,0,0";
        std::fs::write(&path, format!("{older}\n{line}\n")).unwrap();
        let rows = read_rows(&path).unwrap();
        assert_eq!(rows.len(), 1);
        assert_eq!(rows[0].step, 400);
        assert_eq!(rows[0].decisions.value_gap, 30);
        assert_eq!(rows[0].decisions.human, 0);
        // Resuming rewrites the file whole in today's layout, then appends.
        let mut csv = open_csv(&path, &rows).unwrap();
        let next = Row {
            step: 800,
            ..rows[0]
        };
        append_row(&mut csv, &path, &next).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.starts_with(&format!("{header}\n")), "{text}");
        assert_eq!(read_rows(&path).unwrap(), vec![rows[0], next]);
    }
}
