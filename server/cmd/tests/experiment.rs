//! `ts2c experiment` on a tiny Pendulum sweep (2 methods x 2 seeds, 3000
//! steps each): killed half way, run again, it continues the stopped run from
//! its checkpoints (taking every step once), starts again one stopped before
//! its first checkpoint, never reruns a finished one, and its summary is what
//! `ts2c experiment report` makes of the runs; a changed config is refused;
//! another experiment sharing its runs takes those of the same config. A
//! remote cell runs with its client (the Python package) beside it, and a
//! client that crashes mid-episode is started again and goes on. Two sweeps of
//! one file side by side split its runs, each run by one of them.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn ts2c() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ts2c"))
}

fn write_file(dir: &Path, total_steps: u64) -> PathBuf {
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/configs");
    let text = format!(
        r#"
tasks = ["pendulum"]
seeds = [0, 1]
set = {{ total_steps = {total_steps}, eval_every = 500, eval_episodes = 1, final_eval_episodes = 2, checkpoint_every = 200, sac = {{ hidden = [32], batch_size = 32 }}, ensemble = {{ members = 2, hidden = [32], batch_size = 32 }} }}

[[methods]]
name = "ts2c"
config = "{c}/{{task}}-ts2c.toml"
set = {{ warmup_steps = 300 }}

[[methods]]
name = "sac"
config = "{c}/{{task}}-sac.toml"
"#,
        c = configs.display()
    );
    let path = dir.join("tiny.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn a_killed_sweep_continues_without_rerunning_finished_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let file = write_file(tmp.path(), 3000);
    let runs = tmp.path().join("tiny/runs");
    let first = runs.join("pendulum-ts2c-s0");
    let second = runs.join("pendulum-sac-s0");

    let mut sweep = ts2c()
        .arg("experiment")
        .arg(&file)
        .args(["--jobs", "1"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let limit = Duration::from_secs(240);
    wait_for("the first run to finish", limit, || {
        first.join("report.json").exists()
    });
    wait_for("a checkpoint of the second run", limit, || {
        second
            .join("checkpoints/learner/learner.safetensors")
            .exists()
    });
    sweep.kill().unwrap();
    sweep.wait().unwrap();
    // The run holds its cell's lock with the sweep: until it has stopped, no
    // sweep started now may take the cell.
    let lock = std::fs::File::open(tmp.path().join("tiny/locks/pendulum-sac-s0/lock")).unwrap();
    let stopped = || {
        std::fs::read_to_string(second.join("train.log"))
            .is_ok_and(|l| l.contains("interrupted") || l.contains("report:"))
    };
    match lock.try_lock() {
        Err(std::fs::TryLockError::WouldBlock) => {}
        other => assert!(
            stopped(),
            "the cell's lock was free while its run ran: {other:?}"
        ),
    }
    drop(lock);
    // The run gets SIGTERM when the sweep dies: it checkpoints and stops.
    wait_for("the second run to stop", Duration::from_secs(60), || {
        std::fs::read_to_string(second.join("train.log"))
            .is_ok_and(|l| l.contains("interrupted") || l.contains("report:"))
    });
    let finished = std::fs::read(first.join("report.json")).unwrap();
    let finished_at = std::fs::metadata(first.join("report.json"))
        .unwrap()
        .modified()
        .unwrap();

    // A run stopped before its first checkpoint (here: its rows copied in by
    // hand, as a clone of a half-committed sweep has them) starts again.
    let stale = runs.join("pendulum-ts2c-s1");
    std::fs::create_dir_all(&stale).unwrap();
    let config = std::fs::read_to_string(first.join("config.toml")).unwrap();
    let config = config
        .replace("pendulum-ts2c-s0", "pendulum-ts2c-s1")
        .replace("\nseed = 0\n", "\nseed = 1\n");
    std::fs::write(stale.join("config.toml"), config).unwrap();
    std::fs::copy(first.join("metrics.csv"), stale.join("metrics.csv")).unwrap();

    let out = ts2c()
        .arg("experiment")
        .arg(&file)
        .args(["--threads", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("4 runs, 1 finished, 3 to run (1 continue")
            && err.contains("1 math threads each"),
        "{err}"
    );
    assert!(err.contains("starting pendulum-ts2c-s1"), "{err}");
    assert!(
        err.contains("continuing pendulum-sac-s0"),
        "the stopped run continues: {err}"
    );
    assert!(!err.contains("starting pendulum-ts2c-s0"), "{err}");
    assert_eq!(std::fs::read(first.join("report.json")).unwrap(), finished);
    assert_eq!(
        std::fs::metadata(first.join("report.json"))
            .unwrap()
            .modified()
            .unwrap(),
        finished_at,
        "a finished run is never rerun"
    );
    let log = std::fs::read_to_string(second.join("train.log")).unwrap();
    assert!(log.contains("resum"), "{log}");
    // The continued worker takes only the rest of its share: every step once.
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(second.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["env_steps"], 3000, "{report}");
    // And every step's decision is counted once across the resume (the learner
    // counts the transitions it stored; the resumed worker's own counters start at 0).
    let decided: u64 = report["decisions"]
        .as_object()
        .unwrap()
        .iter()
        .filter(|(branch, _)| *branch != "fallback")
        .map(|(_, n)| n.as_u64().unwrap())
        .sum();
    assert_eq!(decided, 3000, "{report}");
    for run in [&second, &stale] {
        let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
        let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let rows: Vec<Vec<f64>> = csv
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        let steps: Vec<f64> = rows.iter().map(|r| r[0]).collect();
        assert!(
            steps.windows(2).all(|w| w[0] < w[1]) && steps.len() >= 3,
            "{}: one row per evaluation, none twice: {steps:?}",
            run.display()
        );
        let decided: Vec<f64> = rows
            .iter()
            .map(|r| {
                header
                    .iter()
                    .zip(r)
                    .filter(|(name, _)| {
                        name.starts_with("decided_") && **name != "decided_fallback"
                    })
                    .map(|(_, v)| v)
                    .sum()
            })
            .collect();
        assert!(
            decided.iter().zip(&steps).all(|(d, s)| d == s),
            "{}: a row's decisions are its stored steps: {decided:?} for {steps:?}",
            run.display()
        );
    }
    for cell in [
        "pendulum-ts2c-s0",
        "pendulum-sac-s0",
        "pendulum-ts2c-s1",
        "pendulum-sac-s1",
    ] {
        assert!(runs.join(cell).join("report.json").exists(), "{cell}");
    }

    // The summary the sweep wrote is the one `report` rebuilds from the runs.
    let summary = tmp.path().join("tiny/summary.csv");
    let written = std::fs::read_to_string(&summary).unwrap();
    assert_eq!(written.lines().filter(|l| l.contains(",end,")).count(), 2);
    std::fs::remove_file(&summary).unwrap();
    let report = ts2c()
        .args(["experiment", "report"])
        .arg(tmp.path().join("tiny"))
        .output()
        .unwrap();
    assert!(report.status.success(), "{report:?}");
    assert_eq!(std::fs::read_to_string(&summary).unwrap(), written);
    assert!(tmp.path().join("tiny/pendulum-test_reward.svg").exists());

    // Nothing left to run; a changed budget is refused, naming the field.
    let again = ts2c().arg("experiment").arg(&file).output().unwrap();
    assert!(again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("4 finished, 0 to run"));
    // An experiment sharing this one's runs takes its SAC cells without running them.
    let sharing = std::fs::read_to_string(&file)
        .unwrap()
        .replace("seeds = [0, 1]", "seeds = [0, 1]\nshare = [\"tiny\"]")
        .replace("name = \"ts2c\"", "name = \"ts2c_more\"")
        .replace(
            "warmup_steps = 300",
            "warmup_steps = 300, total_steps = 3100",
        );
    let sharing_file = tmp.path().join("sharing.toml");
    std::fs::write(&sharing_file, sharing).unwrap();
    let listed = ts2c()
        .arg("experiment")
        .arg(&sharing_file)
        .arg("--list")
        .output()
        .unwrap();
    let list = String::from_utf8_lossy(&listed.stdout);
    assert!(
        list.contains("pendulum-sac-s1  to be shared from")
            && list.contains("pendulum-ts2c_more-s0  not started"),
        "{list}"
    );
    let shared = ts2c()
        .arg("experiment")
        .arg(&sharing_file)
        .args(["--only", "pendulum-sac-*"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&shared.stderr);
    assert!(shared.status.success(), "{err}");
    assert!(
        err.contains("pendulum-sac-s0: shared from") && err.contains("2 finished, 0 to run"),
        "{err}"
    );
    let copied = tmp.path().join("sharing/runs/pendulum-sac-s0");
    assert_eq!(
        std::fs::read(copied.join("report.json")).unwrap(),
        std::fs::read(second.join("report.json")).unwrap()
    );
    assert!(!copied.join("checkpoints").exists());

    let changed = ts2c()
        .arg("experiment")
        .arg(write_file(tmp.path(), 3100))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&changed.stderr);
    assert!(!changed.status.success());
    assert!(err.contains("total_steps (was 3000, now 3100)"), "{err}");
}

#[test]
fn two_sweeps_of_one_file_split_its_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let file = write_file(tmp.path(), 600);
    let sweep = || {
        ts2c()
            .arg("experiment")
            .arg(&file)
            .args(["--jobs", "1", "--threads", "1"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (sweep(), sweep());
    let started = |child: std::process::Child| {
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        assert!(out.status.success(), "{err}");
        let cells: Vec<String> = err
            .lines()
            .filter_map(|l| l.strip_prefix("[ts2c experiment] starting "))
            .filter_map(|rest| rest.split_whitespace().next())
            .map(String::from)
            .collect();
        (cells, err)
    };
    let ((mut from_a, err_a), (from_b, err_b)) = (started(a), started(b));
    let mut all = from_a.clone();
    all.extend(from_b.iter().cloned());
    all.sort();
    from_a.retain(|c| from_b.contains(c));
    assert!(
        from_a.is_empty(),
        "run by both: {from_a:?}\n{err_a}\n{err_b}"
    );
    assert_eq!(
        all,
        [
            "pendulum-sac-s0",
            "pendulum-sac-s1",
            "pendulum-ts2c-s0",
            "pendulum-ts2c-s1"
        ],
        "every run by one of them:\n{err_a}\n{err_b}"
    );
    assert!(
        format!("{err_a}{err_b}").contains("(a sweep beside this one): waiting for it"),
        "{err_a}\n{err_b}"
    );
    for err in [&err_a, &err_b] {
        assert!(err.contains("tiny: all 4 runs finished"), "{err}");
    }
    let runs = tmp.path().join("tiny/runs");
    for cell in &all {
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(runs.join(cell).join("report.json")).unwrap())
                .unwrap();
        assert_eq!(report["env_steps"], 600, "{cell}: {report}");
    }
    let summary = std::fs::read_to_string(tmp.path().join("tiny/summary.csv")).unwrap();
    assert_eq!(summary.lines().filter(|l| l.contains(",end,")).count(), 2);
}

/// A free loopback port for a run's gRPC.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn a_remote_cell_runs_with_its_client_beside_it() {
    // The client is the Python package's `python -m ts2c train`: it needs the
    // venv `.ci/run` makes (TS2C_PYTHON); skipped without it, as the Python tests are.
    let Some(python) = std::env::var_os("TS2C_PYTHON") else {
        assert!(
            std::env::var_os("TS2C_REQUIRE_PYTHON").is_none(),
            "TS2C_REQUIRE_PYTHON is set but TS2C_PYTHON is not"
        );
        eprintln!("skipped: set TS2C_PYTHON to a Python with `pip install ./client/python[test]`");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/configs");
    // The first client steps 100 steps into the run's first episode and crashes;
    // the sweep starts it again, and the session goes on where the server holds it.
    let flaky = tmp.path().join("flaky_client.py");
    let marker = tmp.path().join("crashed-once");
    std::fs::write(
        &flaky,
        r#"import os, sys
marker, rest = sys.argv[1], sys.argv[2:]
if not os.path.exists(marker):
    open(marker, "w").close()
    import gymnasium as gym
    import ts2c
    url, run = rest[rest.index("--url") + 1], rest[rest.index("--run") + 1]
    with ts2c.Session(url, run, "gym") as s:
        ts2c.run(gym.make("Pendulum-v1"), s, 100, seed=0)
    os._exit(3)
os.execv(sys.executable, [sys.executable, "-m", "ts2c", *rest])
"#,
    )
    .unwrap();
    let text = format!(
        r#"
tasks = ["remote"]
seeds = [0]
set = {{ total_steps = 1200, warmup_steps = 300, learning_starts = 200, eval_every = 600, eval_episodes = 1, final_eval_episodes = 1, checkpoint_every = 0, grpc = "127.0.0.1:{port}", sac = {{ hidden = [32], batch_size = 32 }}, ensemble = {{ members = 2, hidden = [32], batch_size = 32 }} }}
client = "{python} {flaky} {marker} train Pendulum-v1 --url {{url}} --run {{run}} --seed {{seed}}"

[[methods]]
name = "ts2c"
config = "{c}/remote-pendulum-ts2c.toml"
"#,
        port = free_port(),
        python = Path::new(&python).display(),
        flaky = flaky.display(),
        marker = marker.display(),
        c = configs.display()
    );
    let file = tmp.path().join("remote.toml");
    std::fs::write(&file, text).unwrap();
    let out = ts2c()
        .arg("experiment")
        .arg(&file)
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("../.."))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let run = tmp.path().join("remote/runs/remote-ts2c-s0");
    let client_log = std::fs::read_to_string(run.join("client.log")).unwrap_or_default();
    assert!(out.status.success(), "{err}\nclient:\n{client_log}");
    assert!(err.contains("one run at a time"), "{err}");
    assert!(marker.exists(), "the first client ran");
    assert!(
        err.contains("failed (exit status: 3); starting it again in 2 s (1 of 3)"),
        "{err}"
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    assert!(report["env_steps"].as_u64().unwrap() >= 1200, "{report}");
    assert!(
        report["teacher"]["reward"].as_f64().unwrap() < 0.0,
        "{report}"
    );
    assert!(
        client_log.contains("\"finished\": true"),
        "the client ran until the final evaluation:\n{client_log}"
    );
    let rows = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert!(
        rows.lines().count() >= 3,
        "two evaluations at least:\n{rows}"
    );
}
