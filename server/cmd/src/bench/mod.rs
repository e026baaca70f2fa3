//! `ts2c bench learn|sim|decide|load`: speed of the learning core, the scenes and the services.
//!
//! Each figure is measured at every requested thread count in the same run, so
//! ratios between them are meaningful on a shared, noisy machine.

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, ValueEnum};
use serde::Serialize;

use crate::out::say;

mod decide;
mod learn;
mod load;
mod sim;

/// Arguments of `ts2c bench`.
#[derive(Args)]
pub(crate) struct BenchArgs {
    /// What to measure.
    suite: Suite,
    /// Print one JSON object per line: {"bench", "value", "unit", "threads"}.
    #[arg(long)]
    json: bool,
    /// Thread counts to measure at (comma separated).
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    /// Seconds of timed work per figure.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// `load`: concurrent gRPC clients to measure at (comma separated).
    #[arg(long, value_delimiter = ',', default_value = "1,8,64,256")]
    clients: Vec<usize>,
}

#[derive(Clone, Copy, ValueEnum)]
enum Suite {
    /// SAC and ensemble updates, ensemble inference.
    Learn,
    /// Driving env steps per second on one core, and reset time.
    Sim,
    /// Arbiter decisions over zenoh and gRPC on loopback.
    Decide,
    /// Concurrent gRPC clients calling `Decide` against one arbiter.
    Load,
}

/// One reported figure; the field names are a contract (`ts2c bench ... --json`).
#[derive(Serialize)]
pub(crate) struct Figure {
    pub(crate) bench: String,
    pub(crate) value: f64,
    pub(crate) unit: &'static str,
    pub(crate) threads: usize,
}

pub(crate) fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let budget = Duration::from_secs_f64(args.seconds);
    match args.suite {
        // The env steps on one core by construction; the thread list does not apply.
        Suite::Sim => return print_figures(&sim::run(budget)?, args.json),
        // The arbiter uses the default pool (both cores for the ensemble).
        Suite::Decide => return print_figures(&decide::run(budget)?, args.json),
        Suite::Load => return print_figures(&load::run(&args.clients, budget)?, args.json),
        Suite::Learn => {}
    }
    for &threads in &args.threads {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .context("building the thread pool")?;
        print_figures(&pool.install(|| learn::run(threads, budget))?, args.json)?;
    }
    Ok(())
}

fn print_figures(figures: &[Figure], json: bool) -> anyhow::Result<()> {
    for f in figures {
        if json {
            say!("{}", serde_json::to_string(f)?);
        } else {
            say!(
                "{:<28} {:>10.1} {:<10} threads={}",
                f.bench,
                f.value,
                f.unit,
                f.threads
            );
        }
    }
    Ok(())
}

/// Calls `step` repeatedly for `budget` after a short warm-up; returns calls per second.
pub(crate) fn rate(
    budget: Duration,
    mut step: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<f64> {
    for _ in 0..5 {
        step()?;
    }
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed() < budget {
        step()?;
        n += 1;
    }
    Ok(n as f64 / start.elapsed().as_secs_f64())
}

pub(crate) use ts2c_server::roles::calibration::quantile as percentile;
