//! `ts2c bench learn`: throughput of the learning core on synthetic batches.
//!
//! Each figure is measured at every requested thread count in the same run, so
//! ratios between them are meaningful on a shared, noisy machine.

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, ValueEnum};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use ts2c_core::{Batch, EnsembleConfig, EnsembleValues, NextAction, QEnsemble, Sac, SacConfig};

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
}

#[derive(Clone, Copy, ValueEnum)]
enum Suite {
    /// SAC and ensemble updates, ensemble inference.
    Learn,
    /// Driving env steps per second on one core, and reset time.
    Sim,
    /// Arbiter decisions over zenoh and gRPC on loopback.
    Decide,
}

/// One reported figure; the field names are a contract (`ts2c bench ... --json`).
#[derive(Serialize)]
pub(crate) struct Figure {
    pub(crate) bench: &'static str,
    pub(crate) value: f64,
    pub(crate) unit: &'static str,
    pub(crate) threads: usize,
}

pub(crate) fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let budget = Duration::from_secs_f64(args.seconds);
    match args.suite {
        // The env steps on one core by construction; the thread list does not apply.
        Suite::Sim => return print_figures(&sim(budget)?, args.json),
        // The arbiter uses the default pool (both cores for the ensemble).
        Suite::Decide => return print_figures(&crate::bench_decide::run(budget)?, args.json),
        Suite::Learn => {}
    }
    for &threads in &args.threads {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .context("building the thread pool")?;
        print_figures(&pool.install(|| learn(threads, budget))?, args.json)?;
    }
    Ok(())
}

fn print_figures(figures: &[Figure], json: bool) -> anyhow::Result<()> {
    for f in figures {
        if json {
            println!("{}", serde_json::to_string(f)?);
        } else {
            println!(
                "{:<28} {:>10.1} {:<10} threads={}",
                f.bench, f.value, f.unit, f.threads
            );
        }
    }
    Ok(())
}

/// Driving scenes: one env, default traffic, 259-d observation, random actions, resets included.
fn sim(budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let cfg = ts2c_sim::driving::DrivingConfig::default();
    // Size the run from a short probe so it lasts about `budget`.
    let probe = ts2c_sim::driving::bench(&cfg, 2_000, 10, 0)?;
    let steps = ((probe.driving_steps_per_s * budget.as_secs_f64()) as usize).max(10_000);
    let report = ts2c_sim::driving::bench(&cfg, steps, 500, 1)?;
    Ok(vec![
        Figure {
            bench: "driving_steps_per_s",
            value: report.driving_steps_per_s,
            unit: "steps/s",
            threads: 1,
        },
        Figure {
            bench: "driving_reset_ms",
            value: report.driving_reset_ms,
            unit: "ms",
            threads: 1,
        },
    ])
}

fn random_batch(rng: &mut ChaCha8Rng, size: usize, obs_dim: usize, act_dim: usize) -> Batch<f32> {
    let mut b = Batch::zeros(size, obs_dim, act_dim);
    for v in b.obs.iter_mut().chain(b.next_obs.iter_mut()) {
        *v = rng.random_range(-1.0..1.0);
    }
    for v in b.action.iter_mut() {
        *v = rng.random_range(-1.0..1.0);
    }
    for v in b.reward.iter_mut() {
        *v = rng.random_range(-1.0..1.0);
    }
    for (i, v) in b.takeover_next.iter_mut().enumerate() {
        *v = if i % 20 == 0 { 1.0 } else { 0.0 };
    }
    b
}

/// Calls `step` repeatedly for `budget` after a short warm-up; returns calls per second.
fn rate(budget: Duration, mut step: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> {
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

/// Default SAC updates per second on a synthetic batch of 256.
pub(crate) fn sac_update_rate(
    rng: &mut ChaCha8Rng,
    obs_dim: usize,
    act_dim: usize,
    budget: Duration,
) -> anyhow::Result<f64> {
    let mut sac: Sac<f32> = Sac::new(obs_dim, act_dim, SacConfig::default(), 0)?;
    let batch = random_batch(rng, 256, obs_dim, act_dim);
    rate(budget, || {
        sac.update(&batch)?;
        Ok(())
    })
}

fn learn(threads: usize, budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut out = Vec::new();
    for (name, obs_dim, act_dim) in [("sac_update_obs259", 259, 2), ("sac_update_pendulum", 3, 1)] {
        let value = sac_update_rate(&mut rng, obs_dim, act_dim, budget)?;
        out.push(Figure {
            bench: name,
            value,
            unit: "updates/s",
            threads,
        });
    }
    let mut ens: QEnsemble<f32> = QEnsemble::new(259, 2, EnsembleConfig::default(), 0)?;
    let batch = random_batch(&mut rng, 256, 259, 2);
    let teacher_actions = batch.action.clone();
    let value = rate(budget, || {
        let mut teacher = |_: &[f32], _: usize, a: &mut [f32]| a.copy_from_slice(&teacher_actions);
        ens.update(&batch, NextAction::Teacher(&mut teacher))?;
        Ok(())
    })?;
    out.push(Figure {
        bench: "ensemble10_update_obs259",
        value,
        unit: "updates/s",
        threads,
    });

    let query = random_batch(&mut rng, 16, 259, 2);
    let mut values = EnsembleValues::default();
    let mut lat = Vec::new();
    let start = Instant::now();
    for i in 0.. {
        let t = Instant::now();
        ens.evaluate(&query.obs, &query.action, 16, &mut values)?;
        if i >= 20 {
            lat.push(t.elapsed().as_secs_f64() * 1e6);
        }
        if start.elapsed() > budget && lat.len() >= 100 {
            break;
        }
    }
    lat.sort_by(f64::total_cmp);
    let pct = |p: f64| lat[((lat.len() - 1) as f64 * p).round() as usize];
    out.push(Figure {
        bench: "ensemble10_eval16_p50_us",
        value: pct(0.5),
        unit: "us",
        threads,
    });
    out.push(Figure {
        bench: "ensemble10_eval16_p99_us",
        value: pct(0.99),
        unit: "us",
        threads,
    });
    Ok(out)
}
