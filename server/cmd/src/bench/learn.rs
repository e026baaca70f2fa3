//! `ts2c bench learn`: SAC and ensemble updates, ensemble inference, on synthetic batches.

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ts2c_core::{Batch, EnsembleConfig, EnsembleValues, NextAction, QEnsemble, Sac, SacConfig};

use super::{Figure, percentile, rate};

fn random_batch(rng: &mut ChaCha8Rng, size: usize, obs_dim: usize, act_dim: usize) -> Batch<f32> {
    let mut b = Batch::zeros(size, obs_dim, act_dim);
    for v in b.obs.iter_mut().chain(b.next_obs.iter_mut()) {
        *v = rng.random_range(-1.0..1.0);
    }
    for v in b.action.iter_mut() {
        *v = rng.random_range(-1.0..1.0);
    }
    for v in b.reward.iter_mut() {
        *v = rng.random_range(-1.0..1.0);
    }
    for (i, v) in b.takeover_next.iter_mut().enumerate() {
        *v = if i % 20 == 0 { 1.0 } else { 0.0 };
    }
    b
}

/// Default SAC updates per second on a synthetic batch of 256.
pub(crate) fn sac_update_rate(
    rng: &mut ChaCha8Rng,
    obs_dim: usize,
    act_dim: usize,
    budget: Duration,
) -> anyhow::Result<f64> {
    let mut sac: Sac<f32> = Sac::new(obs_dim, act_dim, SacConfig::default(), 0)?;
    let batch = random_batch(rng, 256, obs_dim, act_dim);
    rate(budget, || {
        sac.update(&batch)?;
        Ok(())
    })
}

pub(crate) fn run(threads: usize, budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut out = Vec::new();
    for (name, obs_dim, act_dim) in [
        ("sac_update_obs259", 259, 2),
        ("sac_update_pendulum", 3, 1),
        ("sac_update_hopper", 11, 3),
        ("sac_update_walker2d", 17, 6),
    ] {
        let value = sac_update_rate(&mut rng, obs_dim, act_dim, budget)?;
        out.push(Figure {
            bench: name.into(),
            value,
            unit: "updates/s",
            threads,
        });
    }
    let mut ens: QEnsemble<f32> = QEnsemble::new(259, 2, EnsembleConfig::default(), 0)?;
    let batch = random_batch(&mut rng, 256, 259, 2);
    let teacher_actions = batch.action.clone();
    let value = rate(budget, || {
        let mut teacher = |_: &[f32], _: usize, a: &mut [f32]| a.copy_from_slice(&teacher_actions);
        ens.update(&batch, NextAction::Teacher(&mut teacher))?;
        Ok(())
    })?;
    out.push(Figure {
        bench: "ensemble10_update_obs259".into(),
        value,
        unit: "updates/s",
        threads,
    });

    let query = random_batch(&mut rng, 16, 259, 2);
    let mut values = EnsembleValues::default();
    let mut lat = Vec::new();
    let start = Instant::now();
    for i in 0.. {
        let t = Instant::now();
        ens.evaluate(&query.obs, &query.action, 16, &mut values)?;
        if i >= 20 {
            lat.push(t.elapsed().as_secs_f64() * 1e6);
        }
        if start.elapsed() > budget && lat.len() >= 100 {
            break;
        }
    }
    lat.sort_by(f64::total_cmp);
    out.push(Figure {
        bench: "ensemble10_eval16_p50_us".into(),
        value: percentile(&lat, 0.5),
        unit: "us",
        threads,
    });
    out.push(Figure {
        bench: "ensemble10_eval16_p99_us".into(),
        value: percentile(&lat, 0.99),
        unit: "us",
        threads,
    });
    Ok(out)
}
