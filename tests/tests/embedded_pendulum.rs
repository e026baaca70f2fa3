//! An embedded run on Pendulum with in-process servers: a short warmup, then
//! TS2C; transitions, takeover flags, the penalty and policy updates all flow,
//! and the run directory is complete.

use ts2c_core::{Checkpoint, EgpoConfig, EnsembleConfig, RuleConfig, SacConfig, SquashedGaussian};
use ts2c_server::run::{Progress, Task, TrainConfig, train};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn embedded_pendulum_run_flows_end_to_end() {
    let runs = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        name: "pendulum-ci".into(),
        runs_dir: runs.path().to_path_buf(),
        task: Task::Pendulum,
        teacher: "pendulum-mediocre".into(),
        rule: RuleConfig::ts2c(),
        total_steps: 1200,
        num_envs: 2,
        warmup_steps: 400,
        sac: SacConfig {
            hidden: vec![32, 32],
            batch_size: 64,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 1e-3,
            ..SacConfig::default()
        },
        ensemble: EnsembleConfig {
            members: 3,
            hidden: vec![32],
            batch_size: 64,
            ..EnsembleConfig::default()
        },
        learning_starts: Some(200),
        max_ahead: 64,
        sync_every: 50,
        eval_every: 400,
        eval_episodes: 1,
        final_eval_episodes: 2,
        grpc: String::new(),
        ..TrainConfig::default()
    };
    let mut lines = Vec::new();
    let report = train(&cfg, false, std::future::pending(), |p| {
        if let Progress::Line(l) = p
            && l.starts_with("step ")
        {
            lines.push(l.to_string());
        }
    })
    .await
    .expect("run");
    assert_eq!(report.env_steps, 1200);
    assert!(
        report.updates >= 1000 - 64,
        "one update per step after learning_starts: {}",
        report.updates
    );
    let d = report.decisions;
    assert_eq!(
        (d.warmup, d.steps()),
        (400, 1200),
        "warmup is the run's first 400 env steps: {d:?}"
    );
    assert!(
        report.penalised_transitions <= d.interventions() + 2,
        "only the rule's interventions after warmup are penalised (the last step's \
         decision, one per env, completes without an env step): {} penalised, {d:?}",
        report.penalised_transitions
    );
    assert!(report.train_cost_warmup == 0.0 && report.train_cost_after_warmup == 0.0);
    assert!(
        report.policy_version >= 10
            && report.worker_policy_version > 0
            && report.resent_batches == 0,
        "policies flow to the worker"
    );
    assert!(report.student.reward.is_finite() && report.teacher.reward < 0.0);
    assert!(
        report.ensemble_updates > 0,
        "warmup transitions train the ensemble"
    );
    assert_eq!(
        lines.len(),
        3,
        "one progress line per evaluation: {lines:?}"
    );

    let dir = runs.path().join("pendulum-ci");
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let back: TrainConfig = toml::from_str(&config).unwrap();
    assert_eq!(back, cfg, "the resolved config round-trips");
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert!(rows[0].starts_with(
        "step,train_reward,train_cost,episode_takeover_rate,test_reward,test_success,test_cost,alpha"
    ));
    assert!(rows[0].ends_with(
        "cost_warmup,cost_after_warmup,decided_warmup,decided_student,decided_value_gap,\
         decided_uncertainty,decided_action_unlikely,decided_value_range,decided_always,decided_fallback,\
         decided_human"
    ));
    assert_eq!(rows.len(), 4, "{csv}");
    let report_md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(
        report_md.contains("| student |")
            && report_md
                .trim_end()
                .lines()
                .last()
                .unwrap()
                .starts_with("| teacher |")
    );
    assert!(
        report_md.contains("TS2C thresholds after warmup: eps1 "),
        "{report_md}"
    );
    for plot in ["test_reward.png", "train_cost.png", "takeover_rate.png"] {
        assert_eq!(
            &std::fs::read(dir.join(plot)).unwrap()[1..4],
            b"PNG",
            "{plot}"
        );
    }
    let ck = Checkpoint::load(&dir.join("checkpoints").join("policy.safetensors")).unwrap();
    let policy: SquashedGaussian<f32> = SquashedGaussian::from_checkpoint(&ck).unwrap();
    assert_eq!((policy.obs_dim(), policy.act_dim()), (3, 1));
}

/// EGPO end to end: no warmup, the teacher's own policy (the shipped weak
/// Pendulum teacher) judges the student's actions from the first step, the
/// learner counts takeover starts per episode and reports its multiplier.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn embedded_egpo_run_guards_from_the_first_step_and_counts_takeover_starts() {
    let runs = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        name: "pendulum-egpo-ci".into(),
        runs_dir: runs.path().to_path_buf(),
        task: Task::Pendulum,
        teacher: concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../teachers/pendulum-low.safetensors"
        )
        .into(),
        rule: RuleConfig::egpo(),
        total_steps: 1200,
        num_envs: 2,
        warmup_steps: 0,
        sac: SacConfig {
            hidden: vec![32, 32],
            batch_size: 64,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 1e-3,
            intervention_penalty: 0.0,
            egpo: Some(EgpoConfig::default()),
            ..SacConfig::default()
        },
        ensemble: EnsembleConfig {
            members: 2,
            hidden: vec![8],
            batch_size: 16,
            ..EnsembleConfig::default()
        },
        learning_starts: Some(200),
        max_ahead: 64,
        sync_every: 50,
        eval_every: 600,
        eval_episodes: 1,
        final_eval_episodes: 2,
        grpc: String::new(),
        ..TrainConfig::default()
    };
    let report = train(&cfg, false, std::future::pending(), |_| {})
        .await
        .expect("run");
    let d = report.decisions;
    assert_eq!((d.warmup, d.steps()), (0, 1200), "{d:?}");
    assert!(
        d.action_unlikely > 0 && d.student > 0,
        "the likelihood switch decides both ways: {d:?}"
    );
    assert_eq!(
        report.episodes, 6,
        "two envs, 600 steps each, 200-step episodes"
    );
    assert!(
        report.takeover_starts > 0 && report.takeover_starts <= d.action_unlikely,
        "a takeover begins at most once per takeover step: {} starts, {d:?}",
        report.takeover_starts
    );
    assert!(report.egpo_lambda.is_finite() && report.egpo_lambda >= 0.0);
    assert_eq!(
        report.ensemble_updates, 0,
        "no warmup: EGPO has no value ensemble"
    );
    let report_md =
        std::fs::read_to_string(runs.path().join("pendulum-egpo-ci").join("report.md")).unwrap();
    assert!(report_md.contains("EGPO: "), "{report_md}");
    assert!(
        !report_md.contains("TS2C thresholds"),
        "EGPO's report names no value thresholds: {report_md}"
    );
}
