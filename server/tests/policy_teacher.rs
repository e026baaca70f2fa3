//! A policy checkpoint guards a driving run: the arbiter hosts it (sampling
//! its actions when stochastic), the workers run no rule teacher, and the
//! run's report scores it; a policy of other dimensions is refused clearly.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::{PolicyCache, PolicyConfig, SquashedGaussian};
use ts2c_server::run::recorder::evaluate_teacher;
use ts2c_server::run::{Task, TrainConfig};

fn policy(obs_dim: usize, act_dim: usize) -> SquashedGaussian<f32> {
    SquashedGaussian::new(
        obs_dim,
        act_dim,
        &[8],
        PolicyConfig::default(),
        &mut ChaCha8Rng::seed_from_u64(2),
    )
    .unwrap()
}

#[test]
fn a_policy_file_is_hosted_by_the_arbiter_on_driving() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("teacher.safetensors");
    let teacher = policy(Task::Driving.dims().unwrap().0, 2);
    teacher.save(&path).unwrap();
    let cfg = TrainConfig {
        task: Task::Driving,
        teacher: path.display().to_string(),
        teacher_stochastic: false,
        num_envs: 2,
        final_eval_episodes: 2,
        ..TrainConfig::default()
    };
    cfg.validate().unwrap();
    let mut arbiter = cfg.arbiter().unwrap();
    assert!(arbiter.hosts_teacher());
    let mut worker = cfg
        .worker(0, policy(Task::Driving.dims().unwrap().0, 2), 0)
        .unwrap();
    let q = worker.propose();
    assert!(q.teacher_action.is_none(), "no rule teacher in the worker");
    let decisions = arbiter.decide(&q).unwrap();
    let mut want = vec![0.0; 4];
    teacher.deterministic(&q.obs, 2, &mut PolicyCache::default(), &mut want);
    let got: Vec<f32> = decisions
        .iter()
        .flat_map(|d| d.teacher_action.clone())
        .collect();
    assert_eq!(
        got, want,
        "the hosted policy answers, deterministically when asked to"
    );

    let stochastic = TrainConfig {
        teacher_stochastic: true,
        ..cfg.clone()
    };
    let sampled: Vec<f32> = stochastic
        .arbiter()
        .unwrap()
        .decide(&q)
        .unwrap()
        .iter()
        .flat_map(|d| d.teacher_action.clone())
        .collect();
    assert_ne!(sampled, want, "a stochastic teacher samples its actions");
    assert!(evaluate_teacher(&cfg).unwrap().reward.is_finite());
}

#[test]
fn a_policy_of_other_dimensions_or_a_missing_file_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pendulum.safetensors");
    policy(3, 1).save(&path).unwrap();
    let err = Task::Driving
        .check_teacher(&path.display().to_string(), Task::Driving.dims().unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("obs 3 / act 1") && err.contains("driving needs obs"),
        "{err}"
    );
    assert!(
        Task::Pendulum
            .check_teacher(&path.display().to_string(), Task::Pendulum.dims().unwrap())
            .is_ok()
    );
    let missing = Task::Pendulum
        .check_teacher(
            "nowhere/teacher.safetensors",
            Task::Pendulum.dims().unwrap(),
        )
        .unwrap_err()
        .to_string();
    assert!(missing.contains("nowhere/teacher.safetensors"), "{missing}");
}

#[test]
fn the_egpo_rule_needs_a_policy_teacher_and_judges_its_gaussian() {
    use ts2c_core::RuleConfig;
    let rule_teacher = TrainConfig {
        rule: RuleConfig::egpo(),
        teacher: "rule-medium".into(),
        ..TrainConfig::default()
    };
    let err = rule_teacher.validate().unwrap_err().to_string();
    assert!(err.contains("policy file"), "{err}");
    // A hosted policy: the arbiter decides with the policy's own Gaussian; a
    // query that brings its own teacher action is refused.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("teacher.safetensors");
    let teacher = policy(Task::Driving.dims().unwrap().0, 2);
    teacher.save(&path).unwrap();
    let cfg = TrainConfig {
        rule: RuleConfig::egpo(),
        teacher: path.display().to_string(),
        warmup_steps: 0,
        num_envs: 2,
        ..TrainConfig::default()
    };
    cfg.validate().unwrap();
    let mut arbiter = cfg.arbiter().unwrap();
    let mut worker = cfg
        .worker(0, policy(Task::Driving.dims().unwrap().0, 2), 0)
        .unwrap();
    let mut q = worker.propose();
    let decisions = arbiter.decide(&q).unwrap();
    assert!(
        decisions
            .iter()
            .all(|d| d.decision.action_density.is_some())
    );
    q.teacher_action = Some(vec![0.0; q.batch * 2]);
    let err = arbiter.decide(&q).unwrap_err().to_string();
    assert!(err.contains("leave teacher_action empty"), "{err}");
}
