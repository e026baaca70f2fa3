//! `ts2c bench load`: N concurrent gRPC clients (each on its own connection,
//! one call in flight) calling `Arbiter.Decide` at batch 1 for a bounded time
//! against one arbiter (the default ensemble of 10 critics, obs 259 / act 2),
//! at each client count in turn: decisions per second, latency p50 / p99 of
//! the answered calls, calls refused with RESOURCE_EXHAUSTED (the arbiter's
//! queue of 64 is full) or failed otherwise, and the process's resident memory
//! before and after (the arbiter runs in this process). Then a training run's
//! own env steps per second (an embedded Pendulum run, gRPC on loopback) alone
//! and with the largest client count calling `Decide` against its arbiter.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use ts2c_core::RuleConfig;
use ts2c_proto::v1 as pb;
use ts2c_proto::v1::arbiter_client::ArbiterClient;

use super::{Figure, percentile};

use super::decide::OBS;

/// Runs every client count of `clients` for `budget` each.
pub(crate) fn run(clients: &[usize], budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let rt = crate::cli::runtime()?;
    let mut out = rt.block_on(measure(clients, budget))?;
    let most = clients.iter().copied().max().unwrap_or(0);
    // About `budget` of steps after warmup at ~400 steps/s (at least 300).
    let after_warmup = (budget.as_secs_f64() * 400.0).max(300.0) as u64;
    let alone = rt.block_on(train_under_load(0, after_warmup))?;
    let loaded = rt.block_on(train_under_load(most, after_warmup))?;
    out.push(figure("train_steps_per_s_alone".into(), alone, "steps/s"));
    out.push(figure(
        format!("train_steps_per_s_c{most}"),
        loaded,
        "steps/s",
    ));
    out.push(figure(
        format!("train_under_c{most}_ratio"),
        loaded / alone,
        "ratio",
    ));
    Ok(out)
}

/// Env steps per second after warmup of a short embedded Pendulum run while
/// `clients` outside clients call `Decide` (batch 1, `env_steps = false`) on its gRPC port.
async fn train_under_load(clients: usize, after_warmup: u64) -> anyhow::Result<f64> {
    let runs =
        std::env::temp_dir().join(format!("ts2c-bench-load-{}-{clients}", std::process::id()));
    let port = ts2c_server::zenoh::free_loopback_port()?;
    let cfg = ts2c_server::run::TrainConfig {
        name: "bench-load".into(),
        runs_dir: runs.clone(),
        task: ts2c_server::run::Task::Pendulum,
        teacher: "pendulum-mediocre".into(),
        rule: RuleConfig::ts2c(),
        total_steps: 500 + after_warmup,
        num_envs: 1,
        warmup_steps: 500,
        eval_every: u64::MAX / 2,
        final_eval_episodes: 1,
        checkpoint_every: 0,
        grpc: format!("127.0.0.1:{port}"),
        ..ts2c_server::run::TrainConfig::default()
    };
    let run = tokio::spawn(async move {
        ts2c_server::run::train(&cfg, false, std::future::pending(), |_| {}).await
    });
    let url = format!("http://127.0.0.1:{port}");
    let mut channel = None;
    for _ in 0..200 {
        if let Ok(c) = ts2c_client::connect(&url, Duration::from_secs(1)).await {
            channel = Some(c);
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let channel = channel.context("the run's gRPC port never answered")?;
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let load: Vec<_> = (0..clients)
        .map(|i| {
            let (mut client, stopped) = (ArbiterClient::new(channel.clone()), stopped.clone());
            let req = pb::DecideRequest {
                run_id: "bench-load".into(),
                worker_id: format!("load-{i}"),
                items: vec![pb::DecideItem {
                    obs: vec![1.0, 0.0, 0.1 * (i as f32).sin()],
                    student_action: vec![0.1],
                    teacher_action: vec![0.3],
                    ..Default::default()
                }],
                env_steps: false,
            };
            tokio::spawn(async move {
                while !*stopped.borrow() {
                    let _ = client.decide(req.clone()).await;
                }
            })
        })
        .collect();
    let report = run.await.context("the run's task")??;
    let _ = stop.send(true);
    for t in load {
        let _ = t.await;
    }
    let _ = std::fs::remove_dir_all(&runs);
    Ok(report.steps_per_s_after_warmup)
}

/// One figure of this benchmark, at the pool's thread count.
fn figure(bench: String, value: f64, unit: &'static str) -> Figure {
    Figure {
        bench,
        value,
        unit,
        threads: rayon::current_num_threads(),
    }
}

fn request(client: usize) -> pb::DecideRequest {
    pb::DecideRequest {
        run_id: "bench".into(),
        worker_id: format!("load-{client}"),
        items: vec![pb::DecideItem {
            env_id: 0,
            step: 0,
            obs: (0..OBS)
                .map(|j| ((client * OBS + j) as f32 * 0.01).sin())
                .collect(),
            student_action: vec![0.1, -0.2],
            teacher_action: vec![0.3, 0.0],
            ..Default::default()
        }],
        env_steps: false,
    }
}

/// Resident memory of this process in MiB (Linux `/proc/self/status`), 0 elsewhere.
fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// What the clients of one level saw.
#[derive(Default)]
struct Tally {
    ok: AtomicU64,
    refused: AtomicU64,
    failed: AtomicU64,
}

async fn measure(clients: &[usize], budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let handle = super::decide::bench_arbiter()?;
    let (addr, stop, grpc) = super::decide::serve_over_grpc(&handle).await?;
    let url = format!("http://{addr}");
    let mut out = Vec::new();
    for &n in clients {
        let mut channels = Vec::with_capacity(n);
        for _ in 0..n {
            channels.push(
                ts2c_client::connect(&url, Duration::from_secs(5))
                    .await
                    .context("connecting a load client")?,
            );
        }
        let before = rss_mib();
        let tally = Arc::new(Tally::default());
        let start = Instant::now();
        let tasks: Vec<_> = channels
            .into_iter()
            .enumerate()
            .map(|(i, channel)| {
                let tally = tally.clone();
                tokio::spawn(async move {
                    let mut client = ArbiterClient::new(channel);
                    let req = request(i);
                    let mut lat = Vec::new();
                    while start.elapsed() < budget {
                        let t = Instant::now();
                        match client.decide(req.clone()).await {
                            Ok(_) => {
                                lat.push(t.elapsed().as_secs_f64() * 1e6);
                                tally.ok.fetch_add(1, Ordering::Relaxed);
                            }
                            Err(s) if s.code() == tonic::Code::ResourceExhausted => {
                                tally.refused.fetch_add(1, Ordering::Relaxed);
                            }
                            Err(_) => {
                                tally.failed.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                    }
                    lat
                })
            })
            .collect();
        let mut lat = Vec::new();
        for t in tasks {
            lat.extend(t.await.context("a load client panicked")?);
        }
        let secs = start.elapsed().as_secs_f64();
        let after = rss_mib();
        lat.sort_by(f64::total_cmp);
        let name = |what: &str| format!("load_c{n}_{what}");
        out.push(figure(
            name("decisions_per_s"),
            tally.ok.load(Ordering::Relaxed) as f64 / secs,
            "decisions/s",
        ));
        if !lat.is_empty() {
            out.push(figure(name("p50_us"), percentile(&lat, 0.5), "us"));
            out.push(figure(name("p99_us"), percentile(&lat, 0.99), "us"));
        }
        out.push(figure(
            name("refused"),
            tally.refused.load(Ordering::Relaxed) as f64,
            "calls",
        ));
        out.push(figure(
            name("failed"),
            tally.failed.load(Ordering::Relaxed) as f64,
            "calls",
        ));
        out.push(figure(name("rss_before_mib"), before, "MiB"));
        out.push(figure(name("rss_after_mib"), after, "MiB"));
    }
    let _ = stop.send(());
    grpc.await??;
    Ok(out)
}
