//! SAC learns Pendulum within 20k steps for seeds 0, 1, 2 (final deterministic
//! evaluation over 10 episodes >= -250). Long: run with
//! `cargo test --release -p ts2c-sim --test pendulum_learning -- --ignored --nocapture`.

use ts2c_core::SacConfig;
use ts2c_sim::Pendulum;
use ts2c_sim::train::{SacRunConfig, train_sac};

/// The Pendulum settings of the learning check; see docs/benchmarks.md for why lr differs.
pub fn pendulum_config(seed: u64) -> SacRunConfig {
    SacRunConfig {
        sac: SacConfig {
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 1e-3,
            intervention_penalty: 0.0,
            ..SacConfig::default()
        },
        total_steps: 20_000,
        learning_starts: 1_000,
        seed,
        ..SacRunConfig::default()
    }
}

#[test]
#[ignore = "learning run (~1 min per seed in release); see the module doc"]
fn sac_solves_pendulum_in_20k_steps() {
    let mut failures = Vec::new();
    for seed in [0, 1, 2] {
        let (report, _) = train_sac(
            &mut Pendulum::new(1).unwrap(),
            &mut Pendulum::new(10).unwrap(),
            &pendulum_config(seed),
        )
        .unwrap();
        println!(
            "seed {seed}: eval mean {:.1} (std {:.1}), last train episodes {:.1}, {} updates, {:.1} s",
            report.eval.mean_return,
            report.eval.std_return,
            report.last_train_return,
            report.updates,
            report.wall_s
        );
        if report.eval.mean_return < -250.0 {
            failures.push((seed, report.eval.mean_return));
        }
    }
    assert!(failures.is_empty(), "seeds below -250: {failures:?}");
}
