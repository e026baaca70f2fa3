//! `ts2c`: one binary for every role; each subcommand lives in its own module.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod bench;
mod cli;
mod eval;
mod experiment;
mod out;
mod render;
mod roles;
mod teacher;
mod teacher_train;
mod train;

/// Guarded policy optimisation with imperfect teachers.
#[derive(Parser)]
#[command(name = "ts2c", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print the resolved run config (defaults, `--config FILE`, `--set` overrides) as TOML.
    Config(cli::ConfigArgs),
    /// Measure speed (one JSON object per line with --json).
    Bench(bench::BenchArgs),
    /// Score a built-in teacher or a policy checkpoint on held-out seeds.
    Eval(eval::EvalArgs),
    /// Draw an episode (GIF) or a scene (PNG) from above.
    Render(render::RenderArgs),
    /// Train with every role in this process (the embedded default).
    Train(train::TrainArgs),
    /// Run an experiment (a sweep of runs over methods, teachers, variants and seeds;
    /// resumable), or rebuild its summary and figures (`ts2c experiment report DIR`).
    Experiment(experiment::ExperimentArgs),
    /// Run a run's arbiter (teacher, Q-ensemble, intervention rule) as its own process.
    Arbiter(roles::ArbiterArgs),
    /// Run a run's learner (replay store, SAC student, recorder, evaluator) as its own process.
    Learner(roles::LearnerArgs),
    /// Run one of a run's simulator workers as its own process.
    Worker(roles::WorkerArgs),
    /// Run a zenoh router the roles of a run on several hosts all dial (one endpoint each).
    Router(roles::RouterArgs),
    /// Serve a web page that joins a run: a live view of one env and a dashboard of its curves.
    Web(roles::WebArgs),
    /// Run an external teacher that dials into an arbiter (`ts2c teacher serve`), or train one (`ts2c teacher train`).
    Teacher(teacher::TeacherArgs),
}

fn run() -> anyhow::Result<ExitCode> {
    let cli = Cli::parse();
    // Logs go to stderr; RUST_LOG overrides the default of warnings and errors.
    // zenoh's router warns that gossip is off on every session: ts2c turns it off on
    // purpose (peers only use the explicit endpoints), so that notice is silenced.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn,zenoh::net::routing=error"));
    // Colour only on a terminal: logs sent to a file or a pipe stay plain text.
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(std::io::stderr)
        .init();
    // The math threads (the learner's updates and the ensemble's members, RAYON_NUM_THREADS
    // of them) under a name of their own: unnamed, they take the name of the role
    // that first used the pool, and a profile books the learner's updates to it.
    let math = rayon::ThreadPoolBuilder::new().thread_name(|i| format!("ts2c-math-{i}"));
    if let Err(e) = math.build_global() {
        tracing::debug!("math threads already started: {e}");
    }
    match cli.command {
        Command::Config(args) => out::say!("{}", toml::to_string_pretty(&args.load()?)?.trim_end()),
        Command::Bench(args) => bench::run(&args)?,
        Command::Eval(args) => eval::run(&args)?,
        Command::Render(args) => render::run(&args)?,
        Command::Train(args) => train::run(&args)?,
        Command::Experiment(args) => experiment::run(&args)?,
        Command::Teacher(args) => teacher::run(&args)?,
        Command::Arbiter(args) => roles::arbiter(&args)?,
        Command::Learner(args) => roles::learner(&args)?,
        Command::Worker(args) => roles::worker(&args)?,
        Command::Router(args) => roles::router(&args)?,
        Command::Web(args) => roles::web(&args)?,
    }
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    match run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("ts2c: {e:#}");
            ExitCode::FAILURE
        }
    }
}
