//! `ts2c`: one binary for every role; each subcommand lives in its own module.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod bench;

/// Guarded policy optimisation with imperfect teachers.
#[derive(Parser)]
#[command(name = "ts2c", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Measure speed (one JSON object per line with --json).
    Bench(bench::BenchArgs),
}

fn run() -> anyhow::Result<ExitCode> {
    let cli = Cli::parse();
    match cli.command {
        Command::Bench(args) => bench::run(&args)?,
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
