//! Experiments: sweeps of ordinary runs over tasks x methods x teachers x
//! variants x seeds, described by one TOML file, each cell a run directory
//! under `<file's folder>/<name>/runs/<cell>/`, then aggregated over seeds
//! ([`summary`]) into `summary.csv`, `summary.md` and figures.
//!
//! A file (every list but `methods` and `seeds` may be left out):
//!
//! ```toml
//! name = "pendulum"                 # default: the file's stem
//! description = "TS2C vs SAC with the weak Pendulum teacher"
//! tasks = ["pendulum"]              # `{task}` in the paths below
//! seeds = [0, 1, 2]
//! set = { total_steps = 20000 }     # every cell
//!
//! [[methods]]
//! name = "ts2c"                     # in cell names
//! label = "TS2C"                    # in legends (default: name)
//! config = "deploy/configs/{task}-ts2c.toml"
//!
//! [[methods]]
//! name = "sac"
//! config = "deploy/configs/{task}-sac.toml"
//! teachers = false                  # not crossed with the teachers (one cell per seed)
//! variants = false                  # nor with the variants
//!
//! [[teachers]]
//! name = "low"
//! teacher = "teachers/{task}-low.safetensors"
//!
//! [[variants]]                      # e.g. ablations; none: one variant, unnamed
//! name = "lambda0"
//! set = { "sac.takeover_penalty" = 0.0 }
//! ```
//!
//! `share = ["driving-teachers"]` names experiments beside this one whose
//! finished runs stand in for this one's cells of the same config (all but the
//! run's name and directory): such a cell is not run again, its outputs are
//! copied into its run directory with [`SHARED_FROM`] saying from where. The
//! same settings and seed make the same sample, so a comparison that repeats
//! another's setting (TS2C with the medium teacher is in four figures of the
//! paper) costs nothing twice; `summary.md` lists the shared runs.
//!
//! A cell's config is the method's file, then `set` of the experiment, of the
//! method, of the teacher and of the variant in that order (dotted paths, merged
//! field by field), then its name, run directory, seed and `grpc = ""` (no
//! listening socket, so cells can run side by side; a remote task's cells keep
//! their address, which their client dials, and run one at a time). Cells run
//! seed by seed, so a sweep stopped half way has every setting at its first seeds.

pub mod summary;

use std::path::{Path, PathBuf};

use crate::error::{Result, ServiceError};
use crate::run::config_file::{self, leaves, set_path};
use crate::run::report::{self, RunReport};
use crate::run::{Task, TrainConfig};

fn invalid(m: String) -> ServiceError {
    ServiceError::InvalidArgument(m)
}

/// One method of an experiment (an axis entry).
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodEntry {
    /// Short name, used in cell names (letters, digits, `_`, `.`).
    pub name: String,
    /// Legend entry; default the name.
    #[serde(default)]
    pub label: Option<String>,
    /// Config file, `{task}` replaced by the task.
    pub config: String,
    /// Overrides for this method's cells.
    #[serde(default)]
    pub set: toml::Table,
    /// Crossed with the teachers; false: one cell per task, variant and seed
    /// (a method without a teacher, such as SAC or PPO). Default true.
    #[serde(default = "yes")]
    pub teachers: bool,
    /// Crossed with the variants; false: run as configured only (another rule
    /// beside a sweep of one rule's settings). Default true.
    #[serde(default = "yes")]
    pub variants: bool,
}

fn yes() -> bool {
    true
}

/// One teacher of an experiment.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TeacherEntry {
    /// Short name (the teacher's level: `high`, `medium`, `low`).
    pub name: String,
    /// Panel title; default the name.
    #[serde(default)]
    pub label: Option<String>,
    /// The `teacher` of the cells, `{task}` replaced by the task.
    pub teacher: String,
    /// Further overrides with this teacher.
    #[serde(default)]
    pub set: toml::Table,
}

/// One variant (an ablation or a threshold) of an experiment.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantEntry {
    /// Short name.
    pub name: String,
    /// Legend entry; default the name.
    #[serde(default)]
    pub label: Option<String>,
    /// The variant's overrides.
    #[serde(default)]
    pub set: toml::Table,
}

/// An experiment file, as written.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentFile {
    /// Default: the file's stem.
    #[serde(default)]
    pub name: Option<String>,
    /// What the experiment compares (the head of `summary.md`).
    #[serde(default)]
    pub description: String,
    /// The budget in words, for `summary.md` (steps, expected wall time).
    #[serde(default)]
    pub budget: String,
    /// Tasks; default `["driving"]`.
    #[serde(default = "default_tasks")]
    pub tasks: Vec<Task>,
    /// Seeds of every cell.
    pub seeds: Vec<u64>,
    /// Overrides for every cell.
    #[serde(default)]
    pub set: toml::Table,
    /// The methods.
    pub methods: Vec<MethodEntry>,
    /// The teachers; none: the methods' own.
    #[serde(default)]
    pub teachers: Vec<TeacherEntry>,
    /// The variants; none: one, unnamed.
    #[serde(default)]
    pub variants: Vec<VariantEntry>,
    /// The command that steps a remote task's envs, started beside each remote
    /// cell's run and stopped with it: `{url}` (the run's gRPC address), `{run}`
    /// and `{seed}` are replaced, then it is split on whitespace. Example:
    /// `python3 -m ts2c train Hopper-v5 --url {url} --run {run} --seed {seed}`.
    #[serde(default)]
    pub client: Option<String>,
    /// Experiments beside this one (by name) whose finished runs of the same
    /// config stand in for this one's cells (see the module's doc).
    #[serde(default)]
    pub share: Vec<String>,
}

/// The file in a shared cell's run directory that names the run its outputs
/// were copied from.
pub const SHARED_FROM: &str = "shared_from.txt";

/// The outputs of a finished run that a shared cell takes: its config is the
/// cell's own, written anew; checkpoints, replay and logs stay where they are.
fn is_run_output(name: &str) -> bool {
    matches!(name, "metrics.csv" | report::REPORT_JSON | "report.md")
        || name.ends_with(".png")
        || name.ends_with(".svg")
}

fn default_tasks() -> Vec<Task> {
    vec![Task::Driving]
}

/// One run of a sweep: where it sits on each axis and its resolved config.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    /// The run's name and directory: `<task>-<method>[-<teacher>][-<variant>]-s<seed>`.
    pub name: String,
    /// The name without the seed: the cells averaged together.
    pub group: String,
    /// The task.
    pub task: Task,
    /// Index into [`ExperimentFile::methods`].
    pub method: usize,
    /// Index into [`ExperimentFile::teachers`], when crossed with them.
    pub teacher: Option<usize>,
    /// Index into [`ExperimentFile::variants`], when there are some.
    pub variant: Option<usize>,
    /// The seed.
    pub seed: u64,
    /// The run's config.
    pub config: TrainConfig,
}

/// Where a cell's run stands on disk.
#[derive(Clone, Debug, PartialEq)]
pub enum CellState {
    /// No run directory yet (or no config in it).
    New,
    /// Started, not finished: it continues from its checkpoints.
    Unfinished,
    /// Finished: never run again.
    Finished(Box<RunReport>),
}

/// An experiment: its file, output folder and cells.
#[derive(Clone, Debug, PartialEq)]
pub struct Experiment {
    /// The file as written.
    pub file: ExperimentFile,
    /// The experiment's name.
    pub name: String,
    /// `<file's folder>/<name>`: runs, summaries and figures.
    pub dir: PathBuf,
    /// The file's path (for messages and `summary.md`).
    pub source: PathBuf,
    /// Every cell, seed by seed.
    pub cells: Vec<Cell>,
    /// The runs folders of the experiments named in `share`, in its order.
    pub shared_runs: Vec<PathBuf>,
}

/// Names of methods, teachers and variants are joined by `-` into cell names,
/// so only the experiment's own name may contain one.
fn check_name(what: &str, name: &str) -> Result<()> {
    let dash = what == "experiment";
    let ok = !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '.' || (dash && c == '-'));
    if ok {
        Ok(())
    } else {
        let allowed = if dash { ", '-'" } else { "" };
        Err(invalid(format!(
            "{what} name {name:?}: use letters, digits, '_', '.'{allowed}"
        )))
    }
}

fn apply(table: &mut toml::Table, set: &toml::Table, task: Task) -> Result<()> {
    for (path, value) in leaves(set) {
        let value = match value {
            toml::Value::String(s) => toml::Value::String(s.replace("{task}", &task.to_string())),
            v => v,
        };
        set_path(table, &path, value)?;
    }
    Ok(())
}

impl ExperimentFile {
    /// The file at `path`, as written.
    ///
    /// # Errors
    /// [`ServiceError::Io`]; [`ServiceError::InvalidArgument`] for TOML that
    /// is not an experiment file (naming the file).
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ServiceError::io(path, e))?;
        toml::from_str(&text).map_err(|e| invalid(format!("{}: {e}", path.display())))
    }
}

impl MethodEntry {
    /// The legend entry.
    pub fn label(&self) -> &str {
        self.label.as_deref().unwrap_or(&self.name)
    }
}

impl TeacherEntry {
    /// The panel title.
    pub fn label(&self) -> &str {
        self.label.as_deref().unwrap_or(&self.name)
    }
}

impl VariantEntry {
    /// The legend entry.
    pub fn label(&self) -> &str {
        self.label.as_deref().unwrap_or(&self.name)
    }
}

impl Experiment {
    /// Reads `path` and resolves every cell's config (each is checked as
    /// `ts2c train` checks one).
    ///
    /// # Errors
    /// [`ServiceError::Io`]; [`ServiceError::InvalidArgument`] for a bad file,
    /// name or cell config (naming the cell).
    pub fn load(path: &Path) -> Result<Self> {
        let file = ExperimentFile::read(path)?;
        let stem = path
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("experiment");
        let name = file.name.clone().unwrap_or_else(|| stem.to_string());
        let dir = path.parent().unwrap_or(Path::new(".")).join(&name);
        Self::new(file, name, dir, path.to_path_buf())
    }

    /// The experiment of `file`, its output under `dir`.
    ///
    /// # Errors
    /// As [`Experiment::load`].
    pub fn new(file: ExperimentFile, name: String, dir: PathBuf, source: PathBuf) -> Result<Self> {
        check_name("experiment", &name)?;
        if file.seeds.is_empty() || file.methods.is_empty() || file.tasks.is_empty() {
            return Err(invalid(format!(
                "{}: seeds, methods and tasks must not be empty",
                source.display()
            )));
        }
        let mut names: Vec<(&str, &str)> = Vec::new();
        for (what, n) in file
            .methods
            .iter()
            .map(|m| ("method", m.name.as_str()))
            .chain(file.teachers.iter().map(|t| ("teacher", t.name.as_str())))
            .chain(file.variants.iter().map(|v| ("variant", v.name.as_str())))
        {
            check_name(what, n)?;
            if names.contains(&(what, n)) {
                return Err(invalid(format!("{what} {n:?} appears twice")));
            }
            names.push((what, n));
        }
        let mut shared_runs = Vec::new();
        for other in &file.share {
            check_name("experiment", other)?;
            let beside = dir
                .parent()
                .unwrap_or(Path::new("."))
                .join(format!("{other}.toml"));
            if *other == name || !beside.exists() {
                return Err(invalid(format!(
                    "{}: share = {other:?}: no other experiment file {} beside this one",
                    source.display(),
                    beside.display()
                )));
            }
            // Its runs are where its own name puts them (a `name` in it may differ from the stem).
            let their_name = ExperimentFile::read(&beside)?
                .name
                .unwrap_or_else(|| other.clone());
            shared_runs.push(beside.with_file_name(their_name).join("runs"));
        }
        let mut exp = Self {
            file,
            name,
            dir,
            source,
            cells: Vec::new(),
            shared_runs,
        };
        exp.cells = exp.expand()?;
        if exp.file.client.is_none()
            && let Some(c) = exp.cells.iter().find(|c| c.task == Task::Remote)
        {
            return Err(invalid(format!(
                "cell {} is of a remote task: name the command that steps its envs (`client = ...`)",
                c.name
            )));
        }
        Ok(exp)
    }

    /// The command line of the client that steps `cell`'s envs (a remote task's).
    pub fn client_command(&self, cell: &Cell) -> Option<Vec<String>> {
        let template = self.file.client.as_ref()?;
        (cell.task == Task::Remote).then(|| {
            template
                .split_whitespace()
                .map(|w| {
                    w.replace("{url}", &cell.config.grpc)
                        .replace("{run}", &cell.config.name)
                        .replace("{seed}", &cell.seed.to_string())
                })
                .collect()
        })
    }

    /// Where the cells' run directories are.
    pub fn runs_dir(&self) -> PathBuf {
        self.dir.join("runs")
    }

    /// The finished run of a shared experiment (`share`) whose config is
    /// `cell`'s but for the run's name and directory: the first in the order of
    /// `share`, then of the run directories' names. Only the config is
    /// compared: a teacher file replaced under the same name is not noticed
    /// (teachers are committed files; a new one takes a new name).
    ///
    /// # Errors
    /// [`ServiceError::Io`] for a runs folder whose entries cannot be read. A
    /// run directory whose config or report does not parse is passed over (it
    /// is not this cell's twin).
    pub fn shared_run(&self, cell: &Cell) -> Result<Option<PathBuf>> {
        for runs in &self.shared_runs {
            let Ok(entries) = std::fs::read_dir(runs) else {
                continue;
            };
            let mut dirs = Vec::new();
            for entry in entries {
                dirs.push(entry.map_err(|e| ServiceError::io(runs, e))?.path());
            }
            dirs.sort();
            for dir in dirs {
                // Finished, with a report that reads (a damaged one is not shared).
                if !matches!(report::read_report_json(&dir), Ok(Some(_))) {
                    continue;
                }
                let Ok(mut config) = read_config(&dir.join("config.toml")) else {
                    continue;
                };
                config.name.clone_from(&cell.config.name);
                config.runs_dir.clone_from(&cell.config.runs_dir);
                if config_file::differences(&config, &cell.config)?.is_empty() {
                    return Ok(Some(dir));
                }
            }
        }
        Ok(None)
    }

    fn expand(&self) -> Result<Vec<Cell>> {
        let f = &self.file;
        let variants: Vec<Option<usize>> = if f.variants.is_empty() {
            vec![None]
        } else {
            (0..f.variants.len()).map(Some).collect()
        };
        let mut cells = Vec::new();
        for &seed in &f.seeds {
            for &task in &f.tasks {
                for (mi, m) in f.methods.iter().enumerate() {
                    let teachers: Vec<Option<usize>> = if m.teachers && !f.teachers.is_empty() {
                        (0..f.teachers.len()).map(Some).collect()
                    } else {
                        vec![None]
                    };
                    let own = [None];
                    let variants = if m.variants { &variants[..] } else { &own[..] };
                    for &teacher in &teachers {
                        for &variant in variants {
                            cells.push(self.cell(task, mi, teacher, variant, seed)?);
                        }
                    }
                }
            }
        }
        Ok(cells)
    }

    fn cell(
        &self,
        task: Task,
        method: usize,
        teacher: Option<usize>,
        variant: Option<usize>,
        seed: u64,
    ) -> Result<Cell> {
        let f = &self.file;
        let m = &f.methods[method];
        let mut group = format!("{task}-{}", m.name);
        if let Some(t) = teacher {
            group = format!("{group}-{}", f.teachers[t].name);
        }
        if let Some(v) = variant {
            group = format!("{group}-{}", f.variants[v].name);
        }
        let name = format!("{group}-s{seed}");
        let path = m.config.replace("{task}", &task.to_string());
        let mut table = config_file::read_table(Path::new(&path))?;
        let context = |e: ServiceError| invalid(format!("cell {name}: {e}"));
        if task != Task::Remote {
            set_path(&mut table, "grpc", toml::Value::String(String::new())).map_err(context)?;
        }
        apply(&mut table, &f.set, task).map_err(context)?;
        apply(&mut table, &m.set, task).map_err(context)?;
        if let Some(t) = teacher {
            let t = &f.teachers[t];
            let value = toml::Value::String(t.teacher.replace("{task}", &task.to_string()));
            set_path(&mut table, "teacher", value).map_err(context)?;
            apply(&mut table, &t.set, task).map_err(context)?;
        }
        if let Some(v) = variant {
            apply(&mut table, &f.variants[v].set, task).map_err(context)?;
        }
        let runs = self.runs_dir().to_string_lossy().into_owned();
        for (key, value) in [
            ("name", toml::Value::String(name.clone())),
            ("runs_dir", toml::Value::String(runs)),
            ("seed", toml::Value::Integer(seed as i64)),
        ] {
            set_path(&mut table, key, value).map_err(context)?;
        }
        let config = config_file::from_table(table).map_err(context)?;
        if config.task != task {
            return Err(invalid(format!(
                "cell {name}: {path} is a {} config, not {task}",
                config.task
            )));
        }
        Ok(Cell {
            name,
            group,
            task,
            method,
            teacher,
            variant,
            seed,
            config,
        })
    }

    /// The cells whose name matches `pattern` (a glob: `*`, `?`, `[..]`), or all.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a pattern that does not parse.
    pub fn select(&self, pattern: Option<&str>) -> Result<Vec<&Cell>> {
        let Some(p) = pattern else {
            return Ok(self.cells.iter().collect());
        };
        let glob = glob::Pattern::new(p).map_err(|e| invalid(format!("--only {p:?}: {e}")))?;
        Ok(self
            .cells
            .iter()
            .filter(|c| glob.matches(&c.name))
            .collect())
    }
}

/// A run directory's `config.toml`.
fn read_config(path: &Path) -> Result<TrainConfig> {
    config_file::read_table(path)
        .and_then(|t| {
            toml::Value::Table(t)
                .try_into::<TrainConfig>()
                .map_err(|e| invalid(e.to_string()))
        })
        .map_err(|e| invalid(format!("{}: {e}", path.display())))
}

impl Experiment {
    /// The directory whose lock ([`crate::run::dir_lock`]) a sweep holds while it
    /// runs `cell`, so that two sweeps of one file split its runs between them.
    /// Outside the run directory, which a sweep clears to start a run again.
    pub fn cell_lock_dir(&self, cell: &Cell) -> PathBuf {
        self.dir.join("locks").join(&cell.name)
    }
}

impl Cell {
    /// The cell's run directory.
    pub fn dir(&self) -> PathBuf {
        self.config.run_dir()
    }

    /// Whether a stopped run of this cell continues from its checkpoints: it
    /// has one on disk. A BC or teacher-alone run (minutes, no checkpoints), or
    /// one stopped before its first checkpoint, starts again.
    pub fn resumable(&self) -> bool {
        self.config.resume_state().is_some_and(|p| p.exists())
    }

    /// Where the cell's run stands. A run directory whose config differs from
    /// the cell's is refused, naming each changed field: move the directory
    /// away (or restore the experiment file) to go on.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a changed config;
    /// [`ServiceError::Io`] / [`ServiceError::InvalidArgument`] for unreadable files.
    pub fn state(&self) -> Result<CellState> {
        let dir = self.dir();
        let path = dir.join("config.toml");
        if !path.exists() {
            return Ok(CellState::New);
        }
        let on_disk = read_config(&path)?;
        let changed = config_file::differences(&on_disk, &self.config)?;
        if !changed.is_empty() {
            let fields: Vec<String> = changed
                .iter()
                .map(|(p, was, now)| format!("{p} (was {was}, now {now})"))
                .collect();
            return Err(invalid(format!(
                "cell {}: the config of {} changed: {}; move the run directory away to rerun it",
                self.name,
                dir.display(),
                fields.join(", ")
            )));
        }
        Ok(match report::read_report_json(&dir)? {
            Some(r) => CellState::Finished(Box::new(r)),
            None => CellState::Unfinished,
        })
    }

    /// Takes the outputs of `from`, a finished run of the same config (see
    /// [`Experiment::shared_run`]), as this cell's: a stopped run of the cell
    /// is cleared first, the cell's own config written, and [`SHARED_FROM`]
    /// names `from`.
    ///
    /// # Errors
    /// [`ServiceError::Io`]; [`ServiceError::InvalidArgument`] when `from` has
    /// no readable `report.json`.
    pub fn take_shared(&self, from: &Path) -> Result<RunReport> {
        let report = report::read_report_json(from)?.ok_or_else(|| {
            invalid(format!(
                "{}: not a finished run (no report.json)",
                from.display()
            ))
        })?;
        let dir = self.dir();
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| ServiceError::io(&dir, e))?;
        }
        self.write_config()?;
        let note = dir.join(SHARED_FROM);
        std::fs::write(&note, format!("{}\n", from.display()))
            .map_err(|e| ServiceError::io(&note, e))?;
        let entries = std::fs::read_dir(from).map_err(|e| ServiceError::io(from, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| ServiceError::io(from, e))?;
            let name = entry.file_name();
            let Some(text) = name.to_str() else { continue };
            if is_run_output(text) && text != report::REPORT_JSON && entry.path().is_file() {
                std::fs::copy(entry.path(), dir.join(&name))
                    .map_err(|e| ServiceError::io(entry.path(), e))?;
            }
        }
        // Last, and whole or not at all: its presence marks the cell finished.
        let src = from.join(report::REPORT_JSON);
        let bytes = std::fs::read(&src).map_err(|e| ServiceError::io(&src, e))?;
        report::write_whole(&dir.join(report::REPORT_JSON), bytes)?;
        Ok(report)
    }

    /// The run this cell's outputs were copied from, when they were.
    pub fn shared_from(&self) -> Option<String> {
        let text = std::fs::read_to_string(self.dir().join(SHARED_FROM)).ok()?;
        Some(text.trim().to_string())
    }

    /// Writes the cell's config where `ts2c train --config` reads it (its run
    /// directory's `config.toml`, which the run writes again unchanged).
    ///
    /// # Errors
    /// [`ServiceError::Io`].
    pub fn write_config(&self) -> Result<PathBuf> {
        let dir = self.dir();
        std::fs::create_dir_all(&dir).map_err(|e| ServiceError::io(&dir, e))?;
        let path = dir.join("config.toml");
        let text = toml::to_string_pretty(&self.config).map_err(|e| invalid(e.to_string()))?;
        std::fs::write(&path, text).map_err(|e| ServiceError::io(&path, e))?;
        Ok(path)
    }
}
