//! Every example config in deploy/configs/ parses into a valid run config whose
//! task and method match its file name (`<task>-<method>.toml`), so the
//! documented commands keep working and each file runs what it is named after.

use ts2c_core::RuleConfig;
use ts2c_server::run::{Task, TrainConfig};

#[test]
fn deploy_configs_parse_validate_and_match_their_names() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs");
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
        assert_eq!(cfg.name, stem, "{stem}: run name");
        assert_eq!(
            cfg.task,
            match task {
                "driving" => Task::Driving,
                "pendulum" => Task::Pendulum,
                other => panic!("unknown task {other}"),
            }
        );
        let kind = match cfg.rule {
            RuleConfig::Ts2c { .. } => "ts2c",
            RuleConfig::Action { .. } => "action",
            RuleConfig::Importance { .. } => "importance",
            RuleConfig::None => "none",
            RuleConfig::Always => "always",
        };
        let penalised = cfg.sac.intervention_penalty > 0.0;
        let guarded = (kind, cfg.warmup_steps > 0, penalised);
        let want = match method {
            "ts2c" => ("ts2c", true, true),
            "ts2c-action" => ("action", true, true),
            "importance" => ("importance", true, true),
            "sac" => ("none", false, false),
            other => panic!("unknown method {other}"),
        };
        assert_eq!(guarded, want, "{stem}: (rule, warmup, penalty)");
        seen.push(stem);
    }
    seen.sort();
    let want: Vec<String> = ["driving", "pendulum"]
        .iter()
        .flat_map(|t| ["importance", "sac", "ts2c", "ts2c-action"].map(|m| format!("{t}-{m}")))
        .collect();
    assert_eq!(seen, want);
}
