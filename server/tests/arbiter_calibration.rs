//! TS2C's thresholds calibrated at the end of warmup: the rule then intervenes
//! on the chosen share of the last warmup states, and a restored arbiter keeps
//! the thresholds instead of the configured ones.

use ts2c_core::{EnsembleConfig, RuleConfig, Transition};
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig, DecideQuery};
use ts2c_server::roles::calibration::CalibrationConfig;
use ts2c_server::roles::checkpoint::RoleCheckpoint;

const STATES: usize = 200;

fn config() -> ArbiterConfig {
    ArbiterConfig {
        obs_dim: 2,
        act_dim: 1,
        rule: RuleConfig::ts2c(),
        calibration: CalibrationConfig {
            states: STATES,
            ..CalibrationConfig::paper_rate()
        },
        ensemble: EnsembleConfig {
            members: 4,
            hidden: vec![16],
            batch_size: 16,
            ..EnsembleConfig::default()
        },
        warmup_steps: STATES as u64,
        replay_capacity: 1000,
        ..ArbiterConfig::default()
    }
}

/// The warmup states: 10 queries of 20, varied observations and proposals.
fn warmup_queries(env_steps: bool) -> Vec<DecideQuery> {
    (0..10)
        .map(|q| {
            let states = 0..20;
            let x = |i: usize| ((q * 20 + i) as f32 * 0.37).sin();
            DecideQuery {
                batch: 20,
                obs: states.clone().flat_map(|i| [x(i), 0.5 * x(i)]).collect(),
                student_action: states.clone().map(|i| (x(i) * 3.0).sin()).collect(),
                episode_step: vec![0; 20],
                teacher_action: Some(states.map(|i| -x(i)).collect()),
                env_steps,
                ..DecideQuery::default()
            }
        })
        .collect()
}

fn train(arbiter: &mut Arbiter) {
    for i in 0..150 {
        let x = (i as f32 * 0.37).sin();
        let a = [(x * 3.0).sin()];
        arbiter
            .observe(&Transition {
                obs: &[x, 0.5 * x],
                next_obs: &[x + 0.05, 0.5 * x],
                behavior_action: &a,
                student_action: &a,
                teacher_action: &[-x],
                next_teacher_action: &[-x],
                reward: 1.0 - (a[0] + x).abs(),
                cost: 0.0,
                terminated: false,
                truncated: false,
                takeover: true,
                takeover_next: false,
                takeover_start: false,
                human_action: false,
                human_takeover: false,
            })
            .unwrap();
    }
}

#[test]
fn calibrated_thresholds_intervene_on_the_chosen_share_and_survive_a_restart() {
    let mut arbiter = Arbiter::new(config(), None).unwrap();
    train(&mut arbiter);
    for q in warmup_queries(true) {
        assert!(arbiter.decide(&q).unwrap().iter().all(|d| d.warmup));
    }
    assert!(
        arbiter.calibrated().is_none(),
        "calibrated when warmup ends"
    );
    let mut takeovers = 0;
    for q in warmup_queries(false) {
        let d = arbiter.decide(&q).unwrap();
        takeovers += d.iter().filter(|d| d.decision.takeover).count();
    }
    let c = arbiter.calibrated().expect("calibrated");
    assert_eq!(c.states, STATES);
    assert_eq!(arbiter.thresholds(), Some((c.eps1, c.eps2)));
    assert_ne!((c.eps1, c.eps2), (1.2, 2.5));
    assert!((0.04..=0.05).contains(&c.rate), "{c:?}");
    assert_eq!(
        takeovers as f64 / STATES as f64,
        c.rate,
        "the rule decides the warmup states as the calibration measured"
    );

    let dir = tempfile::tempdir().unwrap();
    arbiter.save(dir.path()).unwrap();
    let mut restored = Arbiter::new(config(), None).unwrap();
    restored.restore(dir.path()).unwrap();
    assert_eq!(restored.calibrated(), Some(c));
    assert_eq!(restored.thresholds(), Some((c.eps1, c.eps2)));
}

#[test]
fn no_calibration_keeps_the_configured_thresholds() {
    let mut cfg = config();
    cfg.calibration.takeover_rate = 0.0;
    let mut arbiter = Arbiter::new(cfg, None).unwrap();
    train(&mut arbiter);
    for q in warmup_queries(true).iter().chain(&warmup_queries(false)) {
        arbiter.decide(q).unwrap();
    }
    assert!(arbiter.calibrated().is_none());
    assert_eq!(arbiter.thresholds(), Some((1.2, 2.5)));
}
