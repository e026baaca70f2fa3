//! The K-sample TS2C rule estimates `E_{a ~ pi}` Q from draws of the policies
//! themselves (Eq. 9): a deterministic teacher's expectation is its action and
//! nothing is drawn around it; a hosted policy teacher is sampled; a worker
//! sends K draws of the student's policy.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::{EnsembleConfig, PolicyConfig, RuleConfig, SquashedGaussian};
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig, ArbiterDecision, DecideQuery};
use ts2c_server::roles::task::{HostedTeacher, Task};
use ts2c_server::roles::worker::{Worker, WorkerEnv};
use ts2c_sim::Pendulum;

fn ts2c(samples: usize) -> RuleConfig {
    RuleConfig::Ts2c {
        eps1: 1.2,
        eps2: 2.5,
        samples,
    }
}

fn arbiter(rule: RuleConfig, teacher: HostedTeacher) -> Arbiter {
    let (obs_dim, act_dim) = Task::Pendulum.dims().unwrap();
    Arbiter::new(
        ArbiterConfig {
            obs_dim,
            act_dim,
            rule,
            ensemble: EnsembleConfig {
                members: 3,
                hidden: vec![8],
                ..EnsembleConfig::default()
            },
            warmup_steps: 0,
            ..ArbiterConfig::default()
        },
        Some(teacher),
    )
    .unwrap()
}

fn policy(seed: u64) -> SquashedGaussian<f32> {
    SquashedGaussian::new(
        3,
        1,
        &[8],
        PolicyConfig::default(),
        &mut ChaCha8Rng::seed_from_u64(seed),
    )
    .unwrap()
}

fn query() -> DecideQuery {
    DecideQuery {
        batch: 3,
        obs: vec![1.0, 0.0, 0.5, 0.0, 1.0, -1.0, -1.0, 0.0, 2.0],
        student_action: vec![0.5, -0.25, 0.9],
        episode_step: vec![0; 3],
        env_steps: true,
        ..DecideQuery::default()
    }
}

fn teacher_values(d: &[ArbiterDecision]) -> Vec<f64> {
    d.iter()
        .map(|d| d.decision.q_teacher_mean.unwrap())
        .collect()
}

#[test]
fn a_deterministic_teacher_and_a_lone_proposal_are_not_sampled_around() {
    let pendulum = || {
        Task::Pendulum
            .hosted_teacher("pendulum-mediocre", false, Task::Pendulum.dims().unwrap())
            .unwrap()
            .unwrap()
    };
    let one = arbiter(ts2c(0), pendulum()).decide(&query()).unwrap();
    let k = arbiter(ts2c(8), pendulum()).decide(&query()).unwrap();
    let strip = |d: &[ArbiterDecision]| d.iter().map(|d| d.decision).collect::<Vec<_>>();
    assert_eq!(
        strip(&one),
        strip(&k),
        "E over a deterministic teacher is its action; the proposal is the student's one draw"
    );
}

#[test]
fn a_hosted_policy_teacher_and_the_students_samples_are_used() {
    let deterministic = arbiter(
        ts2c(0),
        HostedTeacher::Policy {
            policy: policy(4),
            stochastic: false,
        },
    )
    .decide(&query())
    .unwrap();
    let mut sampled_arbiter = arbiter(
        ts2c(16),
        HostedTeacher::Policy {
            policy: policy(4),
            stochastic: false,
        },
    );
    let sampled = sampled_arbiter.decide(&query()).unwrap();
    assert_ne!(
        teacher_values(&deterministic),
        teacher_values(&sampled),
        "E_{{a ~ pi_t}} Q differs from Q at tanh(mean)"
    );
    // Given student samples replace the proposal in the student's expectation.
    let with_samples = DecideQuery {
        student_samples: Some(vec![-0.9; 3 * 16]),
        ..query()
    };
    let given = sampled_arbiter.decide(&with_samples).unwrap();
    let students = |d: &[ArbiterDecision]| {
        d.iter()
            .map(|d| d.decision.q_student_mean.unwrap())
            .collect::<Vec<_>>()
    };
    assert_ne!(students(&given), students(&sampled));
}

#[test]
fn a_worker_sends_k_draws_of_the_students_policy() {
    let env = WorkerEnv::Pendulum(Pendulum::new(2).unwrap());
    let mut worker = Worker::new("w", env, policy(1), 0, 5)
        .unwrap()
        .with_student_samples(6);
    let q = worker.propose();
    let samples = q.student_samples.expect("samples");
    assert_eq!(samples.len(), 2 * 6);
    assert!(samples.iter().all(|a| a.abs() < 1.0));
    assert!(
        samples[..6].windows(2).any(|w| w[0] != w[1]),
        "draws, not copies: {samples:?}"
    );
    let plain = Worker::new(
        "w",
        WorkerEnv::Pendulum(Pendulum::new(2).unwrap()),
        policy(1),
        0,
        5,
    )
    .unwrap()
    .propose();
    assert!(plain.student_samples.is_none());
}
