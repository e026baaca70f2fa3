//! Evaluation of a teacher or a policy over a range of scene seeds, one episode each.

use std::ops::Range;

use super::env::{DrivingConfig, DrivingEnv};
use super::obs::OBS_DIM;
use super::scene::Scene;
use super::teacher::{RuleTeacher, Teacher};
use crate::env::{BatchedEnv, StepBatch};
use crate::error::Result;

/// Episode statistics over the evaluated seeds (rates are shares of episodes).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalSummary {
    /// Number of episodes (one per seed).
    pub episodes: usize,
    /// Mean undiscounted episode reward.
    pub mean_reward: f64,
    /// Population std of the episode reward.
    pub std_reward: f64,
    /// Share of episodes that reached the destination.
    pub success_rate: f64,
    /// Mean summed cost per episode.
    pub mean_cost: f64,
    /// Share of episodes with at least one crash (vehicle or object).
    pub crash_rate: f64,
    /// Share of episodes that ended off the road.
    pub out_of_road_rate: f64,
    /// Mean episode length (steps).
    pub mean_length: f64,
    /// Mean route completion at the episode's end, in `[0, 1]`.
    pub mean_route_completion: f64,
}

/// Runs one episode per seed of `seeds` (at `cfg.horizon`), acting with
/// `policy(scene, obs, action)`, and summarises them.
///
/// `on_episode_start` is called before each episode (reset a stateful policy there).
///
/// # Errors
/// [`crate::Error::InvalidConfig`] for a bad config, [`crate::Error::MapGeneration`] for a seed
/// without a map, or what a step returns.
pub fn evaluate<P, R>(
    cfg: &DrivingConfig,
    seeds: Range<u64>,
    mut policy: P,
    mut on_episode_start: R,
) -> Result<EvalSummary>
where
    P: FnMut(&Scene, &[f32], &mut [f32]),
    R: FnMut(),
{
    let mut env = DrivingEnv::new(
        1,
        DrivingConfig {
            seeds: seeds.clone(),
            ..cfg.clone()
        },
    )?;
    let mut obs = vec![0.0; OBS_DIM];
    env.reset(seeds.start, &mut obs);
    let mut out = StepBatch::default();
    let mut action = [0.0f32; 2];
    let (mut rewards, mut costs, mut lengths, mut completion) = (Vec::new(), 0.0, 0.0, 0.0);
    let (mut successes, mut crashes, mut off_road) = (0usize, 0usize, 0usize);
    for seed in seeds {
        env.reset_scene(0, seed, &mut obs)?;
        on_episode_start();
        let (mut ret, mut crashed) = (0.0f64, false);
        loop {
            policy(env.scene(0), &obs, &mut action);
            env.step(&action, &mut out)?;
            let info = *env.last_info(0);
            ret += f64::from(info.reward);
            costs += f64::from(info.cost);
            crashed |= info.crash_vehicle || info.crash_object;
            if out.terminated[0] || out.truncated[0] {
                successes += usize::from(info.arrive_dest);
                off_road += usize::from(info.out_of_road);
                lengths += f64::from(info.steps);
                completion += f64::from(info.route_completion);
                break;
            }
            obs.copy_from_slice(&out.obs);
        }
        crashes += usize::from(crashed);
        rewards.push(ret);
    }
    let n = rewards.len().max(1) as f64;
    let mean = rewards.iter().sum::<f64>() / n;
    let var = rewards.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
    Ok(EvalSummary {
        episodes: rewards.len(),
        mean_reward: mean,
        std_reward: var.sqrt(),
        success_rate: successes as f64 / n,
        mean_cost: costs / n,
        crash_rate: crashes as f64 / n,
        out_of_road_rate: off_road as f64 / n,
        mean_length: lengths / n,
        mean_route_completion: completion / n,
    })
}

/// [`evaluate`] with the built-in teacher called `name` (e.g. `rule-low`).
///
/// # Errors
/// [`crate::Error::UnknownTeacher`] for an unknown name, else as [`evaluate`].
pub fn evaluate_teacher(cfg: &DrivingConfig, seeds: Range<u64>, name: &str) -> Result<EvalSummary> {
    let teacher = std::cell::RefCell::new(RuleTeacher::named(name)?);
    evaluate(
        cfg,
        seeds,
        |scene, _, a| teacher.borrow_mut().act(scene, a),
        || teacher.borrow_mut().reset(),
    )
}
