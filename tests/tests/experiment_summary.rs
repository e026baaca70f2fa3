//! An experiment's cells and summary: axes crossed as the file says, configs
//! merged in order, a changed config refused by name, the summary computed by
//! hand on known runs, and every committed experiment's `summary.csv`
//! reproduced from its committed run outputs.

use std::path::{Path, PathBuf};

use ts2c_server::experiment::summary::{METRICS, csv_text};
use ts2c_server::experiment::{CellState, Experiment};
use ts2c_server::roles::task::Score;
use ts2c_server::roles::worker::DecisionCounts;
use ts2c_server::run::report::{self, Row, RunReport};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Two methods (SAC not crossed with the teachers), two teachers, two seeds.
fn write_file(dir: &Path, total_steps: u64) -> PathBuf {
    let configs = root().join("deploy/configs");
    let text = format!(
        r#"
description = "known runs"
tasks = ["pendulum"]
seeds = [0, 1]
set = {{ total_steps = {total_steps}, sac = {{ batch_size = 32 }} }}

[[methods]]
name = "ts2c"
label = "TS2C"
config = "{c}/{{task}}-ts2c.toml"
set = {{ "ensemble.members" = 3 }}

[[methods]]
name = "sac"
config = "{c}/{{task}}-sac.toml"
teachers = false

[[teachers]]
name = "rule"
teacher = "pendulum-rule"

[[teachers]]
name = "mediocre"
teacher = "pendulum-mediocre"
set = {{ warmup_steps = 100 }}
"#,
        c = configs.display()
    );
    let path = dir.join("known.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn cells_cross_the_axes_seed_by_seed_with_overrides_in_order() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = Experiment::load(&write_file(tmp.path(), 900)).unwrap();
    let names: Vec<&str> = exp.cells.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "pendulum-ts2c-rule-s0",
            "pendulum-ts2c-mediocre-s0",
            "pendulum-sac-s0",
            "pendulum-ts2c-rule-s1",
            "pendulum-ts2c-mediocre-s1",
            "pendulum-sac-s1",
        ]
    );
    let c = &exp.cells[1];
    assert_eq!(c.config.teacher, "pendulum-mediocre");
    assert_eq!(c.config.warmup_steps, 100, "the teacher's set");
    assert_eq!(c.config.ensemble.members, 3, "the method's set");
    assert_eq!(c.config.sac.batch_size, 32, "the experiment's set");
    assert_eq!(c.config.total_steps, 900);
    assert_eq!(c.config.grpc, "", "no listening socket");
    assert_eq!(
        c.config.run_dir(),
        tmp.path().join("known/runs/pendulum-ts2c-mediocre-s0")
    );
    assert_eq!(exp.cells[3].config.seed, 1);
    assert_eq!(exp.cells[2].config.rule, ts2c_core::RuleConfig::None);
    let only = exp.select(Some("*-s1")).unwrap();
    assert_eq!(only.len(), 3);
    assert!(exp.select(Some("[")).is_err());
}

#[test]
fn a_cell_whose_config_changed_is_refused_naming_the_fields() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = Experiment::load(&write_file(tmp.path(), 900)).unwrap();
    let cell = &exp.cells[0];
    assert_eq!(cell.state().unwrap(), CellState::New);
    cell.write_config().unwrap();
    assert_eq!(cell.state().unwrap(), CellState::Unfinished);
    let changed = Experiment::load(&write_file(tmp.path(), 1200)).unwrap();
    let err = changed.cells[0].state().unwrap_err().to_string();
    assert!(
        err.contains("total_steps (was 900, now 1200)") && err.contains("pendulum-ts2c-rule-s0"),
        "{err}"
    );
    report::write_report_json(&cell.dir(), &RunReport::default()).unwrap();
    assert!(matches!(cell.state().unwrap(), CellState::Finished(_)));
}

fn row(step: u64, reward: f64, cost_after: f64, student: u64, value_gap: u64) -> Row {
    Row {
        step,
        test: Score {
            reward,
            success: 0.0,
            cost: 0.0,
        },
        cost_warmup: 2.0,
        cost_after_warmup: cost_after,
        decisions: DecisionCounts {
            warmup: 100,
            student,
            value_gap,
            ..DecisionCounts::default()
        },
        ..Row::default()
    }
}

#[test]
fn the_summary_of_known_runs_matches_a_hand_computation() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = Experiment::load(&write_file(tmp.path(), 900)).unwrap();
    // Seeds 0 and 1 of pendulum-ts2c-rule finished with known rows and reports.
    for (cell, (r1, r2, end, gap)) in exp
        .cells
        .iter()
        .filter(|c| c.group == "pendulum-ts2c-rule")
        .zip([(-900.0, -500.0, -400.0, 10), (-700.0, -300.0, -200.0, 30)])
    {
        cell.write_config().unwrap();
        let path = cell.dir().join("metrics.csv");
        let mut csv = report::open_csv(&path, &[]).unwrap();
        // Eval 2 is after 300 post-warmup steps; `gap` of them taken over.
        for r in [row(200, r1, 1.0, 100, 0), row(400, r2, 3.0, 300 - gap, gap)] {
            report::append_row(&mut csv, &path, &r).unwrap();
        }
        let rep = RunReport {
            env_steps: 400,
            wall_s: 10.0,
            train_cost_warmup: 2.0,
            train_cost_after_warmup: 3.0,
            decisions: row(400, 0.0, 0.0, 300 - gap, gap).decisions,
            student: Score {
                reward: end,
                ..Score::default()
            },
            teacher: Score {
                reward: -150.0,
                ..Score::default()
            },
            ..RunReport::default()
        };
        report::write_report_json(&cell.dir(), &rep).unwrap();
    }
    let rows = exp.summary().unwrap();
    assert_eq!(
        rows.len(),
        3,
        "two evaluations and the end of the one finished group"
    );
    let m = |name: &str| METRICS.iter().position(|x| *x == name).unwrap();
    let eval2 = &rows[1];
    assert_eq!((eval2.eval, eval2.step, eval2.seeds), (Some(2), 400.0, 2));
    assert_eq!(eval2.stats[m("test_reward")].mean, -400.0);
    assert_eq!(
        eval2.stats[m("test_reward")].std,
        100.0,
        "population std of -500, -300"
    );
    assert_eq!(eval2.stats[m("train_cost")].mean, 5.0);
    // Takeover rates 10/300 and 30/300: mean 20/300, std 10/300.
    let t = eval2.stats[m("takeover_rate_after_warmup")];
    assert!((t.mean - 20.0 / 300.0).abs() < 1e-12 && (t.std - 10.0 / 300.0).abs() < 1e-12);
    assert_eq!(eval2.stats[m("rate_value_gap")], t);
    let end = &rows[2];
    assert_eq!(end.eval, None);
    assert_eq!(end.stats[m("test_reward")].mean, -300.0);
    assert_eq!(end.stats[m("teacher_test_reward")].mean, -150.0);
    let csv = csv_text(&rows);
    assert!(
        csv.lines().nth(3).unwrap().starts_with(
            "pendulum-ts2c-rule,pendulum,ts2c,rule,,2,end,400.0,-300.000000,100.000000"
        ),
        "{csv}"
    );
    let files = exp.write_summary().unwrap();
    for f in [
        "summary.csv",
        "summary.md",
        "pendulum-test_reward.png",
        "pendulum-test_reward.svg",
    ] {
        assert!(
            files.iter().any(|p| p.ends_with(f)),
            "{f} not written: {files:?}"
        );
    }
    let md = std::fs::read_to_string(exp.dir.join("summary.md")).unwrap();
    assert!(
        md.contains("| pendulum | TS2C | rule |  | 2/2 | -300.0 +- 100.0 |"),
        "{md}"
    );
}

#[test]
fn the_summary_of_an_experiment_with_no_finished_run_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = Experiment::load(&write_file(tmp.path(), 900)).unwrap();
    exp.write_summary().unwrap();
    let md = std::fs::read_to_string(exp.dir.join("summary.md")).unwrap();
    let cells = exp.cells.len();
    assert!(
        md.contains(&format!(
            "Finished: 0 of {cells} runs, 0.0 h of wall time in all (0 s per run)"
        )),
        "{md}"
    );
}

/// Another experiment beside `known.toml` that shares its runs: SAC as there,
/// and TS2C with the rule teacher but another ensemble size (not the same config).
fn write_sharing_file(dir: &Path, share: &str) -> PathBuf {
    let configs = root().join("deploy/configs");
    let text = format!(
        r#"
tasks = ["pendulum"]
seeds = [0, 1]
set = {{ total_steps = 900, sac = {{ batch_size = 32 }} }}
share = ["{share}"]

[[methods]]
name = "sac"
config = "{c}/{{task}}-sac.toml"
teachers = false

[[methods]]
name = "ts2c"
config = "{c}/{{task}}-ts2c.toml"
set = {{ "ensemble.members" = 5 }}

[[teachers]]
name = "rule"
teacher = "pendulum-rule"
"#,
        c = configs.display()
    );
    let path = dir.join("sharing.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_cell_of_the_same_config_takes_a_shared_experiments_finished_run() {
    let tmp = tempfile::tempdir().unwrap();
    let known = Experiment::load(&write_file(tmp.path(), 900)).unwrap();
    let cell =
        |exp: &Experiment, name: &str| exp.cells.iter().find(|c| c.name == name).unwrap().clone();
    // In `known`: SAC seed 0 and TS2C (rule, seed 0) finished, SAC seed 1 stopped.
    let finished = RunReport {
        env_steps: 900,
        wall_s: 42.0,
        student: Score {
            reward: -123.5,
            ..Score::default()
        },
        ..RunReport::default()
    };
    for name in ["pendulum-sac-s0", "pendulum-ts2c-rule-s0"] {
        let c = cell(&known, name);
        c.write_config().unwrap();
        let path = c.dir().join("metrics.csv");
        let mut csv = report::open_csv(&path, &[]).unwrap();
        report::append_row(&mut csv, &path, &row(900, -123.5, 0.0, 800, 0)).unwrap();
        report::write_report_json(&c.dir(), &finished).unwrap();
        std::fs::create_dir_all(c.dir().join("checkpoints")).unwrap();
        std::fs::write(c.dir().join("checkpoints/learner.safetensors"), b"x").unwrap();
        std::fs::write(c.dir().join("train.log"), b"log").unwrap();
    }
    // SAC seed 1's report is damaged (a half-written copy): not shared, and no error.
    let sac1 = cell(&known, "pendulum-sac-s1");
    sac1.write_config().unwrap();
    std::fs::write(sac1.dir().join("report.json"), b"{\"env_steps\": 9").unwrap();

    let sharing = Experiment::load(&write_sharing_file(tmp.path(), "known")).unwrap();
    let sac0 = cell(&sharing, "pendulum-sac-s0");
    let from = known.runs_dir().join("pendulum-sac-s0");
    assert_eq!(sharing.shared_run(&sac0).unwrap(), Some(from.clone()));
    assert_eq!(
        sharing
            .shared_run(&cell(&sharing, "pendulum-sac-s1"))
            .unwrap(),
        None,
        "a run without a readable report is not shared"
    );
    assert_eq!(
        sharing
            .shared_run(&cell(&sharing, "pendulum-ts2c-rule-s0"))
            .unwrap(),
        None,
        "the same name with another config is not the same run"
    );

    // A stopped run of the cell gives way to the finished twin.
    sac0.write_config().unwrap();
    std::fs::write(sac0.dir().join("stale.txt"), b"old").unwrap();
    let taken = sac0.take_shared(&from).unwrap();
    assert_eq!(taken.student.reward, -123.5);
    assert!(matches!(sac0.state().unwrap(), CellState::Finished(r) if r.wall_s == 42.0));
    assert_eq!(
        std::fs::read(sac0.dir().join("metrics.csv")).unwrap(),
        std::fs::read(from.join("metrics.csv")).unwrap()
    );
    for left in ["checkpoints", "train.log", "stale.txt"] {
        assert!(!sac0.dir().join(left).exists(), "{left} copied or kept");
    }
    assert_eq!(sac0.shared_from(), Some(from.display().to_string()));
    sharing.write_summary().unwrap();
    let md = std::fs::read_to_string(sharing.dir.join("summary.md")).unwrap();
    assert!(
        md.contains("Shared with other experiments") && md.contains("`pendulum-sac-s0`"),
        "{md}"
    );

    for bad in ["missing", "sharing"] {
        let err = Experiment::load(&write_sharing_file(tmp.path(), bad))
            .unwrap_err()
            .to_string();
        assert!(err.contains(&format!("share = {bad:?}")), "{err}");
    }
}

#[test]
fn every_committed_summary_is_reproduced_from_its_committed_runs() {
    // Experiment files name configs and teachers from the repository's root, as
    // `ts2c experiment` is run there (the other tests here use absolute paths).
    std::env::set_current_dir(root()).unwrap();
    let mut checked = 0;
    for entry in std::fs::read_dir("experiments").unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let exp = Experiment::load(&path).unwrap();
        let committed = exp.dir.join("summary.csv");
        let Ok(text) = std::fs::read_to_string(&committed) else {
            continue;
        };
        assert_eq!(
            csv_text(&exp.summary().unwrap()),
            text,
            "{} is not what `ts2c experiment report {}` makes of the committed runs",
            committed.display(),
            exp.dir.display()
        );
        checked += 1;
    }
    eprintln!("{checked} committed summaries reproduced");
}

#[test]
fn every_experiment_file_of_both_profiles_loads_with_three_seeds() {
    let root = root();
    for sub in ["experiments", "experiments/paper"] {
        // Paths in the files are the repository root's; resolve them here without
        // chdir, in copies side by side (the experiments a file shares are beside it).
        let tmp = tempfile::tempdir().unwrap();
        let mut copies = Vec::new();
        for entry in std::fs::read_dir(root.join(sub)).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "toml") {
                continue;
            }
            let text = std::fs::read_to_string(&path).unwrap();
            let abs = text
                .replace("\"deploy/", &format!("\"{}/deploy/", root.display()))
                .replace("\"teachers/", &format!("\"{}/teachers/", root.display()));
            let copy = tmp.path().join(path.file_name().unwrap());
            std::fs::write(&copy, abs).unwrap();
            copies.push((path, copy));
        }
        for (path, copy) in copies {
            let exp = Experiment::load(&copy).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert!(exp.file.seeds.len() >= 3, "{}", path.display());
            assert!(
                !exp.file.budget.is_empty(),
                "{} states its budget",
                path.display()
            );
        }
    }
}
