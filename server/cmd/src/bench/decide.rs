//! `ts2c bench decide`: latency of arbiter decisions in process, over zenoh
//! and over gRPC (unary at batch 1 and 16, and `DecideStream` at batch 16),
//! on loopback, with the default ensemble of 10 critics on obs 259 / act 2;
//! and the embedded driving run's env steps per second after warmup next to
//! what the learner alone sustains, measured in the same process.

use std::time::{Duration, Instant};

use anyhow::Context;
use ts2c_core::{EnsembleConfig, RuleConfig};
use ts2c_proto::v1 as pb;
use ts2c_proto::v1::arbiter_client::ArbiterClient;
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig};
use ts2c_server::service::ArbiterHandle;
use ts2c_server::zenoh::{DecideClient, open_loopback_pair, serve_decide};

use super::{Figure, percentile};

/// The driving run's widths.
pub(crate) const OBS: usize = 259;
const ACT: usize = 2;

fn request(n: usize) -> pb::DecideRequest {
    pb::DecideRequest {
        run_id: "bench".into(),
        worker_id: "bench".into(),
        items: (0..n)
            .map(|i| pb::DecideItem {
                env_id: i as u32,
                step: 0,
                obs: (0..OBS)
                    .map(|j| ((i * OBS + j) as f32 * 0.01).sin())
                    .collect(),
                student_action: vec![0.1, -0.2],
                teacher_action: vec![0.3, 0.0],
                ..Default::default()
            })
            .collect(),
        env_steps: false,
    }
}

/// Times `call` for `budget` (at least 200 calls) after 50 warm-up calls; returns sorted microseconds.
async fn latencies<F, Fut>(budget: Duration, mut call: F) -> anyhow::Result<Vec<f64>>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = anyhow::Result<()>>,
{
    for _ in 0..50 {
        call().await?;
    }
    let mut lat = Vec::new();
    let start = Instant::now();
    while start.elapsed() < budget || lat.len() < 200 {
        let t = Instant::now();
        call().await?;
        lat.push(t.elapsed().as_secs_f64() * 1e6);
    }
    lat.sort_by(f64::total_cmp);
    Ok(lat)
}

/// The figures `<name>_p50_us` and, with `p99`, `<name>_p99_us` of sorted latencies.
fn figures(name: &str, lat: &[f64], p99: bool) -> Vec<Figure> {
    let threads = rayon::current_num_threads();
    let mut out = vec![Figure {
        bench: format!("{name}_p50_us"),
        value: percentile(lat, 0.5),
        unit: "us",
        threads,
    }];
    if p99 {
        out.push(Figure {
            bench: format!("{name}_p99_us"),
            value: percentile(lat, 0.99),
            unit: "us",
            threads,
        });
    }
    out
}

pub(crate) fn run(budget: Duration) -> anyhow::Result<Vec<Figure>> {
    // The runtime every service of ts2c runs on (two workers), client and server in it.
    let rt = crate::cli::runtime()?;
    let mut out = rt.block_on(measure(budget))?;
    drop(rt);
    out.extend(train_rate(budget)?);
    Ok(out)
}

/// The arbiter the service benchmarks decide with: run `bench`, TS2C over the
/// default ensemble of 10 critics on obs 259 / act 2, past warmup.
pub(crate) fn bench_arbiter() -> anyhow::Result<ArbiterHandle> {
    let config = ArbiterConfig {
        run_id: "bench".into(),
        obs_dim: OBS,
        act_dim: ACT,
        rule: RuleConfig::ts2c(),
        ensemble: EnsembleConfig::default(),
        warmup_steps: 0,
        replay_capacity: 1,
        ..ArbiterConfig::default()
    };
    Ok(ArbiterHandle::spawn(
        Arbiter::new(config, None)?,
        Duration::from_secs(5),
    )?)
}

/// Every decide path, one after another in this process, against one arbiter.
async fn measure(budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let handle = bench_arbiter()?;
    let mut out = ensemble_alone(budget).await?;
    let query = ts2c_server::wire::decide::query(&request(16), "bench", handle.limits())?;
    let lat = latencies(budget, || async {
        handle.decide(query.clone()).await?;
        Ok(())
    })
    .await?;
    out.extend(figures("decide_inproc_b16", &lat, false));
    out.extend(over_zenoh(&handle, budget).await?);
    out.extend(over_grpc(&handle, budget).await?);
    Ok(out)
}

/// The ensemble alone, as the TS2C rule asks it for 16 states: the teacher's and the
/// student's action per state, 32 pairs sharing 16 first-layer observation products.
async fn ensemble_alone(budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let mut ens: ts2c_core::QEnsemble<f32> =
        ts2c_core::QEnsemble::new(OBS, ACT, EnsembleConfig::default(), 0)?;
    let obs: Vec<f32> = request(16)
        .items
        .iter()
        .flat_map(|i| i.obs.clone())
        .collect();
    let act: Vec<f32> = (0..32).flat_map(|r| [0.1 * (r % 7) as f32, -0.3]).collect();
    let state_of_row: Vec<usize> = (0..32).map(|r| r % 16).collect();
    let mut values = ts2c_core::EnsembleValues::default();
    let lat = latencies(budget, || {
        let r = ens.evaluate_shared_obs(&obs, 16, &act, &state_of_row, &mut values);
        async move { r.map_err(anyhow::Error::from) }
    })
    .await?;
    Ok(figures("decide_ensemble_b16", &lat, false))
}

/// zenoh: the arbiter's session listens, the worker's connects, over TCP loopback.
async fn over_zenoh(handle: &ArbiterHandle, budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let (arbiter_session, worker_session) = open_loopback_pair().await?;
    let (arbiter_echo, worker_echo) = (arbiter_session.clone(), worker_session.clone());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let served = handle.clone();
    let server = tokio::spawn(async move {
        serve_decide(&arbiter_session, served, async {
            let _ = stopped.await;
        })
        .await
    });
    let client = DecideClient::new(worker_session, "bench", Duration::from_secs(2));
    let req16 = request(16);
    client
        .decide_when_ready(&req16, 100)
        .await
        .context("the zenoh peers did not connect")?;
    let lat = latencies(budget, || async {
        client.decide(&req16).await?;
        Ok(())
    })
    .await?;
    let mut out = figures("decide_zenoh_b16", &lat, true);
    for n in [1, 16] {
        out.extend(zenoh_echo(&arbiter_echo, &worker_echo, n, budget).await?);
    }
    let _ = stop.send(());
    server.await??;
    Ok(out)
}

/// The transport alone: a query carrying an `n`-state `DecideRequest`, answered
/// on zenoh's thread at once with an `n`-decision `DecideResponse` (the floor
/// under `decide_zenoh_b16`).
async fn zenoh_echo(
    server: &zenoh::Session,
    client: &zenoh::Session,
    n: usize,
    budget: Duration,
) -> anyhow::Result<Vec<Figure>> {
    use prost::Message;
    let key = format!("ts2c/bench/echo{n}");
    let key = key.as_str();
    let answer = pb::DecideResponse {
        decisions: (0..n)
            .map(|_| pb::Decision {
                action: vec![0.1, -0.2],
                teacher_action: vec![0.3, 0.0],
                reason: "student".into(),
                ..Default::default()
            })
            .collect(),
        ..Default::default()
    }
    .encode_to_vec();
    let queryable = server
        .declare_queryable(key)
        .callback(move |query| {
            use zenoh::Wait;
            let _ = query.reply(query.key_expr().clone(), answer.clone()).wait();
        })
        .await
        .map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
    let payload = request(n).encode_to_vec();
    let ask = || async {
        let replies = client
            .get(key)
            .payload(payload.clone())
            .timeout(Duration::from_secs(2))
            .await
            .map_err(|e| anyhow::anyhow!("query {key}: {e}"))?;
        replies
            .recv_async()
            .await
            .map_err(|e| anyhow::anyhow!("no echo: {e}"))?;
        anyhow::Ok(())
    };
    for _ in 0..100 {
        if ask().await.is_ok() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let lat = latencies(budget, ask).await?;
    queryable
        .undeclare()
        .await
        .map_err(|e| anyhow::anyhow!("undeclaring {key}: {e}"))?;
    Ok(figures(&format!("zenoh_echo_b{n}"), &lat, true))
}

/// `handle` served over gRPC on a free loopback port: its address, what stops
/// it, and the server's task.
pub(crate) async fn serve_over_grpc(
    handle: &ArbiterHandle,
) -> anyhow::Result<(
    std::net::SocketAddr,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<ts2c_server::error::Result<()>>,
)> {
    let (listener, addr) = ts2c_server::grpc::bind(([127, 0, 0, 1], 0).into()).await?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let services = ts2c_server::grpc::Services::arbiter(handle.clone());
    let grpc = tokio::spawn(async move {
        ts2c_server::grpc::serve(services, listener, async {
            let _ = stopped.await;
        })
        .await
    });
    Ok((addr, stop, grpc))
}

/// gRPC over a loopback connection: unary at batch 1 and 16, and `DecideStream` at 16.
async fn over_grpc(handle: &ArbiterHandle, budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let (addr, stop, grpc) = serve_over_grpc(handle).await?;
    let channel = ts2c_client::connect(&format!("http://{addr}"), Duration::from_secs(5))
        .await
        .context("connecting to the gRPC arbiter")?;
    let client = ArbiterClient::new(channel);
    let mut out = Vec::new();
    for (name, n) in [("decide_grpc_b1", 1), ("decide_grpc_b16", 16)] {
        let req = request(n);
        let lat = latencies(budget, || {
            let (mut c, r) = (client.clone(), req.clone());
            async move {
                c.decide(r).await?;
                Ok(())
            }
        })
        .await?;
        out.extend(figures(name, &lat, true));
    }
    out.extend(over_stream(client, budget).await?);
    let _ = stop.send(());
    grpc.await??;
    Ok(out)
}

/// `DecideStream` at batch 16: one request in flight at a time on one stream.
async fn over_stream(
    mut client: ArbiterClient<tonic::transport::Channel>,
    budget: Duration,
) -> anyhow::Result<Vec<Figure>> {
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::DecideRequest>(1);
    let answers = client
        .decide_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    let answers = &tokio::sync::Mutex::new(answers);
    let req16 = request(16);
    let lat = latencies(budget, move || {
        let (tx, req) = (tx.clone(), req16.clone());
        async move {
            tx.send(req).await.context("DecideStream closed")?;
            answers
                .lock()
                .await
                .message()
                .await?
                .context("DecideStream ended early")?;
            Ok(())
        }
    })
    .await?;
    Ok(figures("decide_grpc_stream_b16", &lat, true))
}

/// Env steps after warmup per second of a short embedded driving run with the
/// default networks (the `ts2c train` runtime), and `sac_update_obs259` alone.
fn train_rate(budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let threads = rayon::current_num_threads();
    let runs = tempfile_dir()?;
    let after_warmup = (budget.as_secs_f64() * 400.0).max(1500.0) as u64;
    let cfg = ts2c_server::run::TrainConfig {
        name: "bench-train".into(),
        runs_dir: runs.clone(),
        warmup_steps: 400,
        total_steps: 400 + after_warmup,
        eval_every: u64::MAX / 2,
        final_eval_episodes: 1,
        checkpoint_every: 0,
        grpc: String::new(),
        ..ts2c_server::run::TrainConfig::default()
    };
    let report = crate::cli::runtime()?
        .block_on(ts2c_server::run::train(
            &cfg,
            false,
            std::future::pending(),
            |_| {},
        ))
        .context("the embedded driving run")?;
    let _ = std::fs::remove_dir_all(&runs);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let learner = super::learn::sac_update_rate(&mut rng, 259, 2, budget)?;
    let train = report.steps_per_s_after_warmup;
    let figure = |bench: &str, value, unit| Figure {
        bench: bench.into(),
        value,
        unit,
        threads,
    };
    Ok(vec![
        figure("train_steps_per_s", train, "steps/s"),
        figure("sac_update_obs259", learner, "updates/s"),
        figure("train_vs_learner_ratio", train / learner, "ratio"),
    ])
}

/// A fresh directory for the benchmark's run, under the system's temp dir.
fn tempfile_dir() -> anyhow::Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("ts2c-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}
