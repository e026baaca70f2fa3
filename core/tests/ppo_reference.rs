//! PPO's loss, gradients and one optimiser step against torch on fixed weights
//! and a fixed minibatch: `data/ppo-reference.json`, produced by
//! `data/make_ppo_reference.py` (Stable-Baselines3's PPO.train formulas in
//! float64, its gradients checked there by finite differences).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::Value;
use ts2c_core::ppo::{Ppo, PpoConfig, PpoMinibatch};
use ts2c_core::{AdamConfig, Mlp, MlpShape, PolicyConfig, SquashedGaussian};

fn reference() -> Value {
    serde_json::from_str(include_str!("data/ppo-reference.json")).expect("reference json")
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn close(name: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{name}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol, "{name}[{i}]: {g} vs {w}");
    }
}

fn ppo(r: &Value) -> (Ppo<f64>, MlpShape, MlpShape) {
    let c = &r["config"];
    let hidden: Vec<usize> = floats(&c["hidden"]).iter().map(|&h| h as usize).collect();
    let actor_shape = MlpShape::new(3, &hidden, 4).unwrap();
    let value_shape = MlpShape::new(3, &hidden, 1).unwrap();
    let actor_net = Mlp::from_params(
        actor_shape.clone(),
        actor_shape.from_torch_layout(&floats(&r["actor"])),
    )
    .unwrap();
    let value = Mlp::from_params(
        value_shape.clone(),
        value_shape.from_torch_layout(&floats(&r["value"])),
    )
    .unwrap();
    let config = PpoConfig {
        hidden,
        clip_range: c["clip_range"].as_f64().unwrap(),
        clip_range_vf: c["clip_range_vf"].as_f64(),
        ent_coef: c["ent_coef"].as_f64().unwrap(),
        vf_coef: c["vf_coef"].as_f64().unwrap(),
        max_grad_norm: c["max_grad_norm"].as_f64().unwrap(),
        adam: AdamConfig {
            lr: c["lr"].as_f64().unwrap(),
            ..AdamConfig::default()
        },
        ..PpoConfig::default()
    };
    let actor = SquashedGaussian::from_net(actor_net, PolicyConfig::default()).unwrap();
    let learner = Ppo::from_parts(actor, value, config, ChaCha8Rng::seed_from_u64(0));
    (learner, actor_shape, value_shape)
}

#[test]
fn loss_gradients_and_step_match_torch() {
    let r = reference();
    let b = &r["batch"];
    let (obs, pre_tanh) = (floats(&b["obs"]), floats(&b["pre_tanh"]));
    let (old_log_prob, advantages) = (floats(&b["old_log_prob"]), floats(&b["advantages"]));
    let (returns, old_values) = (floats(&b["returns"]), floats(&b["old_values"]));
    let mb = PpoMinibatch {
        size: advantages.len(),
        obs: &obs,
        pre_tanh: &pre_tanh,
        old_log_prob: &old_log_prob,
        advantages: &advantages,
        returns: &returns,
        old_values: &old_values,
    };
    let (mut learner, actor_shape, value_shape) = ppo(&r);
    let loss = learner.loss_and_grads(&mb).unwrap();
    let want = &r["loss"];
    for (name, got) in [
        ("policy_loss", loss.policy_loss),
        ("value_loss", loss.value_loss),
        ("entropy_loss", loss.entropy_loss),
        ("loss", loss.loss),
        ("clip_fraction", loss.clip_fraction),
        ("approx_kl", loss.approx_kl),
    ] {
        close(name, &[got], &[want[name].as_f64().unwrap()], 1e-12);
    }
    close(
        "actor_grad",
        &actor_shape.to_torch_layout(learner.actor_grads()),
        &floats(&r["actor_grad"]),
        1e-12,
    );
    close(
        "value_grad",
        &value_shape.to_torch_layout(learner.value_grads()),
        &floats(&r["value_grad"]),
        1e-12,
    );
    close(
        "grad_norm",
        &[loss.grad_norm],
        &[r["grad_norm"].as_f64().unwrap()],
        1e-12,
    );
    let (mut stepped, _, _) = ppo(&r);
    stepped.step(&mb).unwrap();
    close(
        "actor_after_step",
        &actor_shape.to_torch_layout(stepped.actor.net.params()),
        &floats(&r["actor_after_step"]),
        1e-12,
    );
    close(
        "value_after_step",
        &value_shape.to_torch_layout(stepped.value.params()),
        &floats(&r["value_after_step"]),
        1e-12,
    );
}
