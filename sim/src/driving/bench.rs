//! Speed benchmark of the driving env: steps per second on one core and reset time.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::env::{DrivingConfig, DrivingEnv};
use super::obs::OBS_DIM;
use crate::env::{BatchedEnv, StepBatch};
use crate::error::Result;

/// What [`bench()`] measured.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BenchReport {
    /// Env steps per second (one env, one thread, random actions, auto-resets included).
    pub driving_steps_per_s: f64,
    /// Mean time to build a scene and write its first observation (ms).
    pub driving_reset_ms: f64,
    /// Steps timed.
    pub steps: usize,
    /// Episodes that ended (and reset) during the timed steps.
    pub resets: usize,
    /// Observation size.
    pub obs_dim: usize,
}

/// Times `steps` random-action steps of one env with `cfg` (resets included), then
/// `resets` scene resets over the config's seeds.
///
/// # Errors
/// What [`DrivingEnv::new`] or a step returns.
pub fn bench(cfg: &DrivingConfig, steps: usize, resets: usize, seed: u64) -> Result<BenchReport> {
    let mut env = DrivingEnv::new(1, cfg.clone())?;
    let mut obs = vec![0.0; OBS_DIM];
    env.reset(seed, &mut obs);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = StepBatch::default();
    let mut action = [0.0f32; 2];
    let mut ended = 0;
    let t = Instant::now();
    for _ in 0..steps {
        // Random steering, mostly forward throttle, so episodes cover the road.
        action[0] = rng.random_range(-1.0..1.0);
        action[1] = rng.random_range(-0.3..1.0);
        env.step(&action, &mut out)?;
        ended += usize::from(out.terminated[0] || out.truncated[0]);
    }
    let step_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let span = cfg.seeds.end - cfg.seeds.start;
    for k in 0..resets {
        let s = cfg.seeds.start + k as u64 % span.max(1);
        env.reset_scene(0, s, &mut obs)?;
    }
    let reset_s = t.elapsed().as_secs_f64();
    Ok(BenchReport {
        driving_steps_per_s: steps as f64 / step_s.max(1e-9),
        driving_reset_ms: 1e3 * reset_s / resets.max(1) as f64,
        steps,
        resets: ended,
        obs_dim: OBS_DIM,
    })
}
