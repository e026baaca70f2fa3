//! The embedded Pendulum run as three processes (`ts2c learner`, `ts2c arbiter`,
//! `ts2c worker`) joined over zenoh on loopback; a learner stopped by
//! SIGTERM that checkpoints, is restarted, resumes, and loses nothing; a worker
//! killed and restarted that runs only the rest of its share; a second
//! learner or arbiter of a running run refused.

use std::path::Path;
use std::time::{Duration, Instant};

use ts2c_tests::RoleProcess;

/// A small Pendulum run: warmup 300 steps, then TS2C with thresholds
/// calibrated to 5% of the warmup states.
fn write_config(dir: &Path, name: &str, total_steps: u64) -> std::path::PathBuf {
    let path = dir.join(format!("{name}.toml"));
    let text = format!(
        r#"
name = "{name}"
runs_dir = "{runs}"
task = "pendulum"
teacher = "pendulum-mediocre"
total_steps = {total_steps}
num_envs = 2
warmup_steps = 300
learning_starts = 200
max_ahead = 64
sync_every = 50
checkpoint_every = 500
resend_after_s = 0.5
eval_every = 400
eval_episodes = 1
final_eval_episodes = 2
grpc = ""

[rule]
kind = "ts2c"

# So small an ensemble sees no gap of the paper's 1.2 after 300 steps; calibrated
# to 5% of the warmup states the rule intervenes, across processes.
[calibration]
takeover_rate = 0.05

[sac]
hidden = [32, 32]
batch_size = 64
actor_lr = 1e-3
critic_lr = 1e-3
alpha_lr = 1e-3

[ensemble]
members = 3
hidden = [32]
batch_size = 64
"#,
        runs = dir.join("runs").display()
    );
    std::fs::write(&path, text).expect("config");
    path
}

struct Endpoints {
    learner: String,
    arbiter: String,
}

fn endpoints() -> Endpoints {
    let port = || ts2c_server::zenoh::free_loopback_port().expect("free port");
    Endpoints {
        learner: format!("tcp/127.0.0.1:{}", port()),
        arbiter: format!("tcp/127.0.0.1:{}", port()),
    }
}

fn args(role: &str, config: &Path, extra: &[&str]) -> Vec<String> {
    let mut v = vec![
        role.to_string(),
        "--config".into(),
        config.display().to_string(),
    ];
    v.extend(extra.iter().map(ToString::to_string));
    v
}

fn learner(config: &Path, ep: &Endpoints, logs: &Path, name: &str) -> RoleProcess {
    RoleProcess::start(
        env!("CARGO_BIN_EXE_ts2c"),
        name,
        &args("learner", config, &["--listen", &ep.learner]),
        logs,
    )
}

fn arbiter(config: &Path, ep: &Endpoints, logs: &Path) -> RoleProcess {
    RoleProcess::start(
        env!("CARGO_BIN_EXE_ts2c"),
        "arbiter",
        &args(
            "arbiter",
            config,
            &["--listen", &ep.arbiter, "--connect", &ep.learner],
        ),
        logs,
    )
}

fn worker(config: &Path, ep: &Endpoints, logs: &Path) -> RoleProcess {
    named_worker(config, ep, logs, "worker")
}

fn named_worker(config: &Path, ep: &Endpoints, logs: &Path, name: &str) -> RoleProcess {
    RoleProcess::start(
        env!("CARGO_BIN_EXE_ts2c"),
        name,
        &args(
            "worker",
            config,
            &["--connect", &ep.learner, "--connect", &ep.arbiter],
        ),
        logs,
    )
}

/// A field of the learner's one-line JSON report.
fn field(json: &str, key: &str) -> f64 {
    let at = json
        .find(&format!("\"{key}\":"))
        .unwrap_or_else(|| panic!("{key} in {json}"));
    let rest = &json[at + key.len() + 3..];
    let end = rest.find([',', '}']).expect("value end");
    rest[..end]
        .trim()
        .parse()
        .unwrap_or_else(|_| panic!("{key} in {json}"))
}

/// Waits until the recorder has written its first evaluation row (400 steps, past the
/// 300 warmup steps) while the worker still runs.
fn wait_for_first_evaluation(csv: &Path, worker: &mut RoleProcess) {
    let start = Instant::now();
    while std::fs::read_to_string(csv).map_or(0, |c| c.lines().count()) < 2 {
        assert!(
            start.elapsed() < Duration::from_secs(180),
            "no evaluation row"
        );
        assert!(
            worker.child.try_wait().unwrap().is_none(),
            "the worker ended early"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn assert_run_dir_complete(dir: &Path, min_rows: usize) {
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics.csv");
    assert!(csv.starts_with("step,train_reward,train_cost,episode_takeover_rate,test_reward"));
    assert!(csv.lines().count() > min_rows, "{csv}");
    let report = std::fs::read_to_string(dir.join("report.md")).expect("report.md");
    assert!(report.contains("| student |") && report.contains("| teacher |"));
    for f in [
        "config.toml",
        "test_reward.png",
        "train_cost.png",
        "takeover_rate.png",
        "checkpoints/policy.safetensors",
        "checkpoints/learner/learner.safetensors",
        "checkpoints/learner/replay.safetensors",
    ] {
        assert!(dir.join(f).exists(), "{f} missing in {}", dir.display());
    }
}

#[test]
fn three_processes_train_pendulum_over_zenoh_on_loopback() {
    let tmp = tempfile::tempdir().unwrap();
    let config = write_config(tmp.path(), "three", 1200);
    let ep = endpoints();
    let mut l = learner(&config, &ep, tmp.path(), "learner");
    let mut a = arbiter(&config, &ep, tmp.path());
    let mut w = worker(&config, &ep, tmp.path());

    let worker_out = w.expect_success(Duration::from_secs(240));
    let report = l.expect_success(Duration::from_secs(60));
    a.expect_success(Duration::from_secs(30));

    assert_eq!(field(&worker_out, "steps"), 1200.0);
    let after = field(&worker_out, "steps_after_warmup");
    assert!(after > 0.0, "the worker ran past warmup");
    assert!(
        field(&worker_out, "takeovers_after_warmup") <= after,
        "takeovers after warmup are counted among the steps after warmup"
    );
    assert!(
        field(&worker_out, "policy_version") > 0.0,
        "policies reach the worker"
    );
    assert_eq!(
        field(&report, "env_steps"),
        1200.0,
        "every transition stored once"
    );
    assert!(
        field(&report, "updates") >= 1000.0,
        "one update per step after learning_starts"
    );
    let interventions: f64 = [
        "value_gap",
        "uncertainty",
        "action_unlikely",
        "value_range",
        "always",
    ]
    .iter()
    .map(|k| field(&report, k))
    .sum();
    let penalised = field(&report, "penalised_transitions");
    assert!(
        interventions > 0.0 && penalised > 0.0 && penalised <= interventions + 2.0,
        "takeover(s') flows for the rule's interventions after warmup only: \
         {penalised} penalised, {interventions} interventions: {report}"
    );
    assert_eq!(
        field(&report, "warmup"),
        300.0,
        "warmup decided 300 env steps"
    );
    assert!(
        field(&report, "ensemble_updates") > 0.0,
        "warmup trains the ensemble"
    );
    assert_eq!(field(&report, "resent_batches"), 0.0);
    assert_run_dir_complete(&tmp.path().join("runs").join("three"), 2);
}

#[test]
fn a_learner_stopped_by_sigterm_resumes_and_loses_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let config = write_config(tmp.path(), "resume", 2000);
    let ep = endpoints();
    let mut l = learner(&config, &ep, tmp.path(), "learner-1");
    let mut a = arbiter(&config, &ep, tmp.path());
    let mut w = worker(&config, &ep, tmp.path());
    let csv = tmp.path().join("runs").join("resume").join("metrics.csv");
    wait_for_first_evaluation(&csv, &mut w);
    l.terminate();
    let stopped = l.expect_success(Duration::from_secs(60));
    assert!(
        stopped.is_empty(),
        "no report from a stopped learner: {stopped}"
    );
    let (_, err) = l.output();
    assert!(err.contains("stopped; checkpoint in"), "{err}");
    let ckpt = tmp
        .path()
        .join("runs/resume/checkpoints/learner/learner.safetensors");
    assert!(ckpt.exists());

    let mut l2 = learner(&config, &ep, tmp.path(), "learner-2");
    let worker_out = w.expect_success(Duration::from_secs(240));
    let report = l2.expect_success(Duration::from_secs(60));
    a.expect_success(Duration::from_secs(30));
    let (_, err2) = l2.output();
    assert!(err2.contains("resumed the learner from"), "{err2}");
    assert_eq!(field(&worker_out, "steps"), 2000.0);
    assert!(
        field(&worker_out, "resent") > 0.0,
        "the worker re-published what the stopped learner never acked"
    );
    assert_eq!(
        field(&report, "env_steps"),
        2000.0,
        "every transition stored exactly once across the restart"
    );
    assert_run_dir_complete(&tmp.path().join("runs").join("resume"), 3);
}

#[test]
fn a_worker_killed_and_restarted_takes_only_the_rest_of_its_share() {
    let tmp = tempfile::tempdir().unwrap();
    let config = write_config(tmp.path(), "worker-restart", 1600);
    let ep = endpoints();
    let mut l = learner(&config, &ep, tmp.path(), "learner");
    let mut a = arbiter(&config, &ep, tmp.path());
    let mut w = worker(&config, &ep, tmp.path());
    let csv = tmp.path().join("runs/worker-restart/metrics.csv");
    wait_for_first_evaluation(&csv, &mut w);
    w.child.kill().unwrap();
    w.child.wait().unwrap();
    let mut w2 = named_worker(&config, &ep, tmp.path(), "worker-2");
    let worker_out = w2.expect_success(Duration::from_secs(240));
    let report = l.expect_success(Duration::from_secs(60));
    a.expect_success(Duration::from_secs(30));
    let second = field(&worker_out, "steps");
    assert!(
        second > 0.0 && second < 1600.0,
        "the rest of the share: {second}"
    );
    // What the killed worker published but the learner had not yet stored when its
    // successor started (at most 4 unacked batches of one step of 2 envs) may be counted
    // twice by the successor's share; nothing is stored twice and nothing is lost.
    let stored = field(&report, "env_steps");
    eprintln!("stored {stored}; the restarted worker ran {second} steps");
    assert!(
        (1600.0..=1608.0).contains(&stored),
        "{stored} stored for 1600 steps (before the fix: the whole share again)"
    );
    assert_run_dir_complete(&tmp.path().join("runs").join("worker-restart"), 3);
}

#[test]
fn a_second_learner_or_arbiter_of_a_running_run_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let config = write_config(tmp.path(), "twice", 1600);
    let ep = endpoints();
    let mut l = learner(&config, &ep, tmp.path(), "learner");
    let mut a = arbiter(&config, &ep, tmp.path());
    let checkpoints = tmp.path().join("runs/twice/checkpoints");
    let holder = |role: &str| {
        std::fs::read_to_string(checkpoints.join(role).join("lock"))
            .unwrap_or_default()
            .trim()
            .to_string()
    };
    let began = Instant::now();
    while holder("learner").is_empty() || holder("arbiter").is_empty() {
        assert!(
            began.elapsed() < Duration::from_secs(60),
            "the roles never took their directories"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(holder("learner"), l.child.id().to_string());
    assert_eq!(holder("arbiter"), a.child.id().to_string());
    let mut second_learner = learner(&config, &endpoints(), tmp.path(), "learner-2");
    let err = second_learner.expect_failure(Duration::from_secs(60));
    assert!(
        err.contains(&format!("in use by process {} (its learner", l.child.id())),
        "{err}"
    );
    let mut second_arbiter = RoleProcess::start(
        env!("CARGO_BIN_EXE_ts2c"),
        "arbiter-2",
        &args("arbiter", &config, &["--listen", &endpoints().arbiter]),
        tmp.path(),
    );
    let err = second_arbiter.expect_failure(Duration::from_secs(60));
    assert!(
        err.contains(&format!("in use by process {} (its arbiter", a.child.id())),
        "{err}"
    );
    assert!(l.child.try_wait().unwrap().is_none(), "the learner runs on");
    assert!(a.child.try_wait().unwrap().is_none(), "the arbiter runs on");
}

#[test]
fn an_arbiter_stopped_by_sigterm_resumes_without_a_second_warmup() {
    let tmp = tempfile::tempdir().unwrap();
    let config = write_config(tmp.path(), "arbiter-restart", 1600);
    let ep = endpoints();
    let mut l = learner(&config, &ep, tmp.path(), "learner");
    let mut a = arbiter(&config, &ep, tmp.path());
    let mut w = worker(&config, &ep, tmp.path());
    let csv = tmp.path().join("runs/arbiter-restart/metrics.csv");
    wait_for_first_evaluation(&csv, &mut w);
    a.terminate();
    a.expect_success(Duration::from_secs(60));
    let ckpt = tmp
        .path()
        .join("runs/arbiter-restart/checkpoints/arbiter/arbiter.safetensors");
    assert!(ckpt.exists(), "the arbiter checkpoints on SIGTERM");
    std::thread::sleep(Duration::from_millis(300));
    let mut a2 = RoleProcess::start(
        env!("CARGO_BIN_EXE_ts2c"),
        "arbiter-2",
        &args(
            "arbiter",
            &config,
            &["--listen", &ep.arbiter, "--connect", &ep.learner],
        ),
        tmp.path(),
    );
    let worker_out = w.expect_success(Duration::from_secs(240));
    let report = l.expect_success(Duration::from_secs(60));
    a2.expect_success(Duration::from_secs(30));
    let (_, err) = a2.output();
    assert!(err.contains("resumed the arbiter from"), "{err}");
    assert_eq!(
        field(&worker_out, "steps"),
        1600.0,
        "the worker waited for the arbiter"
    );
    assert_eq!(field(&report, "env_steps"), 1600.0);
    let updates = field(&report, "ensemble_updates");
    assert!(
        updates > 0.0 && updates <= 300.0,
        "the ensemble trained in the first warmup only: {updates} updates"
    );
}

/// A remote client drives Pendulum envs through `Env.Run` on the arbiter process
/// (`ts2c arbiter --grpc`) of a three-process run: its steps reach the learner
/// process, each stored once under the session's id.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_arbiter_process_hosts_remote_envs() {
    use ts2c_proto::v1 as pb;
    use ts2c_sim::{BatchedEnv, Pendulum, StepBatch};

    let tmp = tempfile::tempdir().unwrap();
    // Long enough that the run does not end while the client steps.
    let config = write_config(tmp.path(), "remote", 100_000);
    let ep = endpoints();
    let port = |_| ts2c_server::zenoh::free_loopback_port().expect("free port");
    let (arbiter_grpc, learner_grpc) = (
        format!("127.0.0.1:{}", port(0)),
        format!("127.0.0.1:{}", port(1)),
    );
    let bin = env!("CARGO_BIN_EXE_ts2c");
    let l = RoleProcess::start(
        bin,
        "learner",
        &args(
            "learner",
            &config,
            &["--listen", &ep.learner, "--grpc", &learner_grpc],
        ),
        tmp.path(),
    );
    let a = RoleProcess::start(
        bin,
        "arbiter",
        &args(
            "arbiter",
            &config,
            &[
                "--listen",
                &ep.arbiter,
                "--connect",
                &ep.learner,
                "--grpc",
                &arbiter_grpc,
            ],
        ),
        tmp.path(),
    );
    let _w = worker(&config, &ep, tmp.path());

    let connect = |addr: String| async move {
        let start = Instant::now();
        loop {
            let endpoint =
                tonic::transport::Endpoint::from_shared(format!("http://{addr}")).unwrap();
            match endpoint.connect().await {
                Ok(ch) => break ch,
                Err(e) => {
                    assert!(start.elapsed() < Duration::from_secs(60), "{addr}: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            }
        }
    };
    let ch = connect(arbiter_grpc).await;
    // The sessions answer UNAVAILABLE until the learner's first policy arrives.
    let start = Instant::now();
    let (mut stream, opened) = ts2c_tests::EnvStream::open(ch.clone(), "remote", "py-far", 1).await;
    let mut env = Pendulum::new(1).unwrap();
    let mut obs = vec![0.0; 3];
    env.reset(3, &mut obs);
    let reset = pb::EnvReport {
        env_id: 0,
        reset: true,
        obs: obs.clone(),
        ..Default::default()
    };
    let mut reply = loop {
        match stream.tick(1, vec![reset.clone()]).await {
            Ok(r) => break r,
            Err(s) if s.code() == tonic::Code::Unavailable => {
                assert!(start.elapsed() < Duration::from_secs(60), "{s}");
                tokio::time::sleep(Duration::from_millis(200)).await;
                stream = ts2c_tests::EnvStream::open(ch.clone(), "remote", "py-far", 1)
                    .await
                    .0;
            }
            Err(s) => panic!("{s}"),
        }
    };
    let mut out = StepBatch::default();
    for tick in 2..=101 {
        let unit = reply.envs[0].action.clone();
        let mut action = vec![0.0; 1];
        env.action_space().from_unit(&unit, &mut action);
        env.step(&action, &mut out).unwrap();
        let report = pb::EnvReport {
            env_id: 0,
            obs: out.next_obs.clone(),
            reward: out.reward[0],
            terminated: out.terminated[0],
            truncated: out.truncated[0],
            ..Default::default()
        };
        reply = stream.tick(tick, vec![report]).await.unwrap();
    }
    let mut learner =
        ts2c_proto::v1::learner_client::LearnerClient::new(connect(learner_grpc).await);
    let start = Instant::now();
    let stored = loop {
        let stats = learner
            .stats(pb::StatsRequest {
                run_id: "remote".into(),
            })
            .await
            .unwrap()
            .into_inner();
        let n = stats
            .stored_by_worker
            .get(&opened.worker_id)
            .copied()
            .unwrap_or(0);
        if n >= 100 || start.elapsed() > Duration::from_secs(20) {
            break n;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(stored, 100, "the client's 100 steps, each stored once");
    drop((l, a));
}

/// The fault found by injection: a learner killed with SIGKILL after a checkpoint
/// and restarted refused every batch the worker re-sent, since the transitions it
/// had acknowledged since that checkpoint were gone. With the journal of
/// acknowledged transitions, a learner killed at 10 random points (during a
/// restore, a replay, a checkpoint, between a store and its ack) and restarted
/// each time finishes the run with every step stored exactly once.
#[test]
fn a_learner_killed_at_ten_random_points_loses_no_acknowledged_transition() {
    use rand::{Rng, SeedableRng};

    let tmp = tempfile::tempdir().unwrap();
    let total = 2400;
    let config = write_config(tmp.path(), "sigkill", total);
    let ep = endpoints();
    let mut l = learner(&config, &ep, tmp.path(), "learner-0");
    let mut a = arbiter(&config, &ep, tmp.path());
    let mut w = worker(&config, &ep, tmp.path());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
    let started = Instant::now();
    for kill in 1..=10 {
        let after = Duration::from_millis(rng.random_range(300..2500));
        std::thread::sleep(after);
        assert!(
            w.child.try_wait().unwrap().is_none(),
            "the worker ended before kill {kill}"
        );
        l.child.kill().unwrap();
        l.child.wait().unwrap();
        eprintln!(
            "kill {kill} after {after:?} ({:.1} s into the run)",
            started.elapsed().as_secs_f64()
        );
        l = learner(&config, &ep, tmp.path(), &format!("learner-{kill}"));
    }
    let worker_out = w.expect_success(Duration::from_secs(300));
    let report = l.expect_success(Duration::from_secs(60));
    a.expect_success(Duration::from_secs(30));
    eprintln!(
        "finished {:.1} s after the first start; worker: {worker_out}; learner: {report}",
        started.elapsed().as_secs_f64()
    );
    let (_, err) = l.output();
    assert!(err.contains("resumed the learner from"), "{err}");
    assert_eq!(field(&worker_out, "steps"), total as f64);
    assert_eq!(
        field(&report, "env_steps"),
        total as f64,
        "every step the worker produced stored exactly once across 10 SIGKILLs"
    );
    assert_run_dir_complete(&tmp.path().join("runs").join("sigkill"), 3);
}

/// The multi-host layout on one machine: a `ts2c router` and three roles that
/// each dial only the router (`--router`: no role listens), so every key crosses
/// it. The roles start first, as they may beside a router: they wait for it.
#[test]
fn three_processes_meet_at_a_zenoh_router() {
    let tmp = tempfile::tempdir().unwrap();
    let router_at = format!(
        "tcp/127.0.0.1:{}",
        ts2c_server::zenoh::free_loopback_port().unwrap()
    );
    run_through_router(tmp.path(), "routed", &router_at, &[], &[]);
}

/// As between hosts: the router takes TLS links only, checks each role's
/// client certificate (mTLS) against the CA and its zenoh user and password
/// (a users file); the roles check the router's certificate. All of it is
/// zenoh's own (its `tls/` links and `usrpwd`), set from the flags. What it
/// refuses is in `tests/tests/zenoh_security.rs`.
#[test]
fn three_processes_meet_at_a_tls_router_that_checks_certificates_and_users() {
    use ts2c_tests::certs::{TestCa, write};
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let ca = TestCa::new("ts2c zenoh CA");
    let (router_cert, router_key) = ca.leaf(&["127.0.0.1", "localhost"], 2100);
    let (role_cert, role_key) = ca.leaf(&["ts2c-role"], 2100);
    let path = |name: &str, bytes: &[u8]| write(dir, name, bytes).display().to_string();
    let ca = path("ca.pem", &ca.pem());
    let users = path("users", b"role:s3cret\n");
    let password = path("password", b"s3cret\n");
    let (router_cert, router_key) = (
        path("router.pem", &router_cert),
        path("router.key", &router_key),
    );
    let (role_cert, role_key) = (path("role.pem", &role_cert), path("role.key", &role_key));
    let router_flags = [
        "--zenoh-tls-ca",
        &ca,
        "--zenoh-tls-cert",
        &router_cert,
        "--zenoh-tls-key",
        &router_key,
        "--zenoh-mtls",
        "--zenoh-users-file",
        &users,
    ];
    let role_flags = [
        "--zenoh-tls-ca",
        &ca,
        "--zenoh-tls-cert",
        &role_cert,
        "--zenoh-tls-key",
        &role_key,
        "--zenoh-mtls",
        "--zenoh-user",
        "role",
        "--zenoh-password-file",
        &password,
    ];
    let router_at = format!(
        "tls/127.0.0.1:{}",
        ts2c_server::zenoh::free_loopback_port().unwrap()
    );
    run_through_router(dir, "routed-tls", &router_at, &router_flags, &role_flags);
}

/// Starts the three roles dialing only `router_at` (each with `role_flags`),
/// checks that they wait for it, starts the router (with `router_flags`) and
/// checks that the run finishes with its steps stored once.
fn run_through_router(
    dir: &Path,
    name: &str,
    router_at: &str,
    router_flags: &[&str],
    role_flags: &[&str],
) {
    let config = write_config(dir, name, 1200);
    let bin = env!("CARGO_BIN_EXE_ts2c");
    let role_args = [&["--router", router_at][..], role_flags].concat();
    let start = |role: &str| RoleProcess::start(bin, role, &args(role, &config, &role_args), dir);
    let (mut l, mut a, mut w) = (start("learner"), start("arbiter"), start("worker"));
    std::thread::sleep(Duration::from_millis(1500));
    for role in [&mut l, &mut a, &mut w] {
        assert!(
            role.child.try_wait().unwrap().is_none(),
            "ts2c {} waits for its router: {:?}",
            role.name,
            role.output()
        );
    }
    let router_args: Vec<String> = ["router", "--listen", router_at]
        .iter()
        .chain(router_flags)
        .map(ToString::to_string)
        .collect();
    let mut router = RoleProcess::start(bin, "router", &router_args, dir);
    let worker_out = w.expect_success(Duration::from_secs(240));
    let report = l.expect_success(Duration::from_secs(60));
    a.expect_success(Duration::from_secs(30));
    assert_eq!(field(&worker_out, "steps"), 1200.0);
    assert_eq!(field(&report, "env_steps"), 1200.0);
    assert!(field(&worker_out, "policy_version") > 0.0);
    assert_run_dir_complete(&dir.join("runs").join(name), 2);
    router.terminate();
    router.expect_success(Duration::from_secs(30));
    let (_, err) = router.output();
    assert!(err.contains("zenoh router"), "{err}");
}

/// Mounts a tmpfs of `kib` KiB at `dir` (root only); `None` when this machine refuses.
fn mount_tmpfs(dir: &Path, kib: u64) -> Option<()> {
    std::fs::create_dir_all(dir).ok()?;
    let out = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={kib}k"), "tmpfs"])
        .arg(dir)
        .output()
        .ok()?;
    out.status.success().then_some(())
}

/// Mounts the tmpfs at `dir` again with `options` (`size=...k`, `ro`).
fn remount_tmpfs(dir: &Path, options: &str) {
    let out = std::process::Command::new("mount")
        .args(["-o", &format!("remount,{options}")])
        .arg(dir)
        .output()
        .expect("mount");
    assert!(out.status.success(), "{out:?}");
}

/// Unmounts the tmpfs when the test ends, however it ends.
struct Mounted(std::path::PathBuf);

impl Drop for Mounted {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).output();
    }
}

/// The fault found by injection: at a full disk the learner silently stopped
/// storing and training while its status still answered, and the acknowledged
/// transitions were lost. Now the learner's checkpoint directory on a tmpfs too
/// small for the run: the learner stops at once with the error; given room and
/// started again, it finishes the run with every step stored once. Needs root
/// (mount); elsewhere it says so and passes.
#[test]
fn a_full_disk_stops_the_learner_with_the_error_and_a_restart_finishes_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let config = write_config(tmp.path(), "full-disk", 1600);
    let dir = tmp.path().join("runs/full-disk/checkpoints/learner");
    if mount_tmpfs(&dir, 192).is_none() {
        eprintln!("skipped: cannot mount a tmpfs here (needs root)");
        return;
    }
    let _mounted = Mounted(dir.clone());
    let ep = endpoints();
    let mut l = learner(&config, &ep, tmp.path(), "learner-1");
    let mut a = arbiter(&config, &ep, tmp.path());
    let mut w = worker(&config, &ep, tmp.path());
    let start = Instant::now();
    let status = loop {
        if let Some(status) = l.child.try_wait().unwrap() {
            break status;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the learner never noticed the full disk:\n{}\n{:?}",
            l.output().1,
            std::fs::read_dir(&dir).map(|d| d
                .map(|e| e.map(|e| (e.file_name(), e.metadata().map(|m| m.len()).unwrap_or(0))))
                .collect::<Vec<_>>())
        );
        assert!(
            w.child.try_wait().unwrap().is_none(),
            "the run ended before the disk filled"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let (_, err) = l.output();
    assert!(!status.success(), "the learner stops with an error: {err}");
    assert!(err.contains("No space left on device"), "{err}");
    eprintln!(
        "the learner stopped {:.1} s into the run: {}",
        start.elapsed().as_secs_f64(),
        err.lines().last().unwrap_or_default()
    );
    remount_tmpfs(&dir, "size=65536k");
    let mut l2 = learner(&config, &ep, tmp.path(), "learner-2");
    let worker_out = w.expect_success(Duration::from_secs(240));
    let report = l2.expect_success(Duration::from_secs(60));
    a.expect_success(Duration::from_secs(30));
    assert_eq!(field(&worker_out, "steps"), 1600.0);
    assert_eq!(
        field(&report, "env_steps"),
        1600.0,
        "every step stored once across the full disk"
    );
}

/// The fault found by injection: with a read-only run directory the learner
/// stopped at once, the arbiter only at its first checkpoint (60 s) and the
/// worker after waiting for it (120 s). Now each role checks at its start that
/// it can write its checkpoints: learner and arbiter stop at once, naming the
/// directory (the worker writes nothing; it waits for its peers as after any
/// peer's restart). Needs root (mount); elsewhere it says so and passes.
#[test]
fn a_read_only_run_directory_stops_the_learner_and_the_arbiter_at_once() {
    let tmp = tempfile::tempdir().unwrap();
    let config = write_config(tmp.path(), "read-only", 1600);
    let dir = tmp.path().join("runs/read-only");
    if mount_tmpfs(&dir, 1024).is_none() {
        eprintln!("skipped: cannot mount a tmpfs here (needs root)");
        return;
    }
    let _mounted = Mounted(dir.clone());
    remount_tmpfs(&dir, "ro");
    let ep = endpoints();
    let start = Instant::now();
    let mut roles = [
        learner(&config, &ep, tmp.path(), "learner"),
        arbiter(&config, &ep, tmp.path()),
    ];
    for role in &mut roles {
        let status = loop {
            if let Some(status) = role.child.try_wait().unwrap() {
                break status;
            }
            assert!(
                start.elapsed() < Duration::from_secs(30),
                "a role did not notice the read-only run directory:\n{}",
                role.output().1
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        let (_, err) = role.output();
        assert!(!status.success(), "{err}");
        assert!(err.contains("Read-only file system"), "{err}");
        assert!(err.contains("runs/read-only/checkpoints/"), "{err}");
        eprintln!(
            "stopped {:.2} s after the start: {}",
            start.elapsed().as_secs_f64(),
            err.lines().last().unwrap_or_default()
        );
    }
}

/// `docker compose up --scale worker=N` starts N copies of one command line:
/// workers with `--index auto` ask the learner for a slot. Two slots, three
/// workers: two run and the third waits as a spare; a running one killed,
/// the spare takes its slot up with the rest of that slot's share, and the
/// run finishes with its steps stored once.
#[test]
fn workers_without_a_number_take_free_slots_and_a_spare_replaces_a_dead_one() {
    let tmp = tempfile::tempdir().unwrap();
    let config = write_config(tmp.path(), "auto-slots", 2400);
    let ep = endpoints();
    let start = |role: &str, name: &str, extra: &[&str]| {
        let extra = [&["--set", "workers=2"][..], extra].concat();
        RoleProcess::start(
            env!("CARGO_BIN_EXE_ts2c"),
            name,
            &args(role, &config, &extra),
            tmp.path(),
        )
    };
    let mut l = start("learner", "learner", &["--listen", &ep.learner]);
    let mut a = start(
        "arbiter",
        "arbiter",
        &["--listen", &ep.arbiter, "--connect", &ep.learner],
    );
    let auto = [
        "--index",
        "auto",
        "--connect",
        &ep.learner,
        "--connect",
        &ep.arbiter,
    ];
    let mut workers: Vec<RoleProcess> = (0..3)
        .map(|i| start("worker", &format!("worker-{i}"), &auto))
        .collect();
    // A worker's first line names the slot it was granted.
    let slot_of = |w: &RoleProcess| -> Option<usize> {
        w.output().1.lines().find_map(|line| {
            let (_, rest) = line.split_once("] run auto-slots worker ")?;
            rest.split_whitespace().next()?.parse().ok()
        })
    };
    let csv = tmp.path().join("runs/auto-slots/metrics.csv");
    let began = Instant::now();
    let slots = loop {
        let slots: Vec<Option<usize>> = workers.iter().map(slot_of).collect();
        let evaluated = std::fs::read_to_string(&csv).map_or(0, |c| c.lines().count()) >= 2;
        if evaluated && slots.iter().flatten().count() == 2 {
            break slots;
        }
        assert!(
            began.elapsed() < Duration::from_secs(120),
            "slots {slots:?}, evaluated {evaluated}"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut granted: Vec<usize> = slots.iter().flatten().copied().collect();
    granted.sort_unstable();
    assert_eq!(granted, [0, 1], "two slots, one each");
    let spare = slots.iter().position(Option::is_none).expect("a spare");
    assert!(
        workers[spare].child.try_wait().unwrap().is_none(),
        "the spare waits"
    );
    let victim = slots.iter().position(|s| *s == Some(0)).expect("slot 0");
    workers[victim].child.kill().unwrap();
    workers[victim].child.wait().unwrap();
    let killed_at = Instant::now();
    while slot_of(&workers[spare]).is_none() {
        assert!(
            killed_at.elapsed() < Duration::from_secs(30),
            "the spare never took the dead worker's slot:\n{}",
            workers[spare].output().1
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    eprintln!(
        "the spare took slot 0 {:.2} s after its worker was killed",
        killed_at.elapsed().as_secs_f64()
    );
    assert_eq!(slot_of(&workers[spare]), Some(0));
    let mut steps = 0.0;
    for (i, w) in workers.iter_mut().enumerate() {
        if i != victim {
            steps += field(&w.expect_success(Duration::from_secs(240)), "steps");
        }
    }
    let report = l.expect_success(Duration::from_secs(60));
    a.expect_success(Duration::from_secs(30));
    let stored = field(&report, "env_steps");
    eprintln!("stored {stored}; the two workers left ran {steps} steps");
    // As with a restarted worker: what the dead one published but was not yet
    // stored may be stepped again by its successor (at most 4 batches of 2 envs).
    assert!(
        (2400.0..=2408.0).contains(&stored),
        "{stored} stored for 2400 steps"
    );
    assert_run_dir_complete(&tmp.path().join("runs").join("auto-slots"), 3);
}
