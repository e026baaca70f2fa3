//! `ts2c arbiter|learner|worker`: one role of a run per process, joined over
//! zenoh (explicit TCP endpoints, no multicast scouting) with the same loops
//! the embedded run uses.

use anyhow::Context;
use clap::Args;
use ts2c_server::config::{ARBITER_TIMEOUT, LEARNER_TIMEOUT};
use ts2c_server::learner_service::LearnerHandle;
use ts2c_server::service::ArbiterHandle;
use ts2c_server::stop::stop_signal;
use ts2c_server::{bus, grpc, recorder, zenoh_io};

use crate::cli::{self, ConfigArgs};

/// What every role process takes: the run config and its zenoh endpoints.
#[derive(Args)]
pub(crate) struct RoleArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// zenoh endpoint to listen on, e.g. `tcp/127.0.0.1:7447` (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// zenoh endpoint of another role to connect to, e.g. `tcp/127.0.0.1:7447` (repeatable;
    /// peers do not relay, so connect to every role you exchange data with).
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
}

/// Arguments of `ts2c arbiter`.
#[derive(Args)]
pub(crate) struct ArbiterArgs {
    #[command(flatten)]
    role: RoleArgs,
    /// Start afresh even when the run has an arbiter checkpoint (by default the arbiter resumes
    /// from it: its ensemble, counters and warmup progress).
    #[arg(long)]
    fresh: bool,
    /// Also serve gRPC (`Arbiter`, `Teacher.Connect`, health, reflection) here, e.g. `127.0.0.1:50051`.
    #[arg(long, value_name = "ADDR")]
    grpc: Option<std::net::SocketAddr>,
}

/// Arguments of `ts2c learner`.
#[derive(Args)]
pub(crate) struct LearnerArgs {
    #[command(flatten)]
    role: RoleArgs,
    /// Also serve gRPC (`Learner`, health, reflection) here, e.g. `127.0.0.1:50052`.
    #[arg(long, value_name = "ADDR")]
    grpc: Option<std::net::SocketAddr>,
    /// Start afresh even when the run has a learner checkpoint (by default the learner resumes from it).
    #[arg(long)]
    fresh: bool,
}

/// Arguments of `ts2c worker`.
#[derive(Args)]
pub(crate) struct WorkerArgs {
    #[command(flatten)]
    role: RoleArgs,
    /// This worker's number among the run's `workers` (sets its id `worker-N` and its seeds).
    #[arg(long, default_value_t = 0)]
    index: usize,
}

async fn session(role: &RoleArgs) -> anyhow::Result<zenoh::Session> {
    zenoh_io::open_session(&role.listen, &role.connect)
        .await
        .with_context(|| {
            format!(
                "opening the zenoh session (listen {:?}, connect {:?})",
                role.listen, role.connect
            )
        })
}

pub(crate) fn arbiter(args: &ArbiterArgs) -> anyhow::Result<()> {
    let cfg = args.role.config.load()?;
    cli::runtime()?.block_on(async {
        let session = session(&args.role).await?;
        let mut arbiter = cfg.arbiter()?;
        let ckpt = cfg.arbiter_checkpoint_dir();
        let resumed = !args.fresh
            && arbiter
                .restore_if_present(&ckpt)
                .with_context(|| format!("resuming from {}", ckpt.display()))?;
        if resumed {
            eprintln!(
                "[ts2c arbiter] resumed from {} ({} states decided, {} ensemble updates)",
                ckpt.display(),
                arbiter.counters().decided,
                arbiter.counters().ensemble_updates
            );
        }
        let mut handle = ArbiterHandle::spawn(arbiter, ARBITER_TIMEOUT);
        let (stop, stopped) = stop_signal();
        let grpc_task = match args.grpc {
            None => None,
            Some(addr) => {
                let (listener, local) = grpc::bind(addr).await?;
                let link = ts2c_server::teacher_link::TeacherLink::default();
                handle = handle.with_external_teacher(
                    link,
                    std::time::Duration::from_millis(50),
                    None,
                )?;
                eprintln!("[ts2c arbiter] gRPC on {local}");
                let services = grpc::Services {
                    arbiter: Some(handle.clone()),
                    learner: None,
                    teacher: handle.teacher_link().cloned(),
                };
                Some(tokio::spawn(grpc::serve(
                    services,
                    listener,
                    stopped.wait(),
                )))
            }
        };
        eprintln!(
            "[ts2c arbiter] run {} on zenoh (listen {:?}, connect {:?})",
            cfg.name, args.role.listen, args.role.connect
        );
        bus::serve_arbiter(&session, handle, &ckpt, cli::shutdown_signal())
            .await
            .context("arbiter")?;
        stop.stop();
        if let Some(t) = grpc_task {
            let _ = t.await;
        }
        let _ = session.close().await;
        eprintln!("[ts2c arbiter] stopped");
        anyhow::Ok(())
    })
}

pub(crate) fn learner(args: &LearnerArgs) -> anyhow::Result<()> {
    let cfg = args.role.config.load()?;
    cli::runtime()?.block_on(async {
        let session = session(&args.role).await?;
        let mut learner = cfg.learner()?;
        let ckpt = cfg.learner_checkpoint_dir();
        let resumed = !args.fresh
            && learner
                .restore_if_present(&ckpt)
                .with_context(|| format!("resuming from {}", ckpt.display()))?;
        if resumed {
            eprintln!(
                "[ts2c learner] resumed from {} ({} env steps, {} updates)",
                ckpt.display(),
                learner.counters().accepted,
                learner.counters().updates
            );
        }
        let handle = LearnerHandle::spawn(learner, LEARNER_TIMEOUT);
        let (stop, stopped) = stop_signal();
        let grpc_task = match args.grpc {
            None => None,
            Some(addr) => {
                let (listener, local) = grpc::bind(addr).await?;
                eprintln!("[ts2c learner] gRPC on {local}");
                let services = grpc::Services {
                    learner: Some(handle.clone()),
                    ..Default::default()
                };
                Some(tokio::spawn(grpc::serve(
                    services,
                    listener,
                    stopped.clone().wait(),
                )))
            }
        };
        let serving = {
            let (s, c, w) = (session.clone(), cfg.clone(), stopped.wait());
            tokio::spawn(async move { bus::serve_learner(&s, handle, &c, w).await })
        };
        eprintln!(
            "[ts2c learner] run {} on zenoh (listen {:?}, connect {:?})",
            cfg.name, args.role.listen, args.role.connect
        );
        let bar = crate::train::progress_bar();
        let recorded = tokio::select! {
            r = recorder::run_recorder(&session, &cfg, resumed, |p| crate::train::show(&bar, p)) => Some(r),
            () = cli::shutdown_signal() => None,
        };
        bar.finish_and_clear();
        stop.stop();
        serving.await.context("learner task")?.context("learner")?;
        if let Some(t) = grpc_task {
            let _ = t.await;
        }
        let _ = session.close().await;
        match recorded {
            Some(report) => {
                let report = report.context("recorder")?;
                println!("{}", serde_json::to_string(&report)?);
                eprintln!(
                    "[ts2c learner] report: {}",
                    report.dir.join("report.md").display()
                );
            }
            None => eprintln!("[ts2c learner] stopped; checkpoint in {}", ckpt.display()),
        }
        anyhow::Ok(())
    })
}

pub(crate) fn worker(args: &WorkerArgs) -> anyhow::Result<()> {
    let cfg = args.role.config.load()?;
    anyhow::ensure!(
        args.index < cfg.workers,
        "--index {} but the run has workers = {}",
        args.index,
        cfg.workers
    );
    cli::runtime()?.block_on(async {
        let session = session(&args.role).await?;
        eprintln!(
            "[ts2c worker] run {} worker {} on zenoh (connect {:?})",
            cfg.name, args.index, args.role.connect
        );
        let done = tokio::select! {
            r = bus::run_worker(&session, &cfg, args.index) => Some(r.context("worker")?),
            () = cli::shutdown_signal() => None,
        };
        let _ = session.close().await;
        match done {
            Some(c) => println!("{}", serde_json::to_string(&c)?),
            None => eprintln!("[ts2c worker] stopped"),
        }
        anyhow::Ok(())
    })
}
