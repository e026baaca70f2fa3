//! `docker compose up` for real: the image built `FROM scratch` by
//! `deploy/stage` (no registry), the learner, the arbiter and two workers
//! (`--scale worker=2`, each granted its slot by the learner) as containers,
//! a short Pendulum run to its end; then the learner killed
//! (`docker kill`) and started again and the worker cut off the network for
//! 20 s, with every step stored exactly once.
//!
//! Skipped, saying why, where no Docker engine or compose tool answers, unless
//! `TS2C_REQUIRE_DOCKER=1` (as `.ci/run` sets where an engine is present).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The compose tool: `docker compose` (v2) or `docker-compose` (v1).
fn compose_tool() -> Option<Vec<&'static str>> {
    let works = |cmd: &[&str]| {
        Command::new(cmd[0])
            .args(&cmd[1..])
            .arg("version")
            .output()
            .is_ok_and(|o| o.status.success())
    };
    let engine = Command::new("docker")
        .arg("info")
        .output()
        .is_ok_and(|o| o.status.success());
    if !engine {
        return None;
    }
    [vec!["docker", "compose"], vec!["docker-compose"]]
        .into_iter()
        .find(|c| works(c))
}

/// The compose tool, or `None` after printing why the test is skipped.
fn compose_or_skip() -> Option<Vec<&'static str>> {
    let tool = compose_tool();
    if tool.is_none() {
        assert!(
            std::env::var("TS2C_REQUIRE_DOCKER").as_deref() != Ok("1"),
            "TS2C_REQUIRE_DOCKER=1 but no Docker engine with a compose tool answers"
        );
        eprintln!("skipped: no Docker engine with a compose tool (docker info, docker compose)");
    }
    tool
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The image of this test binary's `ts2c`, staged and built once: its tag and
/// its build context (compose checks that the context exists even with `--no-build`).
fn image() -> &'static (String, PathBuf) {
    static IMAGE: OnceLock<(tempfile::TempDir, (String, PathBuf))> = OnceLock::new();
    let (_, image) = IMAGE.get_or_init(|| {
        let dir = tempfile::tempdir().expect("stage dir");
        let context = dir.path().join("image");
        run(Command::new(repo().join("deploy/stage"))
            .arg(env!("CARGO_BIN_EXE_ts2c"))
            .arg(&context));
        let tag = format!("ts2c-test:{}", std::process::id());
        run(Command::new("docker")
            .args(["build", "--quiet", "-t", &tag])
            .arg(&context));
        (dir, (tag, context))
    });
    image
}

/// One compose project of the repository's `deploy/compose.yaml`, brought down when dropped.
struct Stack {
    tool: Vec<&'static str>,
    project: String,
    runs: tempfile::TempDir,
    env: Vec<(String, String)>,
}

impl Stack {
    /// A project running `config` (written into its runs folder) under `name`.
    fn new(tool: Vec<&'static str>, name: &str, config: &str) -> Self {
        let runs = tempfile::tempdir().expect("runs dir");
        std::fs::write(runs.path().join(format!("{name}.toml")), config).expect("config");
        let port = || {
            ts2c_server::zenoh::free_loopback_port()
                .expect("free port")
                .to_string()
        };
        let env = vec![
            ("TS2C_IMAGE".into(), image().0.clone()),
            ("TS2C_IMAGE_DIR".into(), image().1.display().to_string()),
            ("TS2C_RUNS".into(), runs.path().display().to_string()),
            ("TS2C_CONFIG".into(), format!("runs/{name}.toml")),
            ("TS2C_LEARNER_PORT".into(), port()),
            ("TS2C_ARBITER_PORT".into(), port()),
            ("RUST_LOG".into(), "warn".into()),
        ];
        Self {
            tool,
            project: format!("ts2c-test-{}-{name}", std::process::id()),
            runs,
            env,
        }
    }

    /// The compose command of this project with `args`.
    fn command(&self, args: &[&str]) -> Command {
        let mut cmd = Command::new(self.tool[0]);
        cmd.args(&self.tool[1..])
            .args(["-p", &self.project, "-f"])
            .arg(repo().join("deploy/compose.yaml"))
            .args(args)
            .envs(self.env.iter().map(|(k, v)| (k, v)));
        cmd
    }

    fn compose(&self, args: &[&str]) -> Output {
        run(&mut self.command(args))
    }

    /// The container ids of `service` (one per replica).
    fn containers(&self, service: &str) -> Vec<String> {
        let out = self.compose(&["ps", "-q", service]);
        let ids: Vec<String> = String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .map(String::from)
            .collect();
        assert!(!ids.is_empty(), "no container for {service}");
        ids
    }

    /// The container id of `service`, which has one replica.
    fn container(&self, service: &str) -> String {
        let ids = self.containers(service);
        assert_eq!(ids.len(), 1, "{service} has {} replicas", ids.len());
        ids[0].clone()
    }

    fn logs(&self) -> String {
        let out = self.compose(&["logs", "--no-color"]);
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// Waits for `service`'s container to exit; returns its exit code.
    fn wait(&self, service: &str, limit: Duration) -> i64 {
        self.wait_for(&self.container(service), service, limit)
    }

    /// Waits for container `id` of `service` to exit; returns its exit code.
    fn wait_for(&self, id: &str, service: &str, limit: Duration) -> i64 {
        let start = Instant::now();
        loop {
            let out = run(Command::new("docker").args([
                "inspect",
                "-f",
                "{{.State.Status}} {{.State.ExitCode}} {{.RestartCount}}",
                id,
            ]));
            let state = String::from_utf8_lossy(&out.stdout).trim().to_string();
            let mut parts = state.split(' ');
            if parts.next() == Some("exited") {
                return parts.next().and_then(|c| c.parse().ok()).unwrap_or(-1);
            }
            assert!(
                start.elapsed() < limit,
                "{service} still {state} after {limit:?}\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    fn run_dir(&self, name: &str) -> PathBuf {
        self.runs.path().join(name)
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        let _ = self
            .command(&["down", "--volumes", "--timeout", "5"])
            .output();
        // Files the containers (root) wrote: let the temp dir go.
        let _ = Command::new("chmod")
            .args(["-R", "a+rwX"])
            .arg(self.runs.path())
            .output();
    }
}

/// A short Pendulum TS2C run of `workers` workers: warmup 500, small nets.
fn config(name: &str, total_steps: u64, workers: usize) -> String {
    format!(
        r#"
name = "{name}"
workers = {workers}
task = "pendulum"
teacher = "pendulum-mediocre"
total_steps = {total_steps}
num_envs = 2
warmup_steps = 500
learning_starts = 400
max_ahead = 64
sync_every = 50
checkpoint_every = 400
resend_after_s = 0.5
eval_every = 1000
eval_episodes = 1
final_eval_episodes = 2
grpc = ""

[rule]
kind = "ts2c"

[calibration]
takeover_rate = 0.05

[sac]
hidden = [32, 32]
batch_size = 64

[ensemble]
members = 3
hidden = [32]
batch_size = 64
"#
    )
}

/// A field of the learner's one-line JSON report.
fn field(report: &serde_json::Value, key: &str) -> f64 {
    report[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} in {report}"))
}

fn report(stack: &Stack, name: &str) -> serde_json::Value {
    let dir = stack.run_dir(name);
    for f in [
        "config.toml",
        "metrics.csv",
        "report.md",
        "report.json",
        "test_reward.png",
        "checkpoints/learner/learner.safetensors",
        "checkpoints/arbiter/arbiter.safetensors",
    ] {
        assert!(dir.join(f).exists(), "{f} missing in {}", dir.display());
    }
    let text = std::fs::read_to_string(dir.join("report.json")).expect("report.json");
    serde_json::from_str(&text).expect("report.json is JSON")
}

#[test]
fn compose_up_trains_a_pendulum_run_with_two_scaled_workers() {
    let Some(tool) = compose_or_skip() else {
        return;
    };
    let name = "compose-up";
    let total = 2000;
    let stack = Stack::new(tool, name, &config(name, total, 2));
    let started = Instant::now();
    stack.compose(&["up", "-d", "--no-build", "--scale", "worker=2"]);
    let code = stack.wait("learner", Duration::from_secs(600));
    assert_eq!(code, 0, "the learner failed\n{}", stack.logs());
    let workers = stack.containers("worker");
    assert_eq!(workers.len(), 2);
    for id in &workers {
        assert_eq!(stack.wait_for(id, "worker", Duration::from_secs(60)), 0);
    }
    assert_eq!(stack.wait("arbiter", Duration::from_secs(60)), 0);
    let logs = stack.logs();
    for slot in ["worker 0 on zenoh", "worker 1 on zenoh"] {
        assert!(logs.contains(slot), "no replica ran as {slot}\n{logs}");
    }
    let report = report(&stack, name);
    eprintln!(
        "compose run of {total} steps in {:.1} s: {report}",
        started.elapsed().as_secs_f64()
    );
    assert_eq!(field(&report, "env_steps"), total as f64);
}

#[test]
fn a_killed_learner_and_a_cut_off_worker_lose_and_duplicate_nothing() {
    let Some(tool) = compose_or_skip() else {
        return;
    };
    let name = "compose-faults";
    let total = 4000;
    let stack = Stack::new(tool, name, &config(name, total, 1));
    let started = Instant::now();
    stack.compose(&["up", "-d", "--no-build"]);
    let csv = stack.run_dir(name).join("metrics.csv");
    // Past the first evaluation (step 1000): the learner has checkpointed and acknowledged more since.
    while std::fs::read_to_string(&csv).map_or(0, |c| c.lines().count()) < 2 {
        assert!(
            started.elapsed() < Duration::from_secs(300),
            "no evaluation row\n{}",
            stack.logs()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let learner = stack.container("learner");
    run(Command::new("docker").args(["kill", &learner]));
    let killed = started.elapsed();
    std::thread::sleep(Duration::from_secs(2));
    run(Command::new("docker").args(["start", &learner]));
    let worker = stack.container("worker");
    let network = format!("{}_default", stack.project);
    std::thread::sleep(Duration::from_secs(3));
    run(Command::new("docker").args(["network", "disconnect", &network, &worker]));
    let cut = started.elapsed();
    std::thread::sleep(Duration::from_secs(20));
    run(Command::new("docker").args(["network", "connect", &network, &worker]));
    let code = stack.wait("learner", Duration::from_secs(600));
    assert_eq!(code, 0, "the learner failed\n{}", stack.logs());
    let finished = started.elapsed();
    assert_eq!(stack.wait("worker", Duration::from_secs(60)), 0);
    let report = report(&stack, name);
    let logs = stack.logs();
    assert!(logs.contains("resumed the learner from"), "{logs}");
    eprintln!(
        "learner killed at {:.1} s, worker cut off at {:.1} s for 20 s, run of {total} steps \
         finished at {:.1} s: {report}",
        killed.as_secs_f64(),
        cut.as_secs_f64(),
        finished.as_secs_f64()
    );
    assert_eq!(
        field(&report, "env_steps"),
        total as f64,
        "every step stored exactly once"
    );
}
