//! EGPO's student checked numerically: the conservative critic loss against a
//! hand computation, both losses' gradients against central finite
//! differences, and the cost critics' target after one update.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use ts2c_core::{Batch, EgpoConfig, Mlp, MlpCache, Sac, SacConfig};

const OBS: usize = 3;
const ACT: usize = 2;
const B: usize = 6;

fn student() -> Sac<f64> {
    let config = SacConfig {
        hidden: vec![8, 8],
        egpo: Some(EgpoConfig::default()),
        ..SacConfig::default()
    };
    let mut sac = Sac::new(OBS, ACT, config, 7).expect("student");
    sac.egpo.as_mut().expect("egpo terms").pid.lambda = 0.7;
    sac
}

fn batch() -> Batch<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut b = Batch::zeros(B, OBS, ACT);
    let mut normal = |v: &mut Vec<f64>, scale: f64| {
        for x in v.iter_mut() {
            let z: f64 = StandardNormal.sample(&mut rng);
            *x = (scale * z).tanh();
        }
    };
    normal(&mut b.obs, 1.0);
    normal(&mut b.next_obs, 1.0);
    normal(&mut b.action, 0.8);
    normal(&mut b.student_action, 0.8);
    normal(&mut b.reward, 1.0);
    b.takeover = vec![1.0, 0.0, 1.0, 1.0, 0.0, 0.0];
    b.takeover_start = vec![1.0, 0.0, 0.0, 1.0, 0.0, 0.0];
    b.terminated = vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
    b
}

fn noise(seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..B * ACT)
        .map(|_| StandardNormal.sample(&mut rng))
        .collect()
}

fn q(net: &Mlp<f64>, obs: &[f64], act: &[f64]) -> Vec<f64> {
    let input: Vec<f64> = (0..B)
        .flat_map(|r| {
            obs[r * OBS..(r + 1) * OBS]
                .iter()
                .chain(&act[r * ACT..(r + 1) * ACT])
                .copied()
        })
        .collect();
    net.forward(&input, B, &mut MlpCache::default()).to_vec()
}

/// Both critics' EGPO loss `sum_k 0.5 mse_k - beta gap_k`, from the step's figures.
fn critic_objective(sac: &mut Sac<f64>, batch: &Batch<f64>, noise_next: &[f64]) -> f64 {
    let step = sac.critic_loss_at(batch, noise_next).expect("critic step");
    step.loss - 2.0 * 3.0 * step.conservative_gap
}

#[test]
fn the_conservative_critic_loss_matches_a_hand_computation() {
    let (mut sac, batch, noise_next) = (student(), batch(), noise(11));
    let step = sac
        .critic_loss_at(&batch, &noise_next)
        .expect("critic step");
    let mut by_hand = 0.0;
    for c in &sac.critics {
        let (q_b, q_s) = (
            q(&c.net, &batch.obs, &batch.action),
            q(&c.net, &batch.obs, &batch.student_action),
        );
        let mse = (0..B).map(|i| (q_b[i] - step.y[i]).powi(2)).sum::<f64>() / B as f64;
        let gap = (0..B)
            .map(|i| batch.takeover[i] * (q_b[i] - q_s[i]))
            .sum::<f64>()
            / B as f64;
        by_hand += 0.5 * mse - 3.0 * gap;
    }
    let computed = critic_objective(&mut sac, &batch, &noise_next);
    assert!(
        (computed - by_hand).abs() < 1e-12,
        "{computed} vs {by_hand}"
    );
    assert!(step.conservative_gap != 0.0);
}

#[test]
fn the_conservative_critic_gradient_matches_finite_differences() {
    let (mut sac, batch, noise_next) = (student(), batch(), noise(11));
    sac.critic_loss_at(&batch, &noise_next)
        .expect("critic step");
    let analytic = sac.critics[0].grads().to_vec();
    let h = 1e-6;
    for p in (0..analytic.len()).step_by(5) {
        let at = |sac: &mut Sac<f64>, d: f64| {
            let mut s = sac.clone();
            s.critics[0].net.params_mut()[p] += d;
            critic_objective(&mut s, &batch, &noise_next)
        };
        let fd = (at(&mut sac, h) - at(&mut sac, -h)) / (2.0 * h);
        assert!(
            (fd - analytic[p]).abs() < 1e-6 * (1.0 + fd.abs()),
            "param {p}: fd {fd} vs analytic {}",
            analytic[p]
        );
    }
}

#[test]
fn the_actor_gradient_with_the_cost_term_matches_finite_differences() {
    let (mut sac, batch, noise_pi) = (student(), batch(), noise(13));
    let loss = sac.actor_loss_at(&batch, &noise_pi).expect("actor step");
    let analytic = sac.actor_grads().to_vec();
    // The loss by hand: (alpha log pi - min Q + lambda min Qc) / (1 + lambda).
    let mut cache = ts2c_core::PolicyCache::default();
    sac.actor
        .sample_with_noise(&batch.obs, B, &noise_pi, &mut cache);
    let min2 = |nets: [&Mlp<f64>; 2]| -> Vec<f64> {
        let (a, b) = (
            q(nets[0], &batch.obs, cache.action()),
            q(nets[1], &batch.obs, cache.action()),
        );
        a.iter().zip(&b).map(|(x, y)| x.min(*y)).collect()
    };
    let min_q = min2([&sac.critics[0].net, &sac.critics[1].net]);
    let egpo = sac.egpo.as_ref().expect("egpo terms");
    let min_qc = min2([&egpo.cost_critics[0].net, &egpo.cost_critics[1].net]);
    let (alpha, lambda) = (sac.alpha(), 0.7);
    let by_hand = (0..B)
        .map(|i| (alpha * cache.log_prob()[i] - min_q[i] + lambda * min_qc[i]) / (1.0 + lambda))
        .sum::<f64>()
        / B as f64;
    assert!((loss - by_hand).abs() < 1e-12, "{loss} vs {by_hand}");
    let h = 1e-6;
    for p in (0..analytic.len()).step_by(7) {
        let at = |d: f64| {
            let mut s = sac.clone();
            s.actor.net.params_mut()[p] += d;
            s.actor_loss_at(&batch, &noise_pi).expect("actor step")
        };
        let fd = (at(h) - at(-h)) / (2.0 * h);
        assert!(
            (fd - analytic[p]).abs() < 1e-6 * (1.0 + fd.abs()),
            "param {p}: fd {fd} vs analytic {}",
            analytic[p]
        );
    }
}

#[test]
fn the_cost_critics_learn_the_takeover_starts() {
    let (mut sac, batch) = (student(), batch());
    let (noise_pi, noise_next) = (noise(13), noise(11));
    let before = sac.clone();
    let stats = sac
        .update_with_noise(&batch, &noise_pi, &noise_next)
        .expect("update");
    // yc = takeover_start + gamma (1 - d) min Qc_target(s', a'), a' from the actor before the step.
    let mut cache = ts2c_core::PolicyCache::default();
    before
        .actor
        .sample_with_noise(&batch.next_obs, B, &noise_next, &mut cache);
    let egpo = before.egpo.as_ref().expect("egpo terms");
    let (t1, t2) = (
        q(
            &egpo.cost_critics[0].target,
            &batch.next_obs,
            cache.action(),
        ),
        q(
            &egpo.cost_critics[1].target,
            &batch.next_obs,
            cache.action(),
        ),
    );
    let yc: Vec<f64> = (0..B)
        .map(|i| batch.takeover_start[i] + (1.0 - batch.terminated[i]) * 0.99 * t1[i].min(t2[i]))
        .collect();
    let mse = |net: &Mlp<f64>| {
        let qc = q(net, &batch.obs, &batch.action);
        (0..B).map(|i| (qc[i] - yc[i]).powi(2)).sum::<f64>() / B as f64
    };
    let by_hand = 0.5 * (mse(&egpo.cost_critics[0].net) + mse(&egpo.cost_critics[1].net));
    assert!(
        (stats.cost_critic_loss - by_hand).abs() < 1e-12,
        "{} vs {by_hand}",
        stats.cost_critic_loss
    );
    assert_eq!(stats.lambda, 0.7);
    let after = sac.egpo.as_ref().expect("egpo terms");
    assert_ne!(
        after.cost_critics[0].net.params(),
        egpo.cost_critics[0].net.params(),
        "the cost critics took a step"
    );
}

#[test]
fn a_checkpoint_keeps_the_cost_critics_and_the_multiplier() {
    let (mut sac, batch) = (student(), batch());
    sac.update_with_noise(&batch, &noise(13), &noise(11))
        .expect("update");
    sac.observe_episode_takeovers(30.0);
    let mut ck = ts2c_core::Checkpoint::default();
    sac.save_into(&mut ck, "student");
    let mut restored = Sac::<f64>::new(OBS, ACT, sac.config.clone(), 99).expect("student");
    restored.restore_from(&ck, "student").expect("restore");
    let (a, b) = (
        sac.egpo.as_ref().expect("egpo"),
        restored.egpo.as_ref().expect("egpo"),
    );
    assert_eq!(a.pid, b.pid);
    assert_eq!(
        a.cost_critics[1].target.params(),
        b.cost_critics[1].target.params()
    );
}
