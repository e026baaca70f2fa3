//! The arbiter's ensemble trains on the transitions it is fed during warmup,
//! with a hosted teacher answering at s' and without one (the recorded action);
//! warmup is counted in the run's own environment steps.

use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::{EnsembleConfig, SquashedGaussian, Transition};
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig, DecideQuery};
use ts2c_server::roles::task::HostedTeacher;
use ts2c_server::service::ArbiterHandle;

fn config() -> ArbiterConfig {
    ArbiterConfig {
        obs_dim: 2,
        act_dim: 1,
        ensemble: EnsembleConfig {
            members: 2,
            hidden: vec![4],
            batch_size: 4,
            ..EnsembleConfig::default()
        },
        warmup_steps: 100,
        replay_capacity: 50,
        ..ArbiterConfig::default()
    }
}

fn feed(arbiter: &mut Arbiter, n: usize) {
    for i in 0..n {
        let x = i as f32 * 0.1;
        arbiter
            .observe(&Transition {
                obs: &[x, -x],
                next_obs: &[x + 0.1, -x],
                behavior_action: &[0.1],
                student_action: &[0.1],
                teacher_action: &[0.2],
                next_teacher_action: &[0.3],
                reward: 1.0,
                cost: 0.0,
                terminated: false,
                truncated: false,
                takeover: true,
                takeover_next: true,
                takeover_start: false,
                human_action: false,
                human_takeover: false,
            })
            .unwrap();
    }
}

#[test]
fn warmup_transitions_train_the_ensemble_with_and_without_a_hosted_teacher() {
    // Without a hosted teacher the target uses the recorded next teacher action.
    let mut recorded = Arbiter::new(config(), None).unwrap();
    feed(&mut recorded, 10);
    assert_eq!(recorded.counters().transitions, 10);
    assert_eq!(
        recorded.counters().ensemble_updates,
        7,
        "one update per transition once a batch is stored"
    );
    let policy = SquashedGaussian::new(
        2,
        1,
        &[4],
        ts2c_core::PolicyConfig::default(),
        &mut ChaCha8Rng::seed_from_u64(0),
    )
    .unwrap();
    let mut hosted = Arbiter::new(
        config(),
        Some(HostedTeacher::Policy {
            policy,
            stochastic: false,
        }),
    )
    .unwrap();
    feed(&mut hosted, 10);
    assert_eq!(hosted.counters().ensemble_updates, 7);
}

/// A query of `n` pendulum-shaped states (obs 2, act 1 here), from the run's
/// envs or from outside.
fn query(n: usize, env_steps: bool) -> DecideQuery {
    DecideQuery {
        batch: n,
        obs: vec![0.5; n * 2],
        student_action: vec![0.1; n],
        episode_step: vec![0; n],
        teacher_action: Some(vec![0.2; n]),
        env_steps,
        ..DecideQuery::default()
    }
}

#[test]
fn warmup_counts_the_runs_env_steps_not_outside_decisions() {
    let mut arbiter = Arbiter::new(
        ArbiterConfig {
            warmup_steps: 10,
            ..config()
        },
        None,
    )
    .unwrap();
    for _ in 0..5 {
        let d = arbiter.decide(&query(16, false)).unwrap();
        assert!(d.iter().all(|d| d.warmup), "outside callers see warmup");
    }
    assert!(
        arbiter.in_warmup(),
        "80 outside decisions leave warmup alone"
    );
    arbiter.decide(&query(8, true)).unwrap();
    assert!(arbiter.in_warmup());
    let last = arbiter.decide(&query(2, true)).unwrap();
    assert!(last.iter().all(|d| d.warmup));
    assert!(!arbiter.in_warmup(), "10 env steps end a warmup of 10");
    let c = arbiter.counters();
    assert_eq!((c.decided, c.env_steps), (90, 10));
    let after = arbiter.decide(&query(1, true)).unwrap();
    assert!(!after[0].warmup);
}

#[test]
fn the_warmups_transitions_train_the_ensemble_however_late_they_arrive() {
    // Under load the warmup's decisions can all be made before its transitions
    // are stored and fed here: they still train the ensemble, later ones do not.
    let mut arbiter = Arbiter::new(
        ArbiterConfig {
            warmup_steps: 10,
            ..config()
        },
        None,
    )
    .unwrap();
    arbiter.decide(&query(10, true)).unwrap();
    assert!(!arbiter.in_warmup());
    assert!(
        arbiter.ensemble_learning(),
        "the warmup's transitions are awaited"
    );
    feed(&mut arbiter, 15);
    assert_eq!(
        arbiter.counters().ensemble_updates,
        7,
        "transitions 4 to 10 (a batch of 4 first), none of the 5 after warmup's 10"
    );
    assert!(!arbiter.ensemble_learning());
}

#[tokio::test]
async fn the_handle_takes_the_warmups_transitions_after_the_warmups_decisions() {
    // Front ends (the zenoh loop of a run) ask the handle whether to send
    // transitions at all: it must say yes until the warmup's have been fed.
    let cfg = ArbiterConfig {
        warmup_steps: 10,
        ..config()
    };
    let handle =
        ArbiterHandle::spawn(Arbiter::new(cfg, None).unwrap(), Duration::from_secs(5)).unwrap();
    let outcome = handle.decide(query(10, true)).await.unwrap();
    assert!(outcome.warmup, "the tenth step was still the warmup's");
    handle.status().await.unwrap();
    assert!(
        handle.ensemble_learning(),
        "warmup decided, its transitions not yet fed"
    );
}

#[test]
fn a_recorded_programmatic_teacher_action_gets_the_target_noise_a_humans_does_not() {
    let ensemble_after = |noise: f64, human: bool| {
        let mut cfg = config();
        cfg.ensemble.target_noise_std = noise;
        cfg.human_teacher = human;
        let mut arbiter = Arbiter::new(cfg, None).unwrap();
        feed(&mut arbiter, 10);
        let mut v = ts2c_core::EnsembleValues::default();
        let mut ens = arbiter.ensemble().clone();
        ens.evaluate(&[0.3, -0.3], &[0.1], 1, &mut v).unwrap();
        v.mean[0]
    };
    assert_ne!(
        ensemble_after(0.0, false),
        ensemble_after(0.5, false),
        "target_noise_std acts on recorded actions"
    );
    assert_eq!(
        ensemble_after(0.0, true),
        ensemble_after(0.5, true),
        "a human's recorded action is used as given"
    );
}
