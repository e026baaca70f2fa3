//! `ts2c train`: every role in this process (the embedded default).

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use ts2c_server::run::{self, Progress};

use crate::cli::{self, ConfigArgs};
use crate::out::say;

/// Arguments of `ts2c train`.
#[derive(Args)]
pub(crate) struct TrainArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Continue from the run's checkpoints (`runs/<name>/checkpoints/{learner,arbiter}/`) when
    /// there are some. Without it, a run directory that already holds a run is refused (the
    /// role processes resume by default instead: a supervisor restarts them without flags).
    #[arg(long)]
    resume: bool,
}

/// A progress bar over env steps on stderr; lines (evaluations) print above it.
pub(crate) fn progress_bar() -> ProgressBar {
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "[ts2c] {bar:40} {pos}/{len} env steps  {per_sec}  eta {eta}  {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// Shows `p` on `bar`.
pub(crate) fn show(bar: &ProgressBar, p: Progress<'_>) {
    match p {
        Progress::Steps(done, total) => {
            bar.set_length(total);
            bar.set_position(done);
        }
        // A hidden bar (stderr is not a terminal) drops println: print the line ourselves.
        Progress::Line(line) if bar.is_hidden() => eprintln!("[ts2c] {line}"),
        Progress::Line(line) => bar.println(format!("[ts2c] {line}")),
    }
}

pub(crate) fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let cfg = args.config.load()?;
    let bar = progress_bar();
    let report = cli::runtime()?
        .block_on(run::train(&cfg, args.resume, cli::shutdown_signal(), |p| {
            show(&bar, p)
        }))
        .context("training")?;
    bar.finish_and_clear();
    say!("{}", serde_json::to_string(&report)?);
    eprintln!("[ts2c] report: {}", report.dir.join("report.md").display());
    Ok(())
}
