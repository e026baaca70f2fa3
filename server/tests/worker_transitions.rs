//! A worker and an arbiter in one thread: the transitions a worker completes
//! carry `takeover(s')` for the rule's interventions only, never for warmup
//! (Eq. 10's penalty charges the student for an intervention it caused).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::{EnsembleConfig, PolicyConfig, RuleConfig, SquashedGaussian};
use ts2c_server::roles::arbiter::{Arbiter, ArbiterConfig};
use ts2c_server::roles::task::Task;
use ts2c_server::roles::transition::OwnedTransition;
use ts2c_server::roles::worker::{Worker, WorkerEnv};
use ts2c_sim::Pendulum;

/// Runs `steps` steps of 2 pendulum envs (episodes of 200 steps) against an
/// arbiter with `warmup` env steps and `rule`; returns every completed transition.
fn run(warmup: u64, rule: RuleConfig, steps: usize) -> Vec<OwnedTransition> {
    let (obs_dim, act_dim) = Task::Pendulum.dims().unwrap();
    let mut arbiter = Arbiter::new(
        ArbiterConfig {
            obs_dim,
            act_dim,
            rule,
            ensemble: EnsembleConfig {
                members: 2,
                hidden: vec![8],
                batch_size: 8,
                ..EnsembleConfig::default()
            },
            warmup_steps: warmup,
            replay_capacity: 1000,
            ..ArbiterConfig::default()
        },
        Task::Pendulum
            .hosted_teacher("pendulum-mediocre", false, Task::Pendulum.dims().unwrap())
            .unwrap(),
    )
    .unwrap();
    let actor = SquashedGaussian::new(
        obs_dim,
        act_dim,
        &[8],
        PolicyConfig::default(),
        &mut ChaCha8Rng::seed_from_u64(1),
    )
    .unwrap();
    let env = WorkerEnv::Pendulum(Pendulum::new(2).unwrap());
    let mut worker = Worker::new("w", env, actor, 0, 7).unwrap();
    let mut out = Vec::new();
    for _ in 0..steps {
        let q = worker.propose();
        let decisions = arbiter.decide(&q).unwrap();
        out.extend(worker.apply(&q, &decisions).unwrap().transitions);
    }
    out
}

#[test]
fn a_warmup_only_run_stores_no_penalised_transition() {
    let transitions = run(1_000, RuleConfig::Always, 300);
    assert_eq!(
        transitions.len(),
        2 * 299,
        "all but the last step's complete"
    );
    assert!(transitions.iter().all(|t| t.takeover), "the teacher drove");
    let penalised = transitions.iter().filter(|t| t.takeover_next).count();
    assert_eq!(penalised, 0, "warmup is no intervention");
}

#[test]
fn the_rules_interventions_after_warmup_are_penalised() {
    // Warmup of 20 env steps = 10 steps of 2 envs; then `always` intervenes at every state.
    let transitions = run(20, RuleConfig::Always, 30);
    assert_eq!(transitions.len(), 2 * 29);
    for t in &transitions {
        // Transition `seq` goes from step `seq` to step `seq + 1`, where warmup ends at step 10.
        assert_eq!(
            t.takeover_next,
            t.seq + 1 >= 10,
            "env {} seq {}",
            t.env_id,
            t.seq
        );
    }
    let none = run(20, RuleConfig::None, 30);
    assert!(none.iter().all(|t| !t.takeover_next));
}
