//! `ts2c arbiter|learner|worker`: one role of a run per process, joined over
//! zenoh (explicit TCP endpoints, no multicast scouting), started by the same
//! assembly as the embedded run (`ts2c_server::run::assembly`).
//!
//! The roles resume from their checkpoints by default (`--fresh` ignores
//! them): a supervisor (docker compose, systemd) restarts a role without
//! flags, and it must continue rather than start over.

use anyhow::Context;
use clap::Args;
use ts2c_server::grpc::Services;
use ts2c_server::run::assembly::{self, joined};
use ts2c_server::run::{Progress, recorder, remote_envs};
use ts2c_server::stop::stop_signal;

use crate::cli::{self, ConfigArgs};
use crate::out::say;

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
    /// A `ts2c router` to reach every other role through, instead of `--listen` and
    /// `--connect` (repeatable: routers that are meshed with each other).
    #[arg(long, value_name = "ENDPOINT", conflicts_with_all = ["listen", "connect"])]
    router: Vec<String>,
    /// Serve Prometheus text at `http://ADDR/metrics` (overrides `metrics` of the config).
    #[arg(long, value_name = "ADDR")]
    metrics: Option<String>,
    #[command(flatten)]
    security: ZenohSecurityArgs,
}

/// TLS and user/password of the zenoh links, for roles and routers on several
/// hosts (zenoh's own `tls/` links and `usrpwd` authentication).
#[derive(Args)]
pub(crate) struct ZenohSecurityArgs {
    /// CA certificate (PEM) the other side's certificate must chain to (with `tls/` endpoints).
    #[arg(long, value_name = "PEM")]
    zenoh_tls_ca: Option<std::path::PathBuf>,
    /// This process's certificate (PEM): a router's, or a client's under `--zenoh-mtls`.
    #[arg(long, value_name = "PEM", requires = "zenoh_tls_key")]
    zenoh_tls_cert: Option<std::path::PathBuf>,
    /// The private key (PEM) of `--zenoh-tls-cert`.
    #[arg(long, value_name = "PEM", requires = "zenoh_tls_cert")]
    zenoh_tls_key: Option<std::path::PathBuf>,
    /// Listeners require a client certificate signed by `--zenoh-tls-ca`.
    #[arg(long)]
    zenoh_mtls: bool,
    /// The zenoh user to authenticate as (its password from a file or a variable).
    #[arg(long, value_name = "USER")]
    zenoh_user: Option<String>,
    /// File whose first line is the zenoh user's password.
    #[arg(long, value_name = "FILE", conflicts_with = "zenoh_password_env")]
    zenoh_password_file: Option<std::path::PathBuf>,
    /// Environment variable holding the zenoh user's password.
    #[arg(long, value_name = "VAR")]
    zenoh_password_env: Option<String>,
    /// The users a listener accepts: `user:password` lines (a router's, usually).
    #[arg(long, value_name = "FILE")]
    zenoh_users_file: Option<std::path::PathBuf>,
}

impl ZenohSecurityArgs {
    fn security(&self) -> ts2c_server::zenoh::ZenohSecurity {
        ts2c_server::zenoh::ZenohSecurity {
            tls_ca: self.zenoh_tls_ca.clone(),
            tls_cert: self.zenoh_tls_cert.clone(),
            tls_key: self.zenoh_tls_key.clone(),
            mtls: self.zenoh_mtls,
            user: self.zenoh_user.clone(),
            password_file: self.zenoh_password_file.clone(),
            password_env: self.zenoh_password_env.clone(),
            users_file: self.zenoh_users_file.clone(),
        }
    }
}

impl RoleArgs {
    /// How the role joins zenoh, for its first line.
    fn joined(&self) -> String {
        if self.router.is_empty() {
            format!("listen {:?}, connect {:?}", self.listen, self.connect)
        } else {
            format!("router {:?}", self.router)
        }
    }

    /// The run config; the roles run the guarded method only (PPO, BC and the
    /// teacher alone run in one process, `ts2c train`).
    fn load(&self) -> anyhow::Result<ts2c_server::run::TrainConfig> {
        let mut cfg = self.config.load()?;
        if let Some(addr) = &self.metrics {
            cfg.metrics.clone_from(addr);
        }
        anyhow::ensure!(
            cfg.method == ts2c_server::run::Method::Guarded,
            "method {:?} has no roles: run it with `ts2c train --config ...`",
            cfg.method.name()
        );
        Ok(cfg)
    }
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
    /// Also serve gRPC (`Arbiter`, `Teacher.Connect`, `Env.Run`, health, reflection) here, e.g. `127.0.0.1:50051`.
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
    /// Start afresh even when the run has a learner checkpoint (by default the learner resumes
    /// from it; a fresh learner refuses a run directory that already holds a run).
    #[arg(long)]
    fresh: bool,
}

/// Arguments of `ts2c router`.
#[derive(Args)]
pub(crate) struct RouterArgs {
    /// zenoh endpoint to listen on, e.g. `tcp/0.0.0.0:7447` (repeatable); the roles
    /// then `--connect` here only.
    #[arg(long, value_name = "ENDPOINT", required = true)]
    listen: Vec<String>,
    #[command(flatten)]
    security: ZenohSecurityArgs,
}

/// Runs a zenoh router until SIGINT/SIGTERM: roles on several hosts dial it
/// (one endpoint each) instead of dialing each other, and it forwards their keys.
pub(crate) fn router(args: &RouterArgs) -> anyhow::Result<()> {
    cli::runtime()?.block_on(async {
        let router = ts2c_server::zenoh::open_router(&args.listen, &args.security.security())
            .await
            .with_context(|| format!("opening the zenoh router on {:?}", args.listen))?;
        eprintln!(
            "[ts2c router] zenoh router {} on {:?}",
            router.zid(),
            args.listen
        );
        cli::shutdown_signal().await;
        let _ = router.close().await;
        eprintln!("[ts2c router] stopped");
        anyhow::Ok(())
    })
}

/// Arguments of `ts2c web`.
#[derive(Args)]
pub(crate) struct WebArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Address of the page (loopback by default; plain HTTP).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8080")]
    listen: std::net::SocketAddr,
    /// zenoh endpoint of a role to connect to, e.g. `tcp/127.0.0.1:7447` (repeatable;
    /// peers do not relay: the workers whose envs are watched must be reachable).
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// A `ts2c router` to reach the run's roles through, instead of `--connect`.
    #[arg(long, value_name = "ENDPOINT", conflicts_with = "connect")]
    router: Vec<String>,
    /// The arbiter's gRPC (e.g. `http://127.0.0.1:50051`): a person at the page may then
    /// teach through its `Teacher.Connect` (with the run's `[security]` token).
    #[arg(long, value_name = "URL")]
    arbiter: Option<String>,
    /// Folder the watched episodes are recorded into, for replay on the page
    /// (default: the run directory's `recordings/`; `off`: none kept).
    #[arg(long, value_name = "DIR|off")]
    recordings: Option<std::path::PathBuf>,
    #[command(flatten)]
    security: ZenohSecurityArgs,
}

/// Serves the web page of a run until SIGINT/SIGTERM.
pub(crate) fn web(args: &WebArgs) -> anyhow::Result<()> {
    let cfg = args.config.load()?;
    cli::runtime()?.block_on(async {
        let session = open_zenoh(&[], &args.connect, &args.router, &args.security).await?;
        let (listener, local) = ts2c_server::web::bind(args.listen)
            .await
            .context("binding the web page's address")?;
        eprintln!(
            "[ts2c web] run {} on http://{local}/ (zenoh: connect {:?}, router {:?})",
            cfg.name, args.connect, args.router
        );
        let teacher = match &args.arbiter {
            Some(url) => {
                let token = cfg
                    .security
                    .token()
                    .context("the run's token")?
                    .map(|(t, _)| t);
                Some(ts2c_server::web::teach::TeacherSlot::Remote {
                    url: url.clone(),
                    security: ts2c_client::ClientSecurity {
                        token,
                        ..ts2c_client::ClientSecurity::default()
                    },
                })
            }
            None => None,
        };
        let recordings = match &args.recordings {
            Some(dir) if dir.as_os_str() == "off" => None,
            Some(dir) => Some(dir.clone()),
            None => Some(ts2c_server::web::default_recordings(&cfg.run_dir())),
        };
        let (stop_all, stop) = stop_signal();
        let served = tokio::spawn({
            let (session, cfg) = (session.clone(), cfg.clone());
            async move {
                ts2c_server::web::serve_web(&session, &cfg, listener, teacher, recordings, stop)
                    .await
            }
        });
        cli::shutdown_signal().await;
        stop_all.stop();
        joined(served).await.context("web page")?;
        let _ = session.close().await;
        eprintln!("[ts2c web] stopped");
        anyhow::Ok(())
    })
}

/// Arguments of `ts2c worker`.
#[derive(Args)]
pub(crate) struct WorkerArgs {
    #[command(flatten)]
    role: RoleArgs,
    /// This worker's number among the run's `workers` (sets its id `worker-N-...` and its
    /// seeds), or `auto`: the learner grants a free slot (replicas of one command line,
    /// `docker compose up --scale worker=N`; with every slot taken it waits as a spare).
    #[arg(long, default_value = "0", value_name = "N|auto")]
    index: WorkerIndex,
}

/// A worker's slot: given, or granted by the learner.
#[derive(Clone, Copy, Debug)]
enum WorkerIndex {
    Given(usize),
    Auto,
}

impl std::str::FromStr for WorkerIndex {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "auto" {
            return Ok(Self::Auto);
        }
        s.parse()
            .map(Self::Given)
            .map_err(|_| format!("{s:?} is neither a slot number nor `auto`"))
    }
}

async fn session(role: &RoleArgs) -> anyhow::Result<zenoh::Session> {
    open_zenoh(&role.listen, &role.connect, &role.router, &role.security).await
}

/// A zenoh session: a client of `router` when given, else a peer on `listen` and `connect`.
async fn open_zenoh(
    listen: &[String],
    connect: &[String],
    router: &[String],
    security: &ZenohSecurityArgs,
) -> anyhow::Result<zenoh::Session> {
    if !router.is_empty() {
        return ts2c_server::zenoh::open_client(router, &security.security())
            .await
            .with_context(|| format!("reaching the zenoh router at {router:?}"));
    }
    ts2c_server::zenoh::open_peer(listen, connect, &security.security())
        .await
        .with_context(|| {
            format!("opening the zenoh session (listen {listen:?}, connect {connect:?})")
        })
}

/// Prints a role's progress lines on stderr, tagged with the role.
fn say(role: &'static str) -> impl FnMut(Progress<'_>) {
    move |p| {
        if let Progress::Line(line) = p {
            eprintln!("[ts2c {role}] {line}");
        }
    }
}

/// Serves `/metrics` when the config has an address (the role's own handles, and the
/// run's worker counters heard on zenoh).
async fn serve_metrics(
    session: &zenoh::Session,
    cfg: &ts2c_server::run::TrainConfig,
    sources: ts2c_server::run::prometheus::MetricsSources,
    stop: &ts2c_server::stop::Stop,
    role: &str,
) -> anyhow::Result<()> {
    if cfg.metrics.is_empty() {
        return Ok(());
    }
    let (local, _task) = assembly::start_metrics(&cfg.metrics, session, sources, stop)
        .await
        .context("starting the metrics endpoint")?;
    eprintln!("[ts2c {role}] metrics on http://{local}/metrics");
    Ok(())
}

/// Serves `services` over gRPC on `addr` until `stop`, when an address is given.
async fn serve_grpc(
    addr: Option<std::net::SocketAddr>,
    services: Services,
    cfg: &ts2c_server::run::TrainConfig,
    stop: &ts2c_server::stop::Stop,
    role: &str,
) -> anyhow::Result<Option<assembly::RoleTask>> {
    let Some(addr) = addr else {
        return Ok(None);
    };
    let (local, task) = assembly::start_grpc(addr, services, cfg, stop).await?;
    eprintln!("[ts2c {role}] gRPC on {local}");
    Ok(Some(task))
}

pub(crate) fn arbiter(args: &ArbiterArgs) -> anyhow::Result<()> {
    let cfg = args.role.load()?;
    cli::runtime()?.block_on(async {
        let session = session(&args.role).await?;
        let (stop_all, stop) = stop_signal();
        let arbiter =
            assembly::start_arbiter(&session, &cfg, !args.fresh, &stop, &mut say("arbiter"))
                .context("starting the arbiter")?;
        let env = match args.grpc {
            Some(_) => Some(
                remote_envs::start(&session, &cfg, arbiter.handle.clone(), &stop)
                    .await
                    .context("starting Env.Run")?,
            ),
            None => None,
        };
        let env_sessions = env.clone();
        let services = Services {
            env,
            ..Services::arbiter(arbiter.handle.clone())
        };
        let grpc = serve_grpc(args.grpc, services, &cfg, &stop, "arbiter").await?;
        let sources = ts2c_server::run::prometheus::MetricsSources {
            run: cfg.name.clone(),
            arbiter: Some(arbiter.handle.clone()),
            learner: None,
        };
        serve_metrics(&session, &cfg, sources, &stop, "arbiter").await?;
        eprintln!(
            "[ts2c arbiter] run {} on zenoh ({})",
            cfg.name,
            args.role.joined()
        );
        // The loop ends by itself when the learner reports the run finished.
        // One signal listener for both waits below, so that a signal between them counts.
        let mut task = arbiter.task;
        let mut signalled = false;
        let shutdown = cli::shutdown_signal();
        tokio::pin!(shutdown);
        let served = tokio::select! {
            r = &mut task => r,
            () = &mut shutdown => {
                signalled = true;
                stop_all.stop();
                task.await
            }
        };
        // A remote task's final evaluation comes through `Env.Run` after the
        // learner's last update: serve it until the run's report is written,
        // or until the learner is gone without one.
        if let Some(sessions) = env_sessions
            && cfg.task == ts2c_server::run::Task::Remote
            && !signalled
            && matches!(served, Ok(Ok(())))
        {
            eprintln!(
                "[ts2c arbiter] the learner has finished; Env.Run serves the run's last evaluation"
            );
            let gone =
                remote_envs::learner_silent(&session, &cfg.name, remote_envs::LEARNER_SILENCE)
                    .await
                    .context("following the learner")?;
            tokio::select! {
                () = sessions.serve_to_the_end(gone) => {}
                () = &mut shutdown => {}
            }
            // The decisions of the clients' last steps are the arbiter's too.
            arbiter
                .handle
                .checkpoint(&cfg.arbiter_checkpoint_dir())
                .await
                .context("the arbiter's last checkpoint")?;
        }
        stop_all.stop();
        served
            .map_err(|e| anyhow::anyhow!("arbiter task: {e}"))?
            .context("arbiter")?;
        if let Some(task) = grpc {
            let _ = joined(task).await;
        }
        let _ = session.close().await;
        eprintln!("[ts2c arbiter] stopped");
        anyhow::Ok(())
    })
}

pub(crate) fn learner(args: &LearnerArgs) -> anyhow::Result<()> {
    let cfg = args.role.load()?;
    cli::runtime()?.block_on(async {
        let session = session(&args.role).await?;
        let (stop_all, stop) = stop_signal();
        let learner = assembly::start_learner(&session, &cfg, !args.fresh, &stop, &mut say("learner"))
            .context("starting the learner")?;
        let services = Services {
            learner: Some(learner.handle.clone()),
            ..Services::default()
        };
        let grpc = serve_grpc(args.grpc, services, &cfg, &stop, "learner").await?;
        let sources = ts2c_server::run::prometheus::MetricsSources {
            run: cfg.name.clone(),
            arbiter: None,
            learner: Some(learner.handle.clone()),
        };
        serve_metrics(&session, &cfg, sources, &stop, "learner").await?;
        eprintln!(
            "[ts2c learner] run {} on zenoh ({})",
            cfg.name,
            args.role.joined()
        );
        let workers_done = assembly::watch_workers_done(&session, &cfg).await?;
        let bar = crate::train::progress_bar();
        // The learner's loop ends only when told to: if it ends first, it failed (a full
        // disk, a failed update), and the process exits with its error instead of waiting.
        let mut task = learner.task;
        let recorded = tokio::select! {
            r = recorder::run_recorder(&session, &cfg, learner.resumed, |p| crate::train::show(&bar, p)) => Some(r),
            e = assembly::stopped_early(&mut task, "learner") => {
                bar.finish_and_clear();
                stop_all.stop();
                let _ = session.close().await;
                return Err(e.into());
            }
            () = cli::shutdown_signal() => None,
        };
        bar.finish_and_clear();
        if recorded.is_some() {
            // Finished: still ack, for a while, the workers that have not said they are done.
            let workers = if cfg.task == ts2c_server::run::Task::Remote { 0 } else { cfg.workers };
            assembly::linger_for_workers(&workers_done, workers, assembly::LINGER_FOR_WORKERS).await;
        }
        stop_all.stop();
        joined(task).await.context("learner")?;
        if let Some(task) = grpc {
            let _ = joined(task).await;
        }
        let _ = session.close().await;
        match recorded {
            Some(report) => {
                let report = report.context("recorder")?;
                say!("{}", serde_json::to_string(&report)?);
                eprintln!("[ts2c learner] report: {}", report.dir.join("report.md").display());
            }
            None => eprintln!(
                "[ts2c learner] stopped; checkpoint in {}",
                cfg.learner_checkpoint_dir().display()
            ),
        }
        anyhow::Ok(())
    })
}

pub(crate) fn worker(args: &WorkerArgs) -> anyhow::Result<()> {
    let cfg = args.role.load()?;
    if let WorkerIndex::Given(index) = args.index {
        anyhow::ensure!(
            index < cfg.workers,
            "--index {index} but the run has workers = {}",
            cfg.workers
        );
    }
    cli::runtime()?.block_on(async {
        let session = session(&args.role).await?;
        let index = match args.index {
            WorkerIndex::Given(index) => index,
            WorkerIndex::Auto => {
                let granted = tokio::select! {
                    g = ts2c_server::run::slots::claim_slot(&session, &cfg) => {
                        g.context("asking the learner for a worker slot")?
                    }
                    () = cli::shutdown_signal() => None,
                };
                let Some(index) = granted else {
                    eprintln!("[ts2c worker] stopped before a slot was free (the run finished, or a signal)");
                    let _ = session.close().await;
                    return anyhow::Ok(());
                };
                index
            }
        };
        eprintln!(
            "[ts2c worker] run {} worker {index} on zenoh ({})",
            cfg.name,
            args.role.joined()
        );
        let (stop_metrics, stopped) = stop_signal();
        let sources = ts2c_server::run::prometheus::MetricsSources {
            run: cfg.name.clone(),
            arbiter: None,
            learner: None,
        };
        serve_metrics(&session, &cfg, sources, &stopped, "worker").await?;
        let task = assembly::start_worker(&session, &cfg, index, None);
        let abort = task.abort_handle();
        let done = tokio::select! {
            r = joined(task) => r.context("worker")?,
            () = cli::shutdown_signal() => {
                abort.abort();
                None
            }
        };
        stop_metrics.stop();
        let _ = session.close().await;
        match done {
            Some(c) => say!("{}", serde_json::to_string(&c)?),
            None => eprintln!("[ts2c worker] stopped"),
        }
        anyhow::Ok(())
    })
}
