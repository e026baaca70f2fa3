//! The PPO loop: rollouts update the learner, a saved run resumes with the
//! same learner, and (ignored, long) PPO reaches the cautious rule teacher's
//! test score on the driving task within 3M steps:
//! `cargo test --release -p ts2c-sim --test ppo_run -- --ignored --nocapture`.

use ts2c_core::PolicyCache;
use ts2c_core::ppo::PpoConfig;
use ts2c_sim::Pendulum;
use ts2c_sim::driving::{self, DrivingConfig, DrivingEnv};
use ts2c_sim::train_ppo::PpoRun;

fn small() -> PpoConfig {
    PpoConfig {
        hidden: vec![16],
        n_steps: 32,
        n_epochs: 2,
        batch_size: 32,
        ..PpoConfig::default()
    }
}

#[test]
fn rollouts_update_the_policy_and_a_saved_run_resumes_with_the_same_learner() {
    let mut env = Pendulum::new(2).unwrap();
    let mut run = PpoRun::new(&mut env, small(), 3).unwrap();
    let before = run.ppo().actor.net.params().to_vec();
    let stats = run.rollout_and_update(&mut env).unwrap();
    assert_eq!(stats.steps, 64);
    assert!(stats.loss.loss.is_finite() && stats.loss.grad_norm > 0.0);
    assert_ne!(run.ppo().actor.net.params(), &before[..], "the actor moved");
    assert!(
        run.ppo().obs_norm.count > 64.0,
        "observations feed the running statistics"
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.safetensors");
    run.save(&path).unwrap();
    let resumed = PpoRun::load(&mut env, small(), &path).unwrap();
    assert_eq!(resumed.steps(), 64);
    assert_eq!(resumed.ppo().actor.net, run.ppo().actor.net);
    assert_eq!(resumed.ppo().value, run.ppo().value);
    assert_eq!(resumed.ppo().obs_norm, run.ppo().obs_norm);
}

#[test]
#[ignore = "learning run (about 5 min in release on 2 cores); see the module doc"]
fn ppo_reaches_the_cautious_rule_teacher_on_driving_within_3m_steps() {
    let rule_low =
        driving::evaluate_teacher(&DrivingConfig::test(), driving::TEST_SEEDS, "rule-low")
            .unwrap()
            .mean_reward;
    let mut env = DrivingEnv::new(8, DrivingConfig::training()).unwrap();
    let config = PpoConfig {
        n_steps: 256,
        ..PpoConfig::default()
    };
    let mut run = PpoRun::new(&mut env, config, 0).unwrap();
    let mut best = f64::NEG_INFINITY;
    while run.steps() < 3_000_000 {
        let stats = run.rollout_and_update(&mut env).unwrap();
        if stats.steps % 204_800 < 2048 {
            let policy = run.policy().unwrap();
            let mut cache = PolicyCache::default();
            let s = driving::evaluate(
                &DrivingConfig::test(),
                driving::TEST_SEEDS,
                |_, obs, a| policy.deterministic(obs, 1, &mut cache, a),
                || {},
            )
            .unwrap();
            best = best.max(s.mean_reward);
            println!(
                "step {}: test reward {:.1} success {:.2} cost {:.2} (rule-low {rule_low:.1})",
                stats.steps, s.mean_reward, s.success_rate, s.mean_cost
            );
        }
    }
    assert!(best >= rule_low, "best {best:.1} < rule-low {rule_low:.1}");
}
