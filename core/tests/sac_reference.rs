//! One SAC update against Stable-Baselines3 / torch ground truth (float64).
//!
//! `data/sac-reference.json` was produced by `data/make_reference.py`
//! (gymnasium/SB3/torch); `data/README.md` gives every convention.

use rand::SeedableRng;
use serde_json::Value;
use ts2c_core::{Batch, Mlp, MlpShape, PolicyConfig, Sac, SacConfig, SquashedGaussian};

const TOL: f64 = 1e-9;

fn reference() -> Value {
    serde_json::from_str(include_str!("data/sac-reference.json")).expect("reference json")
}

fn flat(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(items) => items.iter().flat_map(flat).collect(),
        Value::Number(n) => vec![n.as_f64().expect("number")],
        other => panic!("not numeric: {other}"),
    }
}

/// Flat parameters of torch module `net` (keys `net.layer.weight|bias` in
/// `section`) in our layout: per layer weight [out, in] then bias.
fn params(section: &Value, net: &str, layers: &[&str]) -> Vec<f64> {
    layers
        .iter()
        .flat_map(|l| {
            let mut p = flat(&section[format!("{net}.{l}.weight")]);
            p.extend(flat(&section[format!("{net}.{l}.bias")]));
            p
        })
        .collect()
}

/// The actor's mean and log_std heads stacked into one output layer.
fn actor_params(section: &Value) -> Vec<f64> {
    let mut p = params(section, "actor", &["l1", "l2"]);
    for part in ["weight", "bias"] {
        p.extend(flat(&section[format!("actor.mean.{part}")]));
        p.extend(flat(&section[format!("actor.log_std.{part}")]));
    }
    p
}

fn critic_params(section: &Value, net: &str) -> Vec<f64> {
    params(section, net, &["l1", "l2", "l3"])
}

/// Compares flat parameters (ours, converted to PyTorch's layout) with the reference.
fn assert_net_close(what: &str, shape: &MlpShape, ours: &[f64], want: &[f64], tol: f64) {
    assert_close(what, &shape.to_torch_layout(ours), want, tol);
}

fn critic_shape() -> MlpShape {
    MlpShape::new(5, &[4, 4], 1).unwrap()
}

fn actor_shape() -> MlpShape {
    MlpShape::new(3, &[4, 4], 4).unwrap()
}

fn assert_close(what: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol,
            "{what}[{i}]: got {g}, want {w} (diff {})",
            (g - w).abs()
        );
    }
}

fn setup(lambda: f64) -> (Value, Sac<f64>, Batch<f64>) {
    let r = reference();
    let cfg = &r["config"];
    let config = SacConfig {
        hidden: vec![4, 4],
        gamma: cfg["gamma"].as_f64().unwrap(),
        tau: cfg["tau"].as_f64().unwrap(),
        batch_size: 5,
        actor_lr: 1e-4,
        critic_lr: 1e-4,
        alpha_lr: 1e-4,
        target_entropy: Some(cfg["target_entropy"].as_f64().unwrap()),
        intervention_penalty: lambda,
        ..SacConfig::default()
    };
    let w = &r["weights"];
    let (actor_shape, critic_shape) = (actor_shape(), critic_shape());
    let actor = SquashedGaussian::from_net(
        Mlp::from_params(
            actor_shape.clone(),
            actor_shape.from_torch_layout(&actor_params(w)),
        )
        .unwrap(),
        PolicyConfig::default(),
    )
    .unwrap();
    let net = |name: &str| {
        Mlp::from_params(
            critic_shape.clone(),
            critic_shape.from_torch_layout(&critic_params(w, name)),
        )
        .unwrap()
    };
    let critics = [
        Sac::critic(net("critic1"), net("target1"), &config),
        Sac::critic(net("critic2"), net("target2"), &config),
    ];
    let log_alpha = cfg["log_alpha"].as_f64().unwrap();
    let sac = Sac::from_parts(
        actor,
        critics,
        log_alpha,
        config,
        rand_chacha::ChaCha8Rng::seed_from_u64(0),
    );
    let b = &r["batch"];
    let batch = Batch {
        size: 5,
        obs_dim: 3,
        act_dim: 2,
        obs: flat(&b["obs"]),
        action: flat(&b["action"]),
        next_teacher_action: vec![0.0; 10],
        reward: flat(&b["reward"]),
        cost: vec![0.0; 5],
        next_obs: flat(&b["next_obs"]),
        terminated: flat(&b["done"]),
        takeover_next: flat(&b["takeover_next"]),
        student_action: vec![0.0; 10],
        takeover: vec![0.0; 5],
        takeover_start: vec![0.0; 5],
    };
    (r, sac, batch)
}

#[test]
fn critic_target_loss_and_gradients_match_sb3() {
    let (r, mut sac, batch) = setup(0.0);
    let step = sac
        .critic_loss_at(&batch, &flat(&r["batch"]["eps_next"]))
        .unwrap();
    assert_close("y", &step.y, &flat(&r["target"]["y"]), TOL);
    assert!((step.loss - r["critic"]["critic_loss"].as_f64().unwrap()).abs() < TOL);
    let grads = &r["critic"]["critic_loss_grad"];
    assert_net_close(
        "critic1 grad",
        &critic_shape(),
        sac.critics[0].grads(),
        &critic_params(grads, "critic1"),
        TOL,
    );
    assert_net_close(
        "critic2 grad",
        &critic_shape(),
        sac.critics[1].grads(),
        &critic_params(grads, "critic2"),
        TOL,
    );
}

#[test]
fn penalised_target_matches_reference() {
    let (r, mut sac, batch) = setup(1.0);
    let step = sac
        .critic_loss_at(&batch, &flat(&r["batch"]["eps_next"]))
        .unwrap();
    assert_close("y_penalty", &step.y, &flat(&r["target"]["y_penalty"]), TOL);
    assert!((step.loss - r["critic"]["critic_loss_penalty"].as_f64().unwrap()).abs() < TOL);
}

#[test]
fn actor_loss_and_gradient_match_sb3() {
    let (r, mut sac, batch) = setup(0.0);
    let loss = sac
        .actor_loss_at(&batch, &flat(&r["batch"]["eps_pi"]))
        .unwrap();
    assert!(
        (loss - r["actor"]["actor_loss"].as_f64().unwrap()).abs() < TOL,
        "actor loss {loss}"
    );
    assert_net_close(
        "actor grad",
        &actor_shape(),
        sac.actor_grads(),
        &actor_params(&r["actor"]["actor_loss_grad"]),
        TOL,
    );
}

#[test]
fn full_update_matches_sb3_train_step() {
    let (r, mut sac, batch) = setup(0.0);
    let stats = sac
        .update_with_noise(
            &batch,
            &flat(&r["batch"]["eps_pi"]),
            &flat(&r["batch"]["eps_next"]),
        )
        .unwrap();
    let seq = &r["sb3_sequential"];
    assert!((stats.critic_loss - r["critic"]["critic_loss"].as_f64().unwrap()).abs() < TOL);
    assert!((stats.alpha_loss - r["alpha"]["alpha_loss"].as_f64().unwrap()).abs() < TOL);
    assert!((stats.actor_loss - seq["actor_loss"].as_f64().unwrap()).abs() < TOL);
    assert!((sac.log_alpha - seq["log_alpha_after_adam"].as_f64().unwrap()).abs() < TOL);
    assert_net_close(
        "critic1 after adam",
        &critic_shape(),
        sac.critics[0].net.params(),
        &critic_params(&seq["critic1_after_adam"], "critic1"),
        TOL,
    );
    assert_net_close(
        "critic2 after adam",
        &critic_shape(),
        sac.critics[1].net.params(),
        &critic_params(&seq["critic2_after_adam"], "critic2"),
        TOL,
    );
    assert_net_close(
        "actor after adam",
        &actor_shape(),
        sac.actor.net.params(),
        &actor_params(&seq["actor_after_adam"]),
        TOL,
    );
    assert_net_close(
        "target1 after polyak",
        &critic_shape(),
        sac.critics[0].target.params(),
        &critic_params(&seq["target1_after_polyak"], "target1"),
        TOL,
    );
    assert_net_close(
        "target2 after polyak",
        &critic_shape(),
        sac.critics[1].target.params(),
        &critic_params(&seq["target2_after_polyak"], "target2"),
        TOL,
    );
}

#[test]
fn polyak_and_adam_match_torch() {
    let (r, _, _) = setup(0.0);
    let w = &r["weights"];
    let mut target = critic_params(w, "target1");
    ts2c_core::sac::polyak_update(&mut target, &critic_params(w, "critic1"), 0.005);
    assert_close(
        "polyak",
        &target,
        &critic_params(&r["polyak_target1"]["weights"], "target1"),
        1e-15,
    );
    let mut p = critic_params(w, "critic1");
    let g = critic_params(&r["critic"]["critic_loss_grad"], "critic1");
    let mut adam = ts2c_core::Adam::new(ts2c_core::AdamConfig::default(), p.len());
    adam.step(&mut p, &g);
    assert_close(
        "adam",
        &p,
        &critic_params(&r["adam_critic1"]["weights"], "critic1"),
        1e-15,
    );
}
