//! Helpers for ts2c's integration tests: in-process servers on loopback ports.
//!
//! Everything here binds 127.0.0.1 with port 0, so tests run in parallel and
//! never reach another address.

pub mod certs;

use std::net::SocketAddr;
use std::time::Duration;

use tokio::sync::oneshot;
use ts2c_proto::v1 as pb;
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig};
use ts2c_server::service::{ArbiterHandle, LearnerHandle};

/// An arbiter served over gRPC in this process; dropping it shuts the server down.
pub struct ArbiterServerGuard {
    /// Where it listens.
    pub addr: SocketAddr,
    /// The service handle (for counters).
    pub handle: ArbiterHandle,
    stop: Option<oneshot::Sender<()>>,
}

impl Drop for ArbiterServerGuard {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

/// Starts an arbiter for `config` on 127.0.0.1 (any free port).
pub async fn start_arbiter(config: ArbiterConfig) -> ArbiterServerGuard {
    let arbiter = Arbiter::new(config, None).expect("arbiter config");
    let handle = ArbiterHandle::spawn(arbiter, Duration::from_secs(5)).expect("arbiter thread");
    let (listener, addr) = ts2c_server::grpc::bind(([127, 0, 0, 1], 0).into())
        .await
        .expect("bind loopback");
    let (stop, stopped) = oneshot::channel::<()>();
    let served = handle.clone();
    tokio::spawn(async move {
        let services = ts2c_server::grpc::Services::arbiter(served);
        let _ = ts2c_server::grpc::serve(services, listener, async {
            let _ = stopped.await;
        })
        .await;
    });
    ArbiterServerGuard {
        addr,
        handle,
        stop: Some(stop),
    }
}

/// An arbiter guarded by an external teacher, served over gRPC on loopback
/// until the test ends: run `run_id`, obs 3 / act 1, the `always` rule (the
/// teacher drives every state), asking the teacher that dials in on the
/// returned link within `deadline` and braking with `fallback` when it cannot.
pub async fn start_arbiter_with_teacher(
    run_id: &str,
    deadline: Duration,
    fallback: Vec<f32>,
) -> (ts2c_server::service::TeacherLink, ArbiterHandle, SocketAddr) {
    let config = ArbiterConfig {
        run_id: run_id.into(),
        obs_dim: 3,
        act_dim: 1,
        rule: ts2c_core::RuleConfig::Always,
        ensemble: ts2c_core::EnsembleConfig {
            members: 2,
            hidden: vec![8],
            ..ts2c_core::EnsembleConfig::default()
        },
        warmup_steps: 0,
        replay_capacity: 10,
        ..ArbiterConfig::default()
    };
    let link = ts2c_server::service::TeacherLink::default();
    let handle = ArbiterHandle::spawn(
        Arbiter::new(config, None).expect("arbiter config"),
        Duration::from_secs(5),
    )
    .expect("arbiter thread")
    .with_external_teacher(
        link.clone(),
        ts2c_server::service::ExternalTeacherConfig {
            deadline,
            fallback: Some(fallback),
        },
    )
    .expect("fallback fits");
    let (listener, addr) = ts2c_server::grpc::bind(([127, 0, 0, 1], 0).into())
        .await
        .expect("bind loopback");
    tokio::spawn(ts2c_server::grpc::serve(
        ts2c_server::grpc::Services::arbiter(handle.clone()),
        listener,
        std::future::pending(),
    ));
    (link, handle, addr)
}

/// A learner served over gRPC in this process.
pub async fn start_learner(
    config: ts2c_server::roles::learner::LearnerConfig,
) -> (SocketAddr, LearnerHandle, oneshot::Sender<()>) {
    let learner = ts2c_server::roles::learner::Learner::new(config).expect("learner config");
    let handle =
        LearnerHandle::spawn(learner, Duration::from_secs(30), None, None).expect("learner thread");
    let (listener, addr) = ts2c_server::grpc::bind(([127, 0, 0, 1], 0).into())
        .await
        .expect("bind loopback");
    let (stop, stopped) = oneshot::channel::<()>();
    let services = ts2c_server::grpc::Services {
        learner: Some(handle.clone()),
        ..Default::default()
    };
    tokio::spawn(async move {
        let _ = ts2c_server::grpc::serve(services, listener, async {
            let _ = stopped.await;
        })
        .await;
    });
    (addr, handle, stop)
}

/// One `Env.Run` stream of a session, as a remote client drives it: requests out, replies in.
pub struct EnvStream {
    tx: tokio::sync::mpsc::Sender<pb::EnvRequest>,
    rx: tonic::Streaming<pb::EnvReply>,
}

impl EnvStream {
    /// Opens session `session` of run `run` with `num_envs` train-mode envs;
    /// returns the stream and the open's answer.
    pub async fn open(
        ch: tonic::transport::Channel,
        run: &str,
        session: &str,
        num_envs: usize,
    ) -> (Self, pb::EnvReply) {
        let (tx, requests) = tokio::sync::mpsc::channel(4);
        tx.send(pb::EnvRequest {
            body: Some(pb::env_request::Body::Open(pb::EnvOpen {
                run_id: run.into(),
                session: session.into(),
                num_envs: num_envs as u32,
                mode: pb::EnvMode::Train as i32,
            })),
        })
        .await
        .unwrap();
        let mut rx = ts2c_proto::v1::env_client::EnvClient::new(ch)
            .run(tokio_stream::wrappers::ReceiverStream::new(requests))
            .await
            .unwrap()
            .into_inner();
        let opened = rx.message().await.unwrap().expect("the open's answer");
        (Self { tx, rx }, opened)
    }

    /// Sends tick `tick` and waits for its answer (or the status that ended the stream).
    ///
    /// # Errors
    /// The stream's status.
    pub async fn tick(
        &mut self,
        tick: u64,
        envs: Vec<pb::EnvReport>,
    ) -> Result<pb::EnvReply, tonic::Status> {
        let req = pb::EnvRequest {
            body: Some(pb::env_request::Body::Tick(pb::EnvTick { tick, envs })),
        };
        if self.tx.send(req).await.is_err() {
            return Err(tonic::Status::cancelled("stream closed"));
        }
        match self.rx.message().await {
            Ok(Some(reply)) => Ok(reply),
            Ok(None) => Err(tonic::Status::cancelled("stream ended")),
            Err(status) => Err(status),
        }
    }
}

/// `GET /metrics` on loopback `port`: the body, or `None` when nothing listens yet.
pub fn scrape_metrics(port: u16) -> Option<String> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(10))).ok()?;
    write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    Some(text.split_once("\r\n\r\n")?.1.to_string())
}

/// The value of the sample in `text` whose line starts with `prefix` (name and labels).
pub fn metric_value(text: &str, prefix: &str) -> f64 {
    text.lines()
        .find(|l| l.starts_with(prefix))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no sample {prefix} in\n{text}"))
}

/// A gRPC channel to `addr`.
pub async fn channel(addr: SocketAddr) -> tonic::transport::Channel {
    tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .expect("endpoint")
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await
        .expect("connect to in-process server")
}

/// A `ts2c` role running as a child process, killed when dropped; its stdout
/// and stderr go to files in `logs` so a failing test can show them.
pub struct RoleProcess {
    /// The process.
    pub child: std::process::Child,
    /// Its name (for messages).
    pub name: String,
    stdout: std::path::PathBuf,
    stderr: std::path::PathBuf,
}

impl RoleProcess {
    /// Starts `<binary> <args>` (the `ts2c` binary: `env!("CARGO_BIN_EXE_ts2c")` in
    /// the tests of its package), logging into `logs/<name>.{out,err}`.
    pub fn start(binary: &str, name: &str, args: &[String], logs: &std::path::Path) -> Self {
        let stdout = logs.join(format!("{name}.out"));
        let stderr = logs.join(format!("{name}.err"));
        let child = std::process::Command::new(binary)
            .args(args)
            .env("RUST_LOG", "warn,zenoh=error")
            .stdout(std::fs::File::create(&stdout).expect("stdout log"))
            .stderr(std::fs::File::create(&stderr).expect("stderr log"))
            .spawn()
            .unwrap_or_else(|e| panic!("starting ts2c {name}: {e}"));
        Self {
            child,
            name: name.into(),
            stdout,
            stderr,
        }
    }

    /// Its stdout and stderr so far.
    pub fn output(&self) -> (String, String) {
        (
            std::fs::read_to_string(&self.stdout).unwrap_or_default(),
            std::fs::read_to_string(&self.stderr).unwrap_or_default(),
        )
    }

    /// Waits at most `limit` for the process to exit; panics, showing its output, when it
    /// does not or when it fails. Returns its stdout.
    pub fn expect_success(&mut self, limit: Duration) -> String {
        let status = self.wait_exit(limit);
        let (out, err) = self.output();
        assert!(
            status.success(),
            "ts2c {} exited with {status}\nstdout:\n{out}\nstderr:\n{err}",
            self.name
        );
        out
    }

    /// Waits at most `limit` for the process to exit; panics, showing its output, when it
    /// does not or when it succeeds. Returns its stderr.
    pub fn expect_failure(&mut self, limit: Duration) -> String {
        let status = self.wait_exit(limit);
        let (out, err) = self.output();
        assert!(
            !status.success(),
            "ts2c {} succeeded where it should fail\nstdout:\n{out}\nstderr:\n{err}",
            self.name
        );
        err
    }

    /// Its exit status, within `limit` (killed and a panic, showing its output, beyond).
    fn wait_exit(&mut self, limit: Duration) -> std::process::ExitStatus {
        let start = std::time::Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().expect("waiting for a role") {
                return status;
            }
            if start.elapsed() > limit {
                let _ = self.child.kill();
                let (out, err) = self.output();
                panic!(
                    "ts2c {} still running after {limit:?}\nstdout:\n{out}\nstderr:\n{err}",
                    self.name
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Sends SIGTERM (a graceful stop).
    pub fn terminate(&self) {
        let status = std::process::Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .expect("running kill");
        assert!(status.success(), "kill -TERM {}", self.child.id());
    }
}

impl Drop for RoleProcess {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// A small embedded Pendulum TS2C run for the integration tests: the mediocre
/// rule teacher, two envs, nets of 32, a 400-step warmup, 3000 steps, no gRPC;
/// a test sets what it is about with struct update syntax.
pub fn small_pendulum_run(name: &str, runs_dir: &std::path::Path) -> ts2c_server::run::TrainConfig {
    ts2c_server::run::TrainConfig {
        name: name.into(),
        runs_dir: runs_dir.to_path_buf(),
        task: ts2c_server::run::Task::Pendulum,
        teacher: "pendulum-mediocre".into(),
        rule: ts2c_core::RuleConfig::ts2c(),
        total_steps: 3000,
        num_envs: 2,
        warmup_steps: 400,
        sac: ts2c_core::SacConfig {
            hidden: vec![32, 32],
            batch_size: 64,
            ..ts2c_core::SacConfig::default()
        },
        ensemble: ts2c_core::EnsembleConfig {
            members: 3,
            hidden: vec![32],
            batch_size: 64,
            ..ts2c_core::EnsembleConfig::default()
        },
        learning_starts: Some(200),
        max_ahead: 64,
        sync_every: 50,
        eval_every: 1000,
        eval_episodes: 1,
        final_eval_episodes: 2,
        grpc: String::new(),
        ..ts2c_server::run::TrainConfig::default()
    }
}

/// Runs `python -m pytest -q -p no:cacheprovider ARGS` from the repository
/// root with `TS2C_BIN` set to `binary` (the Python tests' server); whether it
/// passed, and everything it printed.
///
/// # Panics
/// When `python` cannot be started.
pub fn pytest(python: &std::ffi::OsStr, binary: &str, args: &[&str]) -> (bool, String) {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = std::process::Command::new(python)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
        .args(args)
        .env("TS2C_BIN", binary)
        .current_dir(&root)
        .output()
        .expect("running pytest");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}
