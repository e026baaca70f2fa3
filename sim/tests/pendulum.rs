//! Pendulum against gymnasium's Pendulum-v1 (`data/pendulum-v1.json`, produced by
//! gymnasium 1.4.0 with `core/tests/data/make_reference.py`) and against the formulas by hand.
//!
//! The formulas and their order are gymnasium's; the last bits are not always:
//! numpy evaluates `sin` with its own SIMD routines, which differ from the
//! platform libm by up to an ulp. So states and rewards are compared to a few
//! ulps (relative 1e-14), each step starting from gymnasium's own state.

use serde_json::Value;
use ts2c_sim::pendulum::{angle_normalize, pendulum_obs, pendulum_step};
use ts2c_sim::{BatchedEnv, Pendulum, StepBatch};

fn reference() -> Value {
    serde_json::from_str(include_str!("data/pendulum-v1.json")).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

/// Equal up to a few ulps (numpy's SIMD `sin` versus libm).
fn ulps_close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-14 * b.abs().max(1.0)
}

#[test]
fn steps_match_gymnasium_exactly() {
    let r = reference();
    for case in r["cases"].as_array().unwrap() {
        let init = &case["initial_state"];
        let mut env = Pendulum::new(1).unwrap();
        env.reset(0, &mut [0.0; 3]);
        env.set_state(0, [f(&init[0]), f(&init[1])]);
        let mut out = StepBatch::default();
        let mut state = [f(&init[0]), f(&init[1])];
        for step in case["steps"].as_array().unwrap() {
            let u = f(&step["action_raw"]);
            let (next, reward) = pendulum_step(state, u);
            let want_state = [f(&step["state"][0]), f(&step["state"][1])];
            let at = format!("{} step {}", case["name"], step["step"]);
            for k in 0..2 {
                assert!(
                    ulps_close(next[k], want_state[k]),
                    "{at}: state {next:?} vs {want_state:?}"
                );
            }
            assert!(
                ulps_close(reward, f(&step["reward"])),
                "{at}: reward {reward}"
            );
            let want_obs: Vec<f32> = step["obs"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| f(v) as f32)
                .collect();
            for (got, want) in pendulum_obs(next).iter().zip(&want_obs) {
                assert!(
                    (got - want).abs() <= f32::EPSILON * want.abs().max(1.0),
                    "{at}: obs {got} vs {want}"
                );
            }
            // The batched env (f32 action, f32 obs) agrees with the f64 step.
            env.step(&[u as f32], &mut out).unwrap();
            if u as f32 as f64 == u {
                assert_eq!(out.next_obs, pendulum_obs(next).to_vec(), "{at}");
                assert_eq!(out.reward[0], reward as f32, "{at}");
            }
            assert_eq!(
                step["thdot_clip_active"].as_bool(),
                Some(next[1].abs() == 8.0),
                "{at}: speed clip"
            );
            env.set_state(0, want_state);
            state = want_state;
        }
    }
}

#[test]
fn full_episode_truncates_at_200_with_gymnasium_return() {
    let r = reference();
    let ep = &r["full_episode"];
    let mut env = Pendulum::new(1).unwrap();
    env.reset(5, &mut [0.0; 3]);
    env.set_state(0, [f(&ep["initial_state"][0]), f(&ep["initial_state"][1])]);
    let mut out = StepBatch::default();
    let mut ret = 0.0f64;
    let mut state = env.state(0);
    for t in 1..=200 {
        let (next, reward) = pendulum_step(state, 0.0);
        state = next;
        ret += reward;
        env.step(&[0.0], &mut out).unwrap();
        assert_eq!(out.truncated[0], t == 200, "truncated exactly at step 200");
        assert!(!out.terminated[0]);
        if t < 200 {
            assert_eq!(env.state(0), state);
        }
    }
    // 200 chained steps: ulp differences grow but stay far below any physical scale.
    assert!((ret - f(&ep["return"])).abs() < 1e-9, "return {ret}");
    let final_obs: Vec<f32> = ep["final_obs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| f(v) as f32)
        .collect();
    for (got, want) in out.next_obs.iter().zip(&final_obs) {
        assert!(
            (got - want).abs() < 1e-5,
            "final obs {got} vs {want}: next_obs holds the final observation"
        );
    }
    assert_ne!(
        out.obs, out.next_obs,
        "obs holds the new episode's first observation"
    );
}

#[test]
fn hand_computed_step() {
    // theta = 1, thetadot = 0.5, u = 1.5 (all terms active, no clipping).
    let (next, reward) = pendulum_step([1.0, 0.5], 1.5);
    let thdot = 0.5 + (15.0 * 1.0f64.sin() + 3.0 * 1.5) * 0.05;
    assert!((next[1] - thdot).abs() < 1e-15);
    assert!((next[0] - (1.0 + thdot * 0.05)).abs() < 1e-15);
    assert!((reward + (1.0 + 0.1 * 0.25 + 0.001 * 2.25)).abs() < 1e-15);
    // Torque and speed are clipped; angles are normalised to [-pi, pi).
    let (clipped, r) = pendulum_step([0.0, 7.9], 10.0);
    assert_eq!(clipped[1], 8.0);
    assert!((r + (0.1 * 7.9 * 7.9 + 0.004)).abs() < 1e-12);
    assert!((angle_normalize(3.0 * std::f64::consts::PI) + std::f64::consts::PI).abs() < 1e-12);
    assert!((angle_normalize(-0.5) + 0.5).abs() < 1e-15);
}

#[test]
fn resets_are_seeded_and_in_range() {
    let mut a = Pendulum::new(4).unwrap();
    let mut b = Pendulum::new(4).unwrap();
    let (mut oa, mut ob) = ([0.0; 12], [0.0; 12]);
    a.reset(3, &mut oa);
    b.reset(3, &mut ob);
    assert_eq!(oa, ob);
    for i in 0..4 {
        let [th, thdot] = a.state(i);
        assert!((-std::f64::consts::PI..=std::f64::consts::PI).contains(&th));
        assert!((-1.0..=1.0).contains(&thdot));
    }
    assert_ne!(a.state(0), a.state(1), "envs get different streams");
    let mut out = StepBatch::default();
    assert!(a.step(&[0.0; 3], &mut out).is_err());
    assert!(a.step(&[f32::NAN, 0.0, 0.0, 0.0], &mut out).is_err());
}
