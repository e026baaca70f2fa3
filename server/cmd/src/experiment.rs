//! `ts2c experiment FILE.toml`: runs an experiment's cells (each an ordinary
//! `ts2c train --resume` in a child process, its log in the run directory),
//! skipping finished ones and continuing stopped ones (and those another sweep
//! of the same file is running: two sweeps split the runs), and rewrites the
//! summary after each; `ts2c experiment report DIR` rebuilds the summary and
//! figures from the runs on disk.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use ts2c_server::experiment::{Cell, CellState, Experiment};
use ts2c_server::run::dir_lock::{self, Held};
use ts2c_server::run::report;

use crate::cli;
use crate::out::say;

/// Arguments of `ts2c experiment`.
#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub(crate) struct ExperimentArgs {
    #[command(subcommand)]
    command: Option<ExperimentCommand>,
    /// The experiment file (experiments/*.toml).
    file: Option<PathBuf>,
    /// Runs at a time, each with an equal share of the cores for its math. Default: one
    /// run per core, one thread each (on 2 cores two driving runs side by side finished in
    /// 292 s what one after the other at two threads each took 404 s for).
    #[arg(long)]
    jobs: Option<usize>,
    /// Math threads of each run. Default: the cores shared out among the `--jobs` runs.
    /// Give 1 when something else (another sweep) shares the machine: runs with more
    /// threads than free cores wait on each other's preempted halves.
    #[arg(long)]
    threads: Option<usize>,
    /// Only the cells whose name matches this glob (e.g. `driving-ts2c-*-s0`).
    #[arg(long)]
    only: Option<String>,
    /// List the cells and where each stands; run nothing.
    #[arg(long)]
    list: bool,
}

#[derive(Subcommand)]
enum ExperimentCommand {
    /// Rebuild `summary.csv`, `summary.md` and the figures from an experiment's
    /// run outputs (`metrics.csv`, `report.json`), without running anything.
    Report {
        /// The experiment's folder (`experiments/<name>`, next to `<name>.toml`) or its file.
        path: PathBuf,
    },
}

pub(crate) fn run(args: &ExperimentArgs) -> anyhow::Result<()> {
    match (&args.command, &args.file) {
        (Some(ExperimentCommand::Report { path }), _) => report_only(path),
        (None, Some(file)) => sweep(args, file),
        (None, None) => bail!("give an experiment file (experiments/*.toml), or `report DIR`"),
    }
}

/// The experiment file of `path`: the file itself, or `<dir>.toml` beside a folder.
fn experiment_file(path: &Path) -> anyhow::Result<PathBuf> {
    if path.extension().is_some_and(|e| e == "toml") {
        return Ok(path.to_path_buf());
    }
    let file = path.with_extension("toml");
    if file.exists() {
        Ok(file)
    } else {
        bail!(
            "no experiment file {} for {}",
            file.display(),
            path.display()
        )
    }
}

fn report_only(path: &Path) -> anyhow::Result<()> {
    let exp = Experiment::load(&experiment_file(path)?)?;
    for f in exp.write_summary().context("writing the summary")? {
        say!("{}", f.display());
    }
    Ok(())
}

/// A cell running in a child process.
struct Running<'a> {
    cell: &'a Cell,
    child: Child,
    /// The client stepping a remote task's envs, while it runs.
    client: Option<Child>,
    /// When a failed client is to be started again.
    client_restart_at: Option<Instant>,
    /// How often the client was started again.
    client_restarts: u32,
    /// The client failed past its restarts: the run was asked to stop.
    client_failed: bool,
    started: Instant,
}

/// How often a remote cell's failed client is started again before the run is
/// stopped: its session resumes on the server where it stood (a client killed
/// mid-episode loses and repeats nothing), so a client that died of something
/// passing (a machine stalled past the server's deadlines, a crash) does not
/// end a run hours long; one that fails for good fails each time.
const CLIENT_RESTARTS: u32 = 3;

/// Seconds per env step of the finished runs of each kind of run (task and
/// method), for the time left; all finished runs when a kind has none yet.
struct Speed(Vec<(String, f64, f64)>);

fn kind(cell: &Cell) -> String {
    format!("{}-{}", cell.task, cell.config.method.name())
}

impl Speed {
    fn add(&mut self, cell: &Cell, r: &report::RunReport) {
        if r.env_steps > 0 && r.wall_s > 0.0 {
            self.0.push((kind(cell), r.wall_s, r.env_steps as f64));
        }
    }

    fn seconds_per_step(&self, cell: &Cell) -> Option<f64> {
        let k = kind(cell);
        let (mut w, mut s) = (0.0, 0.0);
        for (kk, wall, steps) in &self.0 {
            if *kk == k {
                w += wall;
                s += steps;
            }
        }
        if s == 0.0 {
            w = self.0.iter().map(|e| e.1).sum();
            s = self.0.iter().map(|e| e.2).sum();
        }
        (s > 0.0).then(|| w / s)
    }
}

fn steps_done(cell: &Cell) -> u64 {
    report::read_rows(&cell.dir().join("metrics.csv"))
        .ok()
        .and_then(|rows| rows.last().map(|r| r.step))
        .unwrap_or(0)
}

fn duration(s: f64) -> String {
    let s = s.max(0.0) as u64;
    if s >= 3600 {
        format!("{} h {:02} min", s / 3600, (s % 3600) / 60)
    } else {
        format!("{} min {:02} s", s / 60, s % 60)
    }
}

fn sweep(args: &ExperimentArgs, file: &Path) -> anyhow::Result<()> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let jobs = args.jobs.unwrap_or(cores);
    if jobs == 0 {
        bail!("--jobs must be at least 1");
    }
    let exp = Experiment::load(file)?;
    let cells = exp.select(args.only.as_deref())?;
    if cells.is_empty() {
        bail!("no cell of {} matches {:?}", exp.name, args.only);
    }
    // A remote cell's client dials its config's gRPC address: one at a time.
    let remote = cells.iter().any(|c| exp.client_command(c).is_some());
    if remote && jobs > 1 {
        if args.jobs.is_some() {
            bail!(
                "remote cells run one at a time (their clients dial the run's gRPC address): --jobs 1"
            );
        }
        eprintln!("[ts2c experiment] remote cells: one run at a time");
    }
    let jobs = if remote { 1 } else { jobs };
    let threads = match args.threads {
        Some(0) => bail!("--threads must be at least 1"),
        Some(t) => t,
        None => (cores / jobs).max(1),
    };
    let mut speed = Speed(Vec::new());
    let (mut todo, mut changed, mut finished) = (Vec::new(), Vec::new(), 0usize);
    if args.list {
        for &cell in &cells {
            let state = match cell.state() {
                Ok(CellState::Finished(r)) => format!(
                    "finished: test reward {:.1}, {:.0} s{}",
                    r.student.reward,
                    r.wall_s,
                    cell.shared_from()
                        .map(|from| format!(" (shared from {from})"))
                        .unwrap_or_default()
                ),
                Ok(state) => match exp.shared_run(cell)? {
                    Some(from) => format!("to be shared from {}", from.display()),
                    None if state == CellState::Unfinished => {
                        format!("stopped at step {}", steps_done(cell))
                    }
                    None => "not started".into(),
                },
                Err(e) => format!("refused: {e}"),
            };
            say!("{}  {state}", cell.name);
        }
        return Ok(());
    }
    let mut waiting = Vec::new();
    for &cell in &cells {
        match cell.state() {
            Ok(CellState::Finished(r)) => {
                speed.add(cell, &r);
                finished += 1;
            }
            Ok(state) => waiting.push((cell, state)),
            Err(e) => changed.push(e.to_string()),
        }
    }
    if !changed.is_empty() {
        bail!("{}", changed.join("\n"));
    }
    for (cell, state) in waiting {
        // Copying a twin's outputs clears the run directory: only under the cell's
        // lock, never under a sweep beside this one that is running it.
        let lock = exp.cell_lock_dir(cell);
        let shared = dir_lock::try_hold(&lock, "sweep")? == Held::Here && take_shared(&exp, cell)?;
        dir_lock::release(&lock);
        if shared {
            finished += 1;
        } else {
            todo.push((cell, state));
        }
    }
    let total = cells.len();
    eprintln!(
        "[ts2c experiment] {}: {total} runs, {finished} finished, {} to run ({} continue from where they stopped), {} at a time, {threads} math threads each",
        exp.name,
        todo.len(),
        todo.iter()
            .filter(|(c, s)| *s == CellState::Unfinished && c.resumable())
            .count(),
        jobs
    );
    let stop = Arc::new(AtomicBool::new(false));
    watch_signals(stop.clone())?;
    let exe = std::env::current_exe().context("locating the ts2c binary")?;
    let mut queue = todo.into_iter();
    let mut running: Vec<Running<'_>> = Vec::new();
    let mut failed: Vec<String> = Vec::new();
    // Cells a sweep beside this one is running: tried again each round, until they
    // are finished (by it) or free (it stopped: this one runs them).
    let mut deferred: Vec<&Cell> = Vec::new();
    let mut announced = std::collections::BTreeSet::new();
    let mut signalled = false;
    loop {
        let mut held_elsewhere = Vec::new();
        while !stop.load(Ordering::Relaxed) && running.len() < jobs {
            let Some(cell) = deferred.pop().or_else(|| queue.next().map(|(c, _)| c)) else {
                break;
            };
            match claim(&exp, cell, &mut speed)? {
                Claim::Finished => finished += 1,
                Claim::Elsewhere(holder) => {
                    if announced.insert(cell.name.clone()) {
                        eprintln!(
                            "[ts2c experiment] {} is being run by {holder} (a sweep beside this \
                             one): waiting for it",
                            cell.name
                        );
                    }
                    held_elsewhere.push(cell);
                }
                Claim::Run(state) => running.push(start(&exe, &exp, cell, &state, threads)?),
            }
        }
        deferred.extend(held_elsewhere);
        if running.is_empty() && (deferred.is_empty() || stop.load(Ordering::Relaxed)) {
            break;
        }
        if stop.load(Ordering::Relaxed) && !signalled {
            signalled = true;
            eprintln!(
                "[ts2c experiment] stopping: the runs checkpoint; the same command continues them"
            );
            for r in &running {
                terminate(&r.child);
            }
        }
        std::thread::sleep(Duration::from_millis(300));
        let mut i = 0;
        while i < running.len() {
            watch_client(&exp, &mut running[i], signalled)?;
            let Some(status) = running[i].child.try_wait()? else {
                i += 1;
                continue;
            };
            let mut r = running.swap_remove(i);
            stop_client(&mut r);
            // Its run has exited: a sweep beside this one may take the cell now.
            dir_lock::release(&exp.cell_lock_dir(r.cell));
            match report::read_report_json(&r.cell.dir())? {
                Some(rep) if status.success() => {
                    finished += 1;
                    speed.add(r.cell, &rep);
                    let left: f64 = queue
                        .as_slice()
                        .iter()
                        .map(|(c, _)| c)
                        .chain(running.iter().map(|r| &r.cell))
                        .map(|c| {
                            let steps = c.config.total_steps.saturating_sub(steps_done(c));
                            speed.seconds_per_step(c).unwrap_or(0.0) * steps as f64
                        })
                        .sum::<f64>()
                        / jobs as f64;
                    eprintln!(
                        "[ts2c experiment] {finished}/{total} done: {} in {}, test reward {:.1} \
                         (teacher {:.1}); {} left, about {} to go",
                        r.cell.name,
                        duration(r.started.elapsed().as_secs_f64()),
                        rep.student.reward,
                        rep.teacher.reward,
                        total - finished,
                        duration(left),
                    );
                    exp.write_summary().context("writing the summary")?;
                }
                _ if signalled && !r.client_failed => {
                    eprintln!("[ts2c experiment] {} stopped", r.cell.name)
                }
                _ => {
                    let log = r.cell.dir().join("train.log");
                    eprintln!(
                        "[ts2c experiment] {} failed ({status}); its log: {}",
                        r.cell.name,
                        log.display()
                    );
                    failed.push(r.cell.name.clone());
                }
            }
        }
    }
    if signalled || stop.load(Ordering::Relaxed) {
        bail!("stopped by a signal: {finished}/{total} runs finished");
    }
    if !failed.is_empty() {
        bail!("{} runs failed: {}", failed.len(), failed.join(", "));
    }
    exp.write_summary().context("writing the summary")?;
    eprintln!(
        "[ts2c experiment] {}: all {total} runs finished; summary in {}",
        exp.name,
        exp.dir.join("summary.md").display()
    );
    Ok(())
}

/// What a sweep may do with a cell it comes to.
enum Claim {
    /// It is finished: by a sweep beside this one, or shared from another experiment.
    Finished,
    /// A sweep beside this one is running it (the holder, for the message).
    Elsewhere(String),
    /// It is this sweep's to run, from where it stands.
    Run(CellState),
}

/// Takes `cell` for this sweep unless it is finished or another sweep of the
/// same file holds it; its state is read again once it is this sweep's.
fn claim(exp: &Experiment, cell: &Cell, speed: &mut Speed) -> anyhow::Result<Claim> {
    if let Ok(CellState::Finished(r)) = cell.state() {
        speed.add(cell, &r);
        return Ok(Claim::Finished);
    }
    let lock = exp.cell_lock_dir(cell);
    if let Held::Elsewhere(holder) = dir_lock::try_hold(&lock, "sweep")? {
        return Ok(Claim::Elsewhere(holder));
    }
    // Its twin may have finished since (another sweep beside this one).
    if take_shared(exp, cell)? {
        dir_lock::release(&lock);
        exp.write_summary().context("writing the summary")?;
        return Ok(Claim::Finished);
    }
    Ok(match cell.state()? {
        CellState::Finished(r) => {
            dir_lock::release(&lock);
            speed.add(cell, &r);
            Claim::Finished
        }
        state => Claim::Run(state),
    })
}

/// Takes the outputs of a shared experiment's finished run of `cell`'s config,
/// if there is one (the cell is then finished without running).
fn take_shared(exp: &Experiment, cell: &Cell) -> anyhow::Result<bool> {
    let Some(from) = exp.shared_run(cell)? else {
        return Ok(false);
    };
    let report = cell
        .take_shared(&from)
        .with_context(|| format!("sharing {} with {}", from.display(), cell.name))?;
    eprintln!(
        "[ts2c experiment] {}: shared from {} (the same config; test reward {:.1})",
        cell.name,
        from.display(),
        report.student.reward
    );
    Ok(true)
}

/// A remote cell's client that exited: a failed one is started again after
/// 2, 4, 8 s ([`CLIENT_RESTARTS`] times), then its run is stopped (it would
/// wait for steps no one sends); a client done before its run, or one that
/// ends while the sweep is `stopping` (its run is), is left be.
fn watch_client(exp: &Experiment, r: &mut Running<'_>, stopping: bool) -> anyhow::Result<()> {
    if stopping {
        r.client_restart_at = None;
    }
    if r.client_restart_at.is_some_and(|at| Instant::now() >= at) {
        r.client_restart_at = None;
        r.client = spawn_client(exp, r.cell)?;
    }
    let Some(client) = &mut r.client else {
        return Ok(());
    };
    let Some(status) = client.try_wait()? else {
        return Ok(());
    };
    r.client = None;
    if status.success() || stopping {
        return Ok(());
    }
    let log = r.cell.dir().join("client.log");
    if r.client_restarts < CLIENT_RESTARTS {
        r.client_restarts += 1;
        let wait = Duration::from_secs(1 << r.client_restarts);
        eprintln!(
            "[ts2c experiment] the client of {} failed ({status}); starting it again in {} s \
             ({} of {CLIENT_RESTARTS}); its log: {}",
            r.cell.name,
            wait.as_secs(),
            r.client_restarts,
            log.display()
        );
        r.client_restart_at = Some(Instant::now() + wait);
        return Ok(());
    }
    eprintln!(
        "[ts2c experiment] the client of {} failed ({status}) after {CLIENT_RESTARTS} restarts; \
         stopping the run; its log: {}",
        r.cell.name,
        log.display()
    );
    r.client_failed = true;
    terminate(&r.child);
    Ok(())
}

/// Starts a remote cell's client (none for other tasks), its output appended
/// to `client.log` in the run directory.
fn spawn_client(exp: &Experiment, cell: &Cell) -> anyhow::Result<Option<Child>> {
    let Some(argv) = exp.client_command(cell) else {
        return Ok(None);
    };
    let Some((program, args)) = argv.split_first() else {
        bail!("the experiment's client command is empty");
    };
    let mut cmd = Command::new(program);
    cmd.args(args);
    let child = spawn_logged(cmd, &cell.dir().join("client.log"))
        .with_context(|| format!("starting the client {}", argv.join(" ")))?;
    Ok(Some(child))
}

/// Spawns `cmd` with no input, its output appended to `log`, and SIGTERM
/// should the sweep die.
fn spawn_logged(mut cmd: Command, log: &Path) -> anyhow::Result<Child> {
    let log = append_to(log)?;
    cmd.stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    die_with_parent(&mut cmd);
    Ok(cmd.spawn()?)
}

/// Stops a remote cell's client once its run has ended.
fn stop_client(r: &mut Running<'_>) {
    if let Some(mut client) = r.client.take() {
        terminate(&client);
        let deadline = Instant::now() + Duration::from_secs(10);
        while matches!(client.try_wait(), Ok(None)) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = client.kill();
        let _ = client.wait();
    }
}

/// A log file opened for appending (a continued run's output follows its earlier one).
fn append_to(path: &Path) -> anyhow::Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))
}

/// Starts `cell` as `ts2c train --config <run dir>/config.toml --resume`, its
/// output appended to `train.log` in the run directory, and a remote task's
/// client beside it (its output in `client.log`). A stopped run that
/// cannot resume (BC, the teacher alone: minutes long) starts again.
fn start<'a>(
    exe: &Path,
    exp: &Experiment,
    cell: &'a Cell,
    state: &CellState,
    threads: usize,
) -> anyhow::Result<Running<'a>> {
    let dir = cell.dir();
    if *state == CellState::Unfinished && !cell.resumable() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    let config = cell.write_config()?;
    let log_path = dir.join("train.log");
    let mut cmd = Command::new(exe);
    cmd.arg("train")
        .arg("--config")
        .arg(&config)
        .arg("--resume")
        .env("RAYON_NUM_THREADS", threads.to_string());
    if let Some(fd) = dir_lock::held_fd(&exp.cell_lock_dir(cell)) {
        share_lock_with(&mut cmd, fd);
    }
    let child =
        spawn_logged(cmd, &log_path).with_context(|| format!("starting {}", exe.display()))?;
    let client = spawn_client(exp, cell)?;
    eprintln!(
        "[ts2c experiment] {} {} (log: {})",
        if *state == CellState::Unfinished && cell.resumable() {
            "continuing"
        } else {
            "starting"
        },
        cell.name,
        log_path.display()
    );
    Ok(Running {
        cell,
        child,
        client,
        client_restart_at: None,
        client_restarts: 0,
        client_failed: false,
        started: Instant::now(),
    })
}

/// The run holds its cell's lock with the sweep ([`dir_lock::held_fd`]), so
/// that the cell stays taken until the run has exited too: a sweep killed first
/// leaves its run checkpointing on its SIGTERM, which a sweep started at once
/// must not run beside.
fn share_lock_with(cmd: &mut Command, fd: std::os::fd::RawFd) {
    use std::os::unix::process::CommandExt;
    // SAFETY: fcntl(F_SETFD) is async-signal-safe and changes only the child's
    // own descriptor table (clearing close-on-exec), between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            if libc::fcntl(fd, libc::F_SETFD, 0) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
}

/// A run gets SIGTERM when the experiment process dies, even by SIGKILL, so
/// no run goes on unwatched (and it checkpoints on the way out).
#[cfg(target_os = "linux")]
fn die_with_parent(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: prctl(PR_SET_PDEATHSIG) is async-signal-safe and touches only
    // the child's own process attributes, between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn die_with_parent(_: &mut Command) {}

/// Asks a run to checkpoint and stop (SIGTERM).
fn terminate(child: &Child) {
    #[cfg(unix)]
    {
        if let Ok(pid) = libc::pid_t::try_from(child.id()) {
            // SAFETY: kill(2) on a child we spawned and have not reaped.
            unsafe {
                libc::kill(pid, libc::SIGTERM);
            }
        }
    }
    #[cfg(not(unix))]
    let _ = child;
}

/// Sets `stop` on SIGINT or SIGTERM.
fn watch_signals(stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the signal watcher")?;
    std::thread::Builder::new()
        .name("ts2c-signals".into())
        .spawn(move || {
            rt.block_on(cli::shutdown_signal());
            stop.store(true, Ordering::Relaxed);
        })
        .context("starting the signal watcher")?;
    Ok(())
}
