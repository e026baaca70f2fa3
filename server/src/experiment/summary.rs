//! An experiment's finished runs aggregated over seeds: per group of cells
//! (a setting, all seeds) the mean and std of every metric at each evaluation
//! and at the end, as `summary.csv`, `summary.md` and figures. Everything is
//! computed from the runs' `metrics.csv` and `report.json`, so a committed
//! experiment is summarised again without rerunning it.
//!
//! The std is the population std over seeds (numpy's default, `ddof = 0`).
//! Takeover rates are over the steps decided after warmup; a rate per branch
//! counts the steps that branch handed to the teacher.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::{Cell, Experiment};
use crate::error::{Result, ServiceError};
use crate::plot::{Figure, Panel, Series};
use crate::roles::task::Score;
use crate::roles::worker::DecisionCounts;
use crate::run::report::{self, Row, RunReport};
use crate::run::{Method, Task};
use ts2c_core::RuleConfig;

/// The metrics of a summary row, in `summary.csv`'s order (each as `_mean`, `_std`).
pub const METRICS: [&str; 13] = [
    "test_reward",
    "test_success",
    "test_cost",
    "train_cost",
    "train_cost_after_warmup",
    "takeover_rate_after_warmup",
    "rate_value_gap",
    "rate_uncertainty",
    "rate_action_unlikely",
    "rate_value_range",
    "rate_always",
    "rate_fallback",
    "teacher_test_reward",
];
const N: usize = METRICS.len();

/// A group's curve for a figure: x and the statistic at each x (`None`: not in this figure).
type Pick<'f> = &'f dyn Fn(&Group<'_>) -> Option<(Vec<f64>, Vec<Stat>)>;
/// A panel's dashed reference line from its groups (label, y).
type Reference<'f> = &'f dyn Fn(&[&Group<'_>]) -> Option<(String, f64)>;

/// One seed's finished run.
#[derive(Clone, Debug, PartialEq)]
pub struct SeedRun {
    /// The seed.
    pub seed: u64,
    /// `metrics.csv`.
    pub rows: Vec<Row>,
    /// `report.json`.
    pub report: RunReport,
}

/// The cells of one setting over seeds, and those of them that finished.
#[derive(Clone, Debug)]
pub struct Group<'a> {
    /// The first cell (its axes and config stand for the group).
    pub cell: &'a Cell,
    /// Cells in the group.
    pub cells: usize,
    /// The finished runs, by seed.
    pub runs: Vec<SeedRun>,
}

/// Mean and std of a metric over seeds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Stat {
    /// Mean.
    pub mean: f64,
    /// Population std.
    pub std: f64,
}

/// One line of `summary.csv`: a group at one evaluation (`eval` 1..) or at the end (`None`).
#[derive(Clone, Debug, PartialEq)]
pub struct SummaryRow {
    /// The group's name (the cells' names without the seed).
    pub group: String,
    /// Task.
    pub task: Task,
    /// Method name.
    pub method: String,
    /// Teacher name (empty: the method's own).
    pub teacher: String,
    /// Variant name (empty: none).
    pub variant: String,
    /// Seeds averaged.
    pub seeds: usize,
    /// Evaluation number (1-based), or `None` for the end of the runs.
    pub eval: Option<usize>,
    /// Mean env step of the evaluation (the runs' last step at the end).
    pub step: f64,
    /// [`METRICS`], in order.
    pub stats: [Stat; N],
}

/// Mean and population std.
pub fn mean_std(values: &[f64]) -> Stat {
    if values.is_empty() {
        return Stat::default();
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    Stat {
        mean,
        std: var.sqrt(),
    }
}

/// Takeovers (every branch that hands the teacher the wheel) and the steps after warmup.
fn takeovers(d: &DecisionCounts) -> (u64, u64) {
    let t = d.interventions();
    (t, t + d.student)
}

fn rates(d: &DecisionCounts) -> [f64; 7] {
    let (t, after) = takeovers(d);
    let r = |n: u64| {
        if after == 0 {
            0.0
        } else {
            n as f64 / after as f64
        }
    };
    [
        r(t),
        r(d.value_gap),
        r(d.uncertainty),
        r(d.action_unlikely),
        r(d.value_range),
        r(d.always),
        r(d.fallback),
    ]
}

/// The metrics in [`METRICS`]' order, from a test score, the training cost
/// split and the decision counts (an evaluation's row or a run's end alike).
fn values(
    test: &Score,
    cost_warmup: f64,
    cost_after_warmup: f64,
    d: &DecisionCounts,
    teacher: f64,
) -> [f64; N] {
    let [t, vg, u, au, vr, al, fb] = rates(d);
    [
        test.reward,
        test.success,
        test.cost,
        cost_warmup + cost_after_warmup,
        cost_after_warmup,
        t,
        vg,
        u,
        au,
        vr,
        al,
        fb,
        teacher,
    ]
}

fn row_values(r: &Row, teacher: f64) -> [f64; N] {
    values(
        &r.test,
        r.cost_warmup,
        r.cost_after_warmup,
        &r.decisions,
        teacher,
    )
}

fn end_values(r: &RunReport) -> [f64; N] {
    values(
        &r.student,
        r.train_cost_warmup,
        r.train_cost_after_warmup,
        &r.decisions,
        r.teacher.reward,
    )
}

fn stats(per_seed: &[[f64; N]]) -> [Stat; N] {
    std::array::from_fn(|m| mean_std(&per_seed.iter().map(|v| v[m]).collect::<Vec<_>>()))
}

impl Group<'_> {
    /// Evaluations every finished seed has.
    pub fn evals(&self) -> usize {
        self.runs.iter().map(|r| r.rows.len()).min().unwrap_or(0)
    }

    /// Mean step of evaluation `k` (0-based) over the seeds.
    pub fn step(&self, k: usize) -> f64 {
        mean_std(
            &self
                .runs
                .iter()
                .map(|r| r.rows[k].step as f64)
                .collect::<Vec<_>>(),
        )
        .mean
    }

    /// The metric `m` (an index into [`METRICS`]) at every evaluation, over seeds.
    pub fn curve(&self, m: usize) -> (Vec<f64>, Vec<Stat>) {
        (0..self.evals())
            .map(|k| {
                let v: Vec<f64> = self
                    .runs
                    .iter()
                    .map(|r| row_values(&r.rows[k], r.report.teacher.reward)[m])
                    .collect();
                (self.step(k), mean_std(&v))
            })
            .unzip()
    }

    /// The takeover rate after warmup between consecutive evaluations, over seeds.
    pub fn takeover_rate_per_interval(&self) -> (Vec<f64>, Vec<Stat>) {
        (0..self.evals())
            .map(|k| {
                let v: Vec<f64> = self
                    .runs
                    .iter()
                    .map(|r| {
                        let (t1, a1) = takeovers(&r.rows[k].decisions);
                        let (t0, a0) = match k {
                            0 => (0, 0),
                            _ => takeovers(&r.rows[k - 1].decisions),
                        };
                        if a1 > a0 {
                            (t1 - t0) as f64 / (a1 - a0) as f64
                        } else {
                            0.0
                        }
                    })
                    .collect();
                (self.step(k), mean_std(&v))
            })
            .unzip()
    }

    /// The group's end-of-run statistics.
    pub fn end(&self) -> [Stat; N] {
        stats(
            &self
                .runs
                .iter()
                .map(|r| end_values(&r.report))
                .collect::<Vec<_>>(),
        )
    }
}

impl Experiment {
    /// The groups of cells, in the file's order, with their finished runs read back.
    ///
    /// # Errors
    /// [`ServiceError::Io`] / [`ServiceError::InvalidArgument`] for unreadable run files.
    pub fn groups(&self) -> Result<Vec<Group<'_>>> {
        let mut groups: Vec<Group<'_>> = Vec::new();
        for cell in &self.cells {
            let i = match groups.iter().position(|g| g.cell.group == cell.group) {
                Some(i) => i,
                None => {
                    groups.push(Group {
                        cell,
                        cells: 0,
                        runs: Vec::new(),
                    });
                    groups.len() - 1
                }
            };
            groups[i].cells += 1;
            let dir = cell.dir();
            if let Some(report) = report::read_report_json(&dir)? {
                let rows = report::read_rows(&dir.join("metrics.csv"))?;
                groups[i].runs.push(SeedRun {
                    seed: cell.seed,
                    rows,
                    report,
                });
            }
        }
        Ok(groups)
    }

    /// Every summary row: each group with a finished run, at each evaluation and at the end.
    ///
    /// # Errors
    /// As [`Experiment::groups`].
    pub fn summary(&self) -> Result<Vec<SummaryRow>> {
        let mut out = Vec::new();
        for g in self.groups()? {
            if g.runs.is_empty() {
                continue;
            }
            let base = |eval, step, stats| SummaryRow {
                group: g.cell.group.clone(),
                task: g.cell.task,
                method: self.file.methods[g.cell.method].name.clone(),
                teacher: g
                    .cell
                    .teacher
                    .map(|t| self.file.teachers[t].name.clone())
                    .unwrap_or_default(),
                variant: g
                    .cell
                    .variant
                    .map(|v| self.file.variants[v].name.clone())
                    .unwrap_or_default(),
                seeds: g.runs.len(),
                eval,
                step,
                stats,
            };
            for k in 0..g.evals() {
                let per_seed: Vec<[f64; N]> = g
                    .runs
                    .iter()
                    .map(|r| row_values(&r.rows[k], r.report.teacher.reward))
                    .collect();
                out.push(base(Some(k + 1), g.step(k), stats(&per_seed)));
            }
            let last = mean_std(
                &g.runs
                    .iter()
                    .map(|r| r.report.env_steps as f64)
                    .collect::<Vec<_>>(),
            );
            out.push(base(None, last.mean, g.end()));
        }
        Ok(out)
    }

    /// Writes `summary.csv`, `summary.md` and the figures from the runs on
    /// disk; returns the files written.
    ///
    /// # Errors
    /// As [`Experiment::groups`]; [`ServiceError::Io`] for files not written.
    pub fn write_summary(&self) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(&self.dir).map_err(|e| ServiceError::io(&self.dir, e))?;
        let rows = self.summary()?;
        let csv = self.dir.join("summary.csv");
        report::write_whole(&csv, csv_text(&rows))?;
        let groups = self.groups()?;
        let mut written = vec![csv];
        written.extend(self.write_figures(&groups)?);
        let md = self.dir.join("summary.md");
        report::write_whole(&md, self.markdown(&groups, &written))?;
        written.push(md);
        Ok(written)
    }

    fn write_figures(&self, groups: &[Group<'_>]) -> Result<Vec<PathBuf>> {
        let mut written = Vec::new();
        for &task in &self.file.tasks {
            let in_task: Vec<&Group<'_>> = groups
                .iter()
                .filter(|g| g.cell.task == task && g.evals() > 0)
                .collect();
            if in_task.is_empty() {
                continue;
            }
            let panels =
                |pick: Pick<'_>, reference: Reference<'_>| self.panels(&in_task, pick, reference);
            let teacher_line = |gs: &[&Group<'_>]| {
                let with: Vec<f64> = gs
                    .iter()
                    .filter(|g| self.file.methods[g.cell.method].teachers)
                    .flat_map(|g| g.runs.iter().map(|r| r.report.teacher.reward))
                    .collect();
                (!with.is_empty()).then(|| ("teacher".to_string(), mean_std(&with).mean))
            };
            let none = |_: &[&Group<'_>]| None;
            let five = |_: &[&Group<'_>]| Some(("5%".to_string(), 0.05));
            let guarded = |g: &Group<'_>| {
                g.cell.config.method == Method::Guarded && g.cell.config.rule != RuleConfig::None
            };
            let idx = |name: &str| METRICS.iter().position(|m| *m == name).unwrap_or(0);
            let figures = [
                (
                    "test_reward",
                    "test reward",
                    panels(&|g| Some(g.curve(idx("test_reward"))), &teacher_line),
                ),
                (
                    "train_cost",
                    "training cost (cumulative)",
                    panels(&|g| Some(g.curve(idx("train_cost"))), &none),
                ),
                (
                    "takeover_rate",
                    "takeover rate after warmup (per interval)",
                    panels(
                        &|g| guarded(g).then(|| g.takeover_rate_per_interval()),
                        &five,
                    ),
                ),
            ];
            for (file, what, panels) in figures {
                if panels.iter().all(|p| p.series.is_empty()) {
                    continue;
                }
                let stem = self.dir.join(format!("{task}-{file}"));
                Figure {
                    title: format!("{}: {what}", self.name),
                    x_label: "environment steps".into(),
                    y_label: what.into(),
                    panels,
                }
                .write(&stem)?;
                written.push(stem.with_extension("png"));
                written.push(stem.with_extension("svg"));
            }
        }
        Ok(written)
    }

    /// One panel per teacher (or one), each with the groups of that teacher and
    /// those of methods not crossed with teachers.
    fn panels(
        &self,
        groups: &[&Group<'_>],
        pick: Pick<'_>,
        reference: Reference<'_>,
    ) -> Vec<Panel> {
        let keys: Vec<Option<usize>> = if self.file.teachers.is_empty() {
            vec![None]
        } else {
            (0..self.file.teachers.len()).map(Some).collect()
        };
        keys.into_iter()
            .map(|key| {
                let members: Vec<&Group<'_>> = groups
                    .iter()
                    .copied()
                    .filter(|g| g.cell.teacher == key || g.cell.teacher.is_none())
                    .collect();
                let series = members
                    .iter()
                    .filter_map(|g| {
                        let (x, s) = pick(g)?;
                        Some(Series {
                            label: self.label(g.cell),
                            x,
                            mean: s.iter().map(|s| s.mean).collect(),
                            std: s.iter().map(|s| s.std).collect(),
                        })
                    })
                    .collect();
                let own: Vec<&Group<'_>> = members
                    .iter()
                    .copied()
                    .filter(|g| g.cell.teacher == key)
                    .collect();
                Panel {
                    title: match key {
                        Some(t) => format!("{} teacher", self.file.teachers[t].label()),
                        None => String::new(),
                    },
                    series,
                    reference: reference(&own),
                }
            })
            .collect()
    }

    /// A group's legend entry: the method's label and the variant's.
    fn label(&self, cell: &Cell) -> String {
        let m = self.file.methods[cell.method].label();
        match cell.variant {
            Some(v) => format!("{m} {}", self.file.variants[v].label()),
            None => m.to_string(),
        }
    }

    fn markdown(&self, groups: &[Group<'_>], files: &[PathBuf]) -> String {
        let mut md = format!("# Experiment `{}`\n\n", self.name);
        if !self.file.description.is_empty() {
            let _ = writeln!(md, "{}\n", self.file.description.trim());
        }
        let cells: usize = groups.iter().map(|g| g.cells).sum();
        let finished: Vec<&SeedRun> = groups.iter().flat_map(|g| &g.runs).collect();
        // A fold from 0.0, not `sum()`: an empty float sum is -0.0, printed "-0.0 h".
        let wall = finished
            .iter()
            .map(|r| r.report.wall_s)
            .fold(0.0, |a, b| a + b);
        if !self.file.budget.is_empty() {
            let _ = writeln!(md, "Budget: {}\n", self.file.budget.trim());
        }
        let _ = writeln!(
            md,
            "Command: `ts2c experiment {src}`; these tables and figures: `ts2c experiment \
             report {dir}`. Finished: {} of {cells} runs, {:.1} h of wall time in all \
             ({:.0} s per run).\n",
            finished.len(),
            wall / 3600.0,
            if finished.is_empty() {
                0.0
            } else {
                wall / finished.len() as f64
            },
            src = self.source.display(),
            dir = self.dir.display(),
        );
        let shared: Vec<String> = self
            .cells
            .iter()
            .filter_map(|c| {
                c.shared_from()
                    .map(|from| format!("`{}` (`{from}`)", c.name))
            })
            .collect();
        if !shared.is_empty() {
            let _ = writeln!(
                md,
                "Shared with other experiments (the same runs, copied, not run again; their wall \
                 time is counted above): {}.\n",
                shared.join(", ")
            );
        }
        md.push_str(
            "## At the end\n\nMean +- std over seeds (population std). Test scores are the \
             final evaluation's; training cost is summed over every training step (warmup \
             included), then after warmup only; takeover rate over the steps after warmup.\n\n\
             | task | method | teacher | variant | seeds | test reward | success | test cost | \
             training cost | after warmup | takeover after warmup | teacher's test reward |\n\
             |---|---|---|---|---|---|---|---|---|---|---|---|\n",
        );
        let pm = |s: Stat, p: usize| format!("{:.p$} +- {:.p$}", s.mean, s.std);
        for g in groups.iter().filter(|g| !g.runs.is_empty()) {
            let e = g.end();
            let guarded_by_teacher = self.file.methods[g.cell.method].teachers;
            let teacher = match g.cell.teacher {
                Some(t) => self.file.teachers[t].label().to_string(),
                None if guarded_by_teacher => "(the config's)".into(),
                None => "none".into(),
            };
            let teacher_score = if guarded_by_teacher {
                format!("{:.1}", e[12].mean)
            } else {
                "-".into()
            };
            let variant = g
                .cell
                .variant
                .map(|v| self.file.variants[v].label().to_string())
                .unwrap_or_default();
            let _ = writeln!(
                md,
                "| {} | {} | {teacher} | {variant} | {}/{} | {} | {} | {} | {} | {} | {} | {teacher_score} |",
                g.cell.task,
                self.file.methods[g.cell.method].label(),
                g.runs.len(),
                g.cells,
                pm(e[0], 1),
                pm(e[1], 2),
                pm(e[2], 2),
                pm(e[3], 1),
                pm(e[4], 1),
                pm(e[5], 3),
            );
        }
        md.push_str("\n## Figures\n\n");
        for f in files
            .iter()
            .filter(|f| f.extension().is_some_and(|e| e == "png"))
        {
            if let Some(name) = f.file_name().and_then(|n| n.to_str()) {
                let _ = writeln!(md, "![{name}]({name})\n");
            }
        }
        md.push_str("Per evaluation, every metric and branch: `summary.csv`.\n");
        md
    }
}

/// `summary.csv`'s header.
pub fn csv_header() -> String {
    let mut h = "group,task,method,teacher,variant,seeds,eval,step".to_string();
    for m in METRICS {
        let _ = write!(h, ",{m}_mean,{m}_std");
    }
    h
}

/// `summary.csv` for `rows` (`eval` is `end` for the end of the runs).
pub fn csv_text(rows: &[SummaryRow]) -> String {
    let mut out = csv_header();
    out.push('\n');
    for r in rows {
        let eval = r.eval.map_or_else(|| "end".to_string(), |k| k.to_string());
        let _ = write!(
            out,
            "{},{},{},{},{},{},{eval},{:.1}",
            r.group, r.task, r.method, r.teacher, r.variant, r.seeds, r.step
        );
        for s in &r.stats {
            let _ = write!(out, ",{:.6},{:.6}", s.mean, s.std);
        }
        out.push('\n');
    }
    out
}

/// Reads a committed `summary.csv` back (for comparing with a fresh one).
///
/// # Errors
/// [`ServiceError::Io`].
pub fn read_csv(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| ServiceError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_population_std_by_hand() {
        let s = mean_std(&[1.0, 2.0, 6.0]);
        assert!((s.mean - 3.0).abs() < 1e-12);
        // ((1-3)^2 + (2-3)^2 + (6-3)^2) / 3 = 14/3
        assert!((s.std - (14.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(mean_std(&[]), Stat::default());
    }

    #[test]
    fn takeover_rates_count_the_steps_after_warmup() {
        let d = DecisionCounts {
            warmup: 100,
            student: 90,
            value_gap: 6,
            uncertainty: 4,
            fallback: 2,
            ..DecisionCounts::default()
        };
        let r = rates(&d);
        assert!((r[0] - 0.1).abs() < 1e-12, "10 of 100 after warmup");
        assert!((r[1] - 0.06).abs() < 1e-12 && (r[2] - 0.04).abs() < 1e-12);
        assert!((r[6] - 0.02).abs() < 1e-12);
        assert_eq!(rates(&DecisionCounts::default()), [0.0; 7]);
    }
}
