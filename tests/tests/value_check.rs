//! `ts2c teacher values` on a driving scene with a deterministic rule teacher:
//! its episodes are the evaluator's (the same score within the horizon), the
//! returns it compares the ensemble with are those of an episode rolled out
//! here and summed by hand past the horizon, and every decision is counted
//! once per step and phase. Runs past warmup only, with TS2C only.

use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use ts2c_core::{PolicyConfig, SquashedGaussian};
use ts2c_server::roles::calibration::quantile;
use ts2c_server::run::TrainConfig;
use ts2c_server::run::value_check::{check_values, steps_to_tolerance};
use ts2c_sim::driving::{DrivingConfig, DrivingEnv, OBS_DIM, RuleTeacher, Teacher};
use ts2c_sim::{BatchedEnv, StepBatch};

fn config(warmup: u64) -> TrainConfig {
    let mut cfg = TrainConfig {
        teacher: "rule-low".into(),
        warmup_steps: warmup,
        ..TrainConfig::default()
    };
    cfg.ensemble.members = 3;
    cfg.ensemble.hidden = vec![16];
    cfg
}

fn student() -> SquashedGaussian<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    SquashedGaussian::new(OBS_DIM, 2, &[16], PolicyConfig::default(), &mut rng).unwrap()
}

/// The rule teacher's rewards on `seed`, driven to `horizon`.
fn teacher_rewards(seed: u64, horizon: u32) -> Vec<f64> {
    let cfg = DrivingConfig {
        seeds: seed..seed + 1,
        horizon,
        ..DrivingConfig::test()
    };
    let mut env = DrivingEnv::new(1, cfg).unwrap();
    let mut obs = vec![0.0; OBS_DIM];
    env.reset(seed, &mut obs);
    env.reset_scene(0, seed, &mut obs).unwrap();
    let mut teacher = RuleTeacher::named("rule-low").unwrap();
    teacher.reset();
    let (mut out, mut action, mut rewards) = (StepBatch::default(), [0.0f32; 2], Vec::new());
    loop {
        teacher.act(env.scene(0), &mut action);
        env.step(&action, &mut out).unwrap();
        rewards.push(f64::from(out.reward[0]));
        if out.terminated[0] || out.truncated[0] {
            return rewards;
        }
    }
}

#[test]
fn the_teachers_episode_is_the_evaluators_and_its_returns_are_summed_past_the_horizon() {
    let cfg = config(0);
    let mut arbiter = cfg.arbiter().unwrap();
    let seeds = 100..101;
    // A horizon short enough that the teacher's episode is cut by it.
    let horizon = 150;
    let check = check_values(
        &cfg,
        &mut arbiter,
        &student(),
        seeds.clone(),
        Some(horizon),
        0,
    )
    .unwrap();

    let test = DrivingConfig {
        horizon,
        ..DrivingConfig::test()
    };
    let eval = ts2c_sim::driving::evaluate_teacher(&test, seeds.clone(), "rule-low").unwrap();
    let t = &check.teacher_drives;
    assert!(
        (t.score.reward - eval.mean_reward).abs() < 1e-9,
        "{t:?} vs {eval:?}"
    );
    assert_eq!(t.score.cost, eval.mean_cost);
    assert_eq!(t.steps as f64, eval.mean_length);
    assert_eq!(t.steps, horizon as usize, "cut by the horizon");
    assert_eq!(t.compared, t.steps, "every step's return is known");

    // G_t summed term by term over the episode driven 459 steps past the horizon.
    let beyond = steps_to_tolerance(0.99, 0.01);
    let rewards = teacher_rewards(seeds.start, test.horizon + beyond);
    let mut returns: Vec<f64> = (0..t.steps)
        .map(|s| {
            rewards[s..]
                .iter()
                .enumerate()
                .map(|(k, r)| 0.99f64.powi(k as i32) * r)
                .sum()
        })
        .collect();
    returns.sort_by(f64::total_cmp);
    for (i, p) in [0.05, 0.5, 0.95].into_iter().enumerate() {
        let want = quantile(&returns, p);
        assert!(
            (t.return_quantiles[i] - want).abs() < 1e-6 * want.abs().max(1.0),
            "G at {p}: {} vs {want}",
            t.return_quantiles[i]
        );
    }

    let decided: u64 = t.rule_decisions.values().sum();
    assert_eq!(decided, t.steps as u64);
    let s = &check.shared_control;
    let decided: u64 = s.decisions.values().sum();
    assert_eq!(decided, s.steps as u64);
    let by_phase: u64 = s.phases.iter().map(|p| p.steps).sum();
    assert_eq!(by_phase, s.steps as u64);
    let taken = s.steps as u64 - s.decisions.get("student").copied().unwrap_or(0);
    assert!((s.takeover - taken as f64 / s.steps as f64).abs() < 1e-12);
    let phase_takeovers: f64 = s.phases.iter().map(|p| p.takeover * p.steps as f64).sum();
    assert!((phase_takeovers - taken as f64).abs() < 1e-6);
    assert!(
        s.phases
            .iter()
            .all(|p| p.value_gap + p.uncertainty <= p.takeover + 1e-12)
    );
    let ts2c_core::RuleConfig::Ts2c { eps1, eps2, .. } = cfg.rule else {
        panic!("the default rule is TS2C's")
    };
    assert_eq!((check.eps1, check.eps2, check.members), (eps1, eps2, 3));
}

#[test]
fn runs_in_warmup_other_rules_and_other_tasks_are_refused() {
    let mut importance = config(0);
    importance.rule = ts2c_core::RuleConfig::Importance {
        eps: 2.8,
        samples: 4,
    };
    let mut pendulum = config(0);
    pendulum.task = ts2c_server::run::Task::Pendulum;
    pendulum.teacher = "pendulum-mediocre".into();
    for (cfg, why) in [
        (config(100), "warmup"),
        (importance, "not TS2C"),
        (pendulum, "driving scenes only"),
    ] {
        let mut arbiter = cfg.arbiter().unwrap();
        let err = check_values(&cfg, &mut arbiter, &student(), 100..101, None, 0).unwrap_err();
        assert!(err.to_string().contains(why), "{err}");
    }
}
