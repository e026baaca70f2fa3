//! Every example config in deploy/configs/ parses into a valid run config whose
//! task and method match its file name (`<task>-<method>.toml`, and
//! `remote-<env>-<method>.toml` for a remote task, after its gymnasium env), so the
//! documented commands keep working and each file runs what it is named after.

use ts2c_core::RuleConfig;
use ts2c_server::run::{Task, TrainConfig};

#[test]
fn deploy_configs_parse_validate_and_match_their_names() {
    // The documented commands run from the repository root, where the learned
    // teachers the configs name (`teachers/*.safetensors`) are.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    std::env::set_current_dir(&root).expect("repository root");
    let dir = root.join("deploy/configs");
    let mut seen = Vec::new();
    for entry in std::fs::read_dir(&dir).expect("deploy/configs") {
        let path = entry.expect("entry").path();
        if path.extension().and_then(|e| e.to_str()) != Some("toml") {
            continue;
        }
        let stem = path
            .file_stem()
            .and_then(|s| s.to_str())
            .expect("name")
            .to_string();
        let text = std::fs::read_to_string(&path).expect("read");
        let cfg: TrainConfig =
            toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        cfg.validate()
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let (task, method) = stem.split_once('-').expect("<task>-<method>.toml");
        let (task, method) = match task {
            "remote" => {
                let (env, method) = method.split_once('-').expect("remote-<env>-<method>.toml");
                assert!(
                    ["pendulum", "hopper"].contains(&env),
                    "{stem}: a remote env of the experiments"
                );
                (task, method)
            }
            _ => (task, method),
        };
        if method == "importance" {
            assert!(
                cfg.teacher.ends_with(".safetensors"),
                "{stem}: Importance Advising samples a learned teacher's policy"
            );
        }
        assert_eq!(cfg.name, stem, "{stem}: run name");
        assert_eq!(
            cfg.task,
            match task {
                "driving" => Task::Driving,
                "pendulum" => Task::Pendulum,
                // gymnasium's envs, stepped by a remote client.
                "remote" => Task::Remote,
                other => panic!("unknown task {other}"),
            }
        );
        let kind = match cfg.rule {
            RuleConfig::Ts2c { .. } => "ts2c",
            RuleConfig::Action { .. } => "action",
            RuleConfig::Egpo { .. } => "egpo",
            RuleConfig::Importance { .. } => "importance",
            RuleConfig::None => "none",
            RuleConfig::Always => "always",
        };
        let unguarded = ["ppo", "bc", "teacher"].contains(&method);
        assert_eq!(
            cfg.method.name(),
            if unguarded { method } else { "guarded" },
            "{stem}: method"
        );
        if unguarded {
            assert!(
                cfg.teacher.ends_with(".safetensors"),
                "{stem}: the baselines run beside the learned teacher"
            );
            seen.push(stem);
            continue;
        }
        let penalised = cfg.sac.intervention_penalty > 0.0;
        let guarded = (
            kind,
            cfg.warmup_steps > 0,
            penalised,
            cfg.sac.egpo.is_some(),
        );
        let want = match method {
            "ts2c" => ("ts2c", true, true, false),
            "ts2c-action" => ("action", true, true, false),
            "importance" => ("importance", true, false, false),
            "egpo" => ("egpo", false, false, true),
            "sac" => ("none", false, false, false),
            other => panic!("unknown method {other}"),
        };
        assert_eq!(
            guarded, want,
            "{stem}: (rule, warmup, penalty, egpo student)"
        );
        seen.push(stem);
    }
    seen.sort();
    let mut want: Vec<String> = ["driving", "pendulum"]
        .iter()
        .flat_map(|t| {
            [
                "bc",
                "egpo",
                "importance",
                "ppo",
                "sac",
                "teacher",
                "ts2c",
                "ts2c-action",
            ]
            .map(|m| format!("{t}-{m}"))
        })
        .chain(
            [
                "remote-pendulum-sac",
                "remote-pendulum-ts2c",
                "remote-hopper-egpo",
                "remote-hopper-importance",
                "remote-hopper-sac",
                "remote-hopper-ts2c",
            ]
            .map(String::from),
        )
        .collect();
    want.sort();
    assert_eq!(seen, want);
}

/// The paper-scale profile: each file parses, validates, and carries the
/// appendix's values (warmup 50k, horizon 2000, lr 1e-4, its thresholds).
#[test]
fn the_paper_profile_carries_the_appendix_values() {
    // Its files name teachers from the repository root, as the other test here
    // (the working directory is the process's: both set the same one).
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    std::env::set_current_dir(&root).expect("repository root");
    let dir = root.join("deploy/configs/paper");
    let mut seen = Vec::new();
    for entry in std::fs::read_dir(&dir).expect("deploy/configs/paper") {
        let path = entry.expect("entry").path();
        let text = std::fs::read_to_string(&path).expect("read");
        let cfg: TrainConfig =
            toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        cfg.validate()
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!(
            (cfg.horizon, cfg.total_steps),
            (2000, 200_000),
            "{}",
            path.display()
        );
        assert_eq!(
            (
                cfg.sac.actor_lr,
                cfg.sac.critic_lr,
                cfg.sac.hidden.as_slice()
            ),
            (1e-4, 1e-4, &[256, 256][..])
        );
        match cfg.rule {
            RuleConfig::Ts2c { eps1, eps2, .. } => {
                assert_eq!((eps1, eps2, cfg.warmup_steps), (1.2, 2.5, 50_000));
                assert_eq!(cfg.calibration.takeover_rate, 0.0, "the paper's thresholds");
                assert_eq!(cfg.ensemble.adam.lr, 1e-4);
            }
            RuleConfig::Importance { eps, samples } => {
                assert_eq!((eps, samples, cfg.warmup_steps), (2.8, 10, 50_000));
            }
            RuleConfig::None => {
                assert_eq!((cfg.warmup_steps, cfg.learning_starts), (0, Some(10_000)));
            }
            RuleConfig::Egpo { free_level } => {
                assert_eq!(
                    (free_level, cfg.warmup_steps, cfg.learning_starts),
                    (0.95, 0, Some(10_000))
                );
                let e = cfg.sac.egpo.as_ref().expect("EGPO's student");
                assert_eq!(
                    (e.cql_beta, e.kp, e.ki, e.kd, e.cost_limit),
                    (3.0, 5.0, 0.01, 0.1, 20.0)
                );
            }
            ref other => panic!("{}: unexpected rule {other:?}", path.display()),
        }
        seen.push(path.file_name().unwrap().to_string_lossy().into_owned());
    }
    seen.sort();
    assert_eq!(
        seen,
        [
            "driving-egpo.toml",
            "driving-importance.toml",
            "driving-sac.toml",
            "driving-ts2c.toml"
        ]
    );
}
