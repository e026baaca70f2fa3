//! The arbiter's ensemble trains on the transitions it is fed during warmup,
//! with a hosted teacher answering at s' and without one (the recorded action).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::{EnsembleConfig, SquashedGaussian, Transition};
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig};
use ts2c_server::roles::task::HostedTeacher;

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
    let mut hosted = Arbiter::new(config(), Some(HostedTeacher::Policy(policy))).unwrap();
    feed(&mut hosted, 10);
    assert_eq!(hosted.counters().ensemble_updates, 7);
}
