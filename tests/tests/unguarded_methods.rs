//! The methods without a guard (`ppo`, `bc`, `teacher`) through `ts2c train`'s
//! entry point on Pendulum: each writes a run directory like a guarded run's,
//! with its rows, policy and report, and PPO resumes where it stopped.

use ts2c_core::bc::BcConfig;
use ts2c_core::ppo::PpoConfig;
use ts2c_core::{Checkpoint, SquashedGaussian};
use ts2c_server::run::{Method, Task, TrainConfig, train};

fn config(runs: &std::path::Path, method: Method) -> TrainConfig {
    TrainConfig {
        name: format!("pendulum-{}", method.name()),
        runs_dir: runs.to_path_buf(),
        task: Task::Pendulum,
        teacher: "pendulum-mediocre".into(),
        method,
        total_steps: 1200,
        num_envs: 2,
        eval_every: 400,
        eval_episodes: 1,
        final_eval_episodes: 2,
        ppo: PpoConfig {
            hidden: vec![16],
            n_steps: 100,
            n_epochs: 2,
            batch_size: 50,
            ..PpoConfig::default()
        },
        bc: BcConfig {
            hidden: vec![16],
            batch_size: 256,
            epochs: 3,
            ..BcConfig::default()
        },
        grpc: String::new(),
        ..TrainConfig::default()
    }
}

fn rows(dir: &std::path::Path) -> Vec<String> {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(str::to_string)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ppo_bc_and_the_teacher_alone_write_complete_run_directories() {
    let runs = tempfile::tempdir().unwrap();
    for method in [Method::Ppo, Method::Bc, Method::Teacher] {
        let cfg = config(runs.path(), method);
        let report = train(&cfg, false, std::future::pending(), |_| {})
            .await
            .unwrap_or_else(|e| panic!("{}: {e}", method.name()));
        let dir = cfg.run_dir();
        assert_eq!(report.env_steps, 1200, "{}", method.name());
        assert_eq!(
            report.episodes, 6,
            "two envs, 600 steps each, 200-step episodes"
        );
        assert_eq!(
            rows(&dir).len(),
            3,
            "{}: a row per evaluation",
            method.name()
        );
        let back: TrainConfig =
            toml::from_str(&std::fs::read_to_string(dir.join("config.toml")).unwrap()).unwrap();
        assert_eq!(back, cfg);
        let report_md = std::fs::read_to_string(dir.join("report.md")).unwrap();
        assert!(
            report_md.contains(&format!("method {}", method.name())),
            "{report_md}"
        );
        assert!(report.teacher.reward < 0.0 && report.student.reward.is_finite());
        match method {
            Method::Teacher => {
                assert_eq!(
                    report.student, report.teacher,
                    "the teacher alone is scored"
                );
                assert!(!dir.join("checkpoints/policy.safetensors").exists());
            }
            _ => {
                let ck = Checkpoint::load(&dir.join("checkpoints/policy.safetensors")).unwrap();
                let p: SquashedGaussian<f32> = SquashedGaussian::from_checkpoint(&ck).unwrap();
                assert_eq!((p.obs_dim(), p.act_dim()), (3, 1));
            }
        }
        if method == Method::Bc {
            // 3 epochs over the first 400, 800 and 1200 demonstrations in batches of 256.
            assert_eq!(report.updates, 3 * (2 + 4 + 5));
        }
        if method == Method::Ppo {
            // Rollouts of 200 steps, 2 epochs of 4 minibatches each.
            assert_eq!(report.updates, 6 * 2 * 4);
            assert!(report.train_cost == 0.0, "Pendulum has no cost");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ppo_run_resumes_from_its_last_evaluation() {
    let runs = tempfile::tempdir().unwrap();
    let short = TrainConfig {
        total_steps: 800,
        ..config(runs.path(), Method::Ppo)
    };
    train(&short, false, std::future::pending(), |_| {})
        .await
        .expect("first part");
    let full = config(runs.path(), Method::Ppo);
    assert!(
        train(&full, false, std::future::pending(), |_| {})
            .await
            .is_err(),
        "an occupied run directory is refused without --resume"
    );
    let report = train(&full, true, std::future::pending(), |_| {})
        .await
        .expect("resumed");
    assert_eq!(report.env_steps, 1200);
    let steps: Vec<u64> = rows(&full.run_dir())
        .iter()
        .map(|r| r.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(steps, [400, 800, 1200], "no row lost or repeated");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_signal_stops_ppo_at_its_next_evaluation_and_resume_finishes_it() {
    let runs = tempfile::tempdir().unwrap();
    let cfg = config(runs.path(), Method::Ppo);
    let err = train(&cfg, false, std::future::ready(()), |_| {})
        .await
        .expect_err("stopped");
    assert!(err.to_string().contains("--resume"), "{err}");
    assert_eq!(
        rows(&cfg.run_dir()).len(),
        1,
        "stopped at the first evaluation"
    );
    let report = train(&cfg, true, std::future::pending(), |_| {})
        .await
        .expect("resumed");
    assert_eq!(report.env_steps, 1200);
    assert_eq!(rows(&cfg.run_dir()).len(), 3);
}
