//! The command-line contracts: `ts2c eval ... --json`, `ts2c render`, `ts2c bench ... --json`.

use std::process::Command;

use serde_json::Value;

fn ts2c(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ts2c"))
        .args(args)
        .output()
        .expect("run ts2c")
}

fn json_lines(out: &std::process::Output) -> Vec<Value> {
    assert!(
        out.status.success(),
        "ts2c failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON: {l}: {e}")))
        .collect()
}

const EVAL_FIELDS: [&str; 8] = [
    "episodes",
    "mean_reward",
    "std_reward",
    "success_rate",
    "mean_cost",
    "crash_rate",
    "out_of_road_rate",
    "mean_length",
];

#[test]
fn eval_teacher_prints_one_summary() {
    let out = ts2c(&[
        "eval",
        "--env",
        "driving",
        "--teacher",
        "rule-low",
        "--seeds",
        "100..103",
        "--json",
    ]);
    let lines = json_lines(&out);
    assert_eq!(lines.len(), 1, "one JSON object");
    for f in EVAL_FIELDS {
        assert!(lines[0][f].is_number(), "field {f} in {}", lines[0]);
    }
    assert_eq!(lines[0]["episodes"], 3);
}

#[test]
fn eval_policy_checkpoint_and_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let driving = dir.path().join("driving.safetensors");
    let sac: ts2c_core::Sac<f32> = ts2c_core::Sac::new(
        259,
        2,
        ts2c_core::SacConfig {
            hidden: vec![32],
            ..Default::default()
        },
        0,
    )
    .unwrap();
    sac.save_policy(&driving).unwrap();
    let lines = json_lines(&ts2c(&[
        "eval",
        "--policy",
        driving.to_str().unwrap(),
        "--seeds",
        "100..102",
        "--json",
    ]));
    assert_eq!(lines[0]["episodes"], 2);

    let pendulum = dir.path().join("pendulum.safetensors");
    let small: ts2c_core::Sac<f32> = ts2c_core::Sac::new(
        3,
        1,
        ts2c_core::SacConfig {
            hidden: vec![8],
            ..Default::default()
        },
        0,
    )
    .unwrap();
    small.save_policy(&pendulum).unwrap();
    let lines = json_lines(&ts2c(&[
        "eval",
        "--env",
        "pendulum",
        "--policy",
        pendulum.to_str().unwrap(),
        "--seeds",
        "0..3",
        "--json",
    ]));
    // One summary shape for every task, from the evaluator a run's report uses too.
    assert_eq!(lines[0]["episodes"], 3);
    assert!(lines[0]["mean_reward"].as_f64().is_some_and(|r| r < 0.0));

    let wrong = ts2c(&[
        "eval",
        "--env",
        "driving",
        "--policy",
        pendulum.to_str().unwrap(),
    ]);
    assert!(!wrong.status.success());
    assert!(
        String::from_utf8_lossy(&wrong.stderr).contains("obs 3"),
        "says what is wrong"
    );
    let missing = ts2c(&["eval", "--policy", "/nonexistent/policy.safetensors"]);
    assert!(String::from_utf8_lossy(&missing.stderr).contains("/nonexistent/policy.safetensors"));
    let bad_teacher = ts2c(&["eval", "--teacher", "rule-nope"]);
    assert!(String::from_utf8_lossy(&bad_teacher.stderr).contains("unknown teacher"));
    let bad_seeds = ts2c(&["eval", "--teacher", "rule-low", "--seeds", "5..2"]);
    assert!(!bad_seeds.status.success());
}

#[test]
fn teacher_inspect_reports_the_spread_that_egpos_switch_sees() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let inspect = |policy: &str, env: &str, seeds: &str| {
        let path = format!("{root}/teachers/{policy}.safetensors");
        let out = ts2c(&[
            "teacher",
            "inspect",
            "--policy",
            &path,
            "--env",
            env,
            "--seeds",
            seeds,
            "--horizon",
            "100",
            "--json",
        ]);
        json_lines(&out).remove(0)
    };
    // The Pendulum teacher's Gaussian is narrow: EGPO leaves the student room.
    let pendulum = inspect("pendulum-low", "pendulum", "10000..10002");
    assert_eq!(
        (pendulum["episodes"].as_u64(), pendulum["states"].as_u64()),
        (Some(2), Some(400))
    );
    assert_eq!(pendulum["own_mean_taken_over"], 0.0);
    let margin = pendulum["margin_quantiles"][1].as_f64().unwrap();
    assert!(margin > 0.5, "{pendulum}");
    // The PPO teacher saved at 2.2M steps sits at the log-std clamp (e^2 before the
    // squash) on every state: even its own mean action is below EGPO's 0.05.
    let high = inspect("driving-high", "driving", "100..101");
    let std = high["std_quantiles"][0][1].as_f64().unwrap();
    assert!((std - 2f64.exp()).abs() < 1e-3, "{high}");
    assert_eq!(high["own_mean_taken_over"], 1.0, "{high}");
    assert!(high["margin_quantiles"].is_null());
    // A free level outside [0, 1) is refused by name.
    let out = ts2c(&["teacher", "inspect", "--policy", "x", "--free-level", "1.5"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--free-level 1.5"));
}

#[test]
fn render_writes_png_and_gif() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("scene.png");
    let out = ts2c(&[
        "render",
        "--env",
        "driving",
        "--seed",
        "100",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    let gif = dir.path().join("episode.gif");
    let out = ts2c(&[
        "render",
        "--seed",
        "101",
        "--teacher",
        "rule-high",
        "--every",
        "10",
        "--out",
        gif.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(&std::fs::read(&gif).unwrap()[..3], b"GIF");
    assert!(!ts2c(&["render", "--out", "x.bmp"]).status.success());
}

#[test]
fn render_marks_the_teachers_steps_of_a_shared_control_episode() {
    let dir = tempfile::tempdir().unwrap();
    let teachers = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../teachers");
    let (student, teacher) = (
        teachers.join("driving-low.safetensors"),
        teachers.join("driving-medium.safetensors"),
    );
    let gif = dir.path().join("shared.gif");
    let args = |rule: &str| {
        vec![
            "render".to_string(),
            "--policy".into(),
            student.display().to_string(),
            "--teacher".into(),
            teacher.display().to_string(),
            "--rule".into(),
            rule.into(),
            "--seed".into(),
            "100".into(),
            "--every".into(),
            "10".into(),
            "--out".into(),
            gif.display().to_string(),
        ]
    };
    let run = |rule: &str| {
        let a = args(rule);
        ts2c(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let out = run("action");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert_eq!(&std::fs::read(&gif).unwrap()[..3], b"GIF");
    // The low teacher's actions are unlikely under the medium teacher's std 0.2 somewhere.
    let drove: u64 = err
        .split("drove ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count of teacher steps: {err}"));
    assert!(drove > 0 && err.contains("rule kind = \"action\""), "{err}");
    let refused = run("ts2c");
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(err.contains("give --run DIR"), "{err}");
}

#[test]
fn bench_prints_the_contract_fields() {
    let learn = json_lines(&ts2c(&[
        "bench",
        "learn",
        "--json",
        "--threads",
        "1",
        "--seconds",
        "0.01",
    ]));
    let names: Vec<&str> = learn.iter().map(|l| l["bench"].as_str().unwrap()).collect();
    for want in [
        "sac_update_obs259",
        "sac_update_pendulum",
        "sac_update_hopper",
        "sac_update_walker2d",
        "ensemble10_update_obs259",
        "ensemble10_eval16_p50_us",
    ] {
        assert!(names.contains(&want), "{want} missing from {names:?}");
    }
    for l in &learn {
        assert!(
            l["value"].as_f64().unwrap() > 0.0 && l["unit"].is_string() && l["threads"] == 1,
            "{l}"
        );
    }
    let sim = json_lines(&ts2c(&["bench", "sim", "--json", "--seconds", "0.01"]));
    assert_eq!(sim[0]["bench"], "driving_steps_per_s");
    assert_eq!(sim[1]["bench"], "driving_reset_ms");
}

#[test]
fn a_reader_that_closed_stdout_ends_no_command_in_a_panic() {
    // `ts2c bench sim --json | head -0`: the pipe's reader is gone before the first line.
    for args in [
        &["bench", "sim", "--json", "--seconds", "0.01"][..],
        &["config"][..],
    ] {
        let (reader, writer) = std::io::pipe().expect("a pipe");
        drop(reader);
        let out = Command::new(env!("CARGO_BIN_EXE_ts2c"))
            .args(args)
            .stdout(writer)
            .output()
            .expect("run ts2c");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success() && !stderr.contains("panicked"),
            "ts2c {args:?}: {:?}\n{stderr}",
            out.status
        );
    }
}

#[test]
fn bench_load_prints_its_contract_fields() {
    let load = json_lines(&ts2c(&[
        "bench",
        "load",
        "--json",
        "--clients",
        "2",
        "--seconds",
        "0.2",
    ]));
    let names: Vec<&str> = load.iter().map(|l| l["bench"].as_str().unwrap()).collect();
    for want in [
        "load_c2_decisions_per_s",
        "load_c2_p50_us",
        "load_c2_p99_us",
        "load_c2_refused",
        "load_c2_failed",
        "load_c2_rss_before_mib",
        "load_c2_rss_after_mib",
        "train_steps_per_s_alone",
        "train_steps_per_s_c2",
        "train_under_c2_ratio",
    ] {
        assert!(names.contains(&want), "{want} missing from {names:?}");
    }
    let value = |name: &str| {
        load[names.iter().position(|n| *n == name).unwrap()]["value"]
            .as_f64()
            .unwrap()
    };
    assert!(value("load_c2_decisions_per_s") > 0.0 && value("load_c2_failed") == 0.0);
    assert!(value("train_steps_per_s_alone") > 0.0);
}

/// `key = value` for every leaf of `table`, keys dotted.
fn flatten(prefix: &str, table: &toml::Table, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in table {
        let key = format!("{prefix}{k}");
        match v {
            toml::Value::Table(t) => flatten(&format!("{key}."), t, out),
            v => out.push((key, v.clone())),
        }
    }
}

#[test]
fn readme_configuration_reference_matches_the_defaults() {
    let out = ts2c(&["config"]);
    assert!(out.status.success(), "{out:?}");
    let defaults: toml::Table = String::from_utf8_lossy(&out.stdout).parse().unwrap();
    let mut fields = Vec::new();
    flatten("", &defaults, &mut fields);
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../README.md")).unwrap();
    let section = readme
        .split("## Configuration reference")
        .nth(1)
        .expect("README has a configuration reference");
    let rows: Vec<(String, String)> = section
        .lines()
        .filter_map(|l| {
            let cells: Vec<&str> = l.split(" | ").collect();
            let key = cells.first()?.strip_prefix("| `")?.strip_suffix('`')?;
            Some((key.to_string(), cells.get(1)?.trim_matches('`').to_string()))
        })
        .collect();
    for (key, value) in &fields {
        let Some((_, cell)) = rows.iter().find(|(k, _)| k == key) else {
            panic!("README's configuration reference has no row for `{key}`");
        };
        let documented: toml::Table = format!("v = {cell}")
            .parse()
            .unwrap_or_else(|e| panic!("README's default of `{key}` is not TOML: {cell} ({e})"));
        assert_eq!(&documented["v"], value, "README's default of `{key}`");
    }
    for (key, cell) in &rows {
        let known = fields.iter().any(|(k, _)| k == key);
        assert!(
            known || cell == "unset",
            "README documents `{key}`, which the config does not have"
        );
    }
}

#[test]
fn teacher_train_keeps_scored_checkpoints_resumes_and_refuses_another_config() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ppo");
    let out_s = out.display().to_string();
    let train = |steps: &str, seed: &str| {
        ts2c(&[
            "teacher",
            "train",
            "--env",
            "pendulum",
            "--steps",
            steps,
            "--save-every",
            "256",
            "--num-envs",
            "2",
            "--seed",
            seed,
            "--out",
            &out_s,
        ])
    };
    let first = train("512", "0");
    assert!(first.status.success(), "{first:?}");
    let rows = |dir: &std::path::Path| {
        std::fs::read_to_string(dir.join("scores.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').next().unwrap().to_string())
            .collect::<Vec<_>>()
    };
    // Rollouts of 2 envs x 256 steps: a checkpoint after each.
    assert_eq!(rows(&out), ["512"]);
    assert!(out.join("policy-000000512.safetensors").exists());
    let policy =
        ts2c_core::SquashedGaussian::<f32>::load(&out.join("policy-000000512.safetensors"));
    assert_eq!(policy.unwrap().obs_dim(), 3, "a plain policy checkpoint");
    let resumed = train("1024", "0");
    assert!(
        String::from_utf8_lossy(&resumed.stderr).contains("resuming at step 512"),
        "{resumed:?}"
    );
    assert_eq!(rows(&out), ["512", "1024"]);
    let other = train("2048", "7");
    assert!(!other.status.success());
    assert!(
        String::from_utf8_lossy(&other.stderr).contains("another config"),
        "{other:?}"
    );

    let bc = dir.path().join("bc");
    let cloned = ts2c(&[
        "teacher",
        "train",
        "--env",
        "pendulum",
        "--algo",
        "bc",
        "--demonstrator",
        "pendulum-mediocre",
        "--steps",
        "400",
        "--num-envs",
        "2",
        "--out",
        &bc.display().to_string(),
    ]);
    assert!(cloned.status.success(), "{cloned:?}");
    assert_eq!(rows(&bc), ["400"]);
}

#[test]
fn a_role_process_refuses_a_method_without_roles() {
    let out = ts2c(&[
        "learner",
        "--set",
        "method=\"ppo\"",
        "--listen",
        "tcp/127.0.0.1:0",
    ]);
    assert!(!out.status.success(), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("has no roles") && err.contains("ts2c train"),
        "{err}"
    );
}
