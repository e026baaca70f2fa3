//! [`DrivingEnv`]: N driving scenes behind [`BatchedEnv`], with MetaDrive's reward,
//! cost and termination, and a per-env [`DrivingInfo`].

use std::ops::Range;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::map::{Map, MapConfig};
use super::obs::{self, OBS_DIM};
use super::scene::{Lidar, Scene, TrafficConfig, VehicleConfig};
use crate::env::{BatchedEnv, BoxSpace, StepBatch, check_actions};
use crate::error::{Error, Result};

/// Reward and cost weights (MetaDrive's defaults).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct RewardConfig {
    /// Reward per metre of progress along the route (1/m). Default 1.0.
    pub driving: f32,
    /// Reward per step at top speed, scaled by speed / top speed. Default 0.1.
    pub speed: f32,
    /// Reward of the arrival step (replaces the shaped terms, as in MetaDrive). Default 20.
    pub success: f32,
    /// Penalty of a crash (vehicle or object; replaces the shaped terms). Default 5.
    pub crash_penalty: f32,
    /// Penalty of leaving the road (replaces the shaped terms). Default 5.
    pub out_of_road_penalty: f32,
    /// Cost of a crash. Default 1.
    pub crash_cost: f32,
    /// Cost of leaving the road. Default 1.
    pub out_of_road_cost: f32,
    /// Charge the crash penalty and cost on every step in contact (MetaDrive's
    /// accounting) instead of once when a contact begins (design rule: "1 on each crash
    /// event"). Default false: a car that cannot back out of a contact would
    /// otherwise pay for it until the horizon.
    pub crash_every_step: bool,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            driving: 1.0,
            speed: 0.1,
            success: 20.0,
            crash_penalty: 5.0,
            out_of_road_penalty: 5.0,
            crash_cost: 1.0,
            out_of_road_cost: 1.0,
            crash_every_step: false,
        }
    }
}

/// Everything that defines the driving task.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct DrivingConfig {
    /// Scene seeds episodes draw from. Default `0..100` (the training seeds; test seeds are `100..150`).
    pub seeds: Range<u64>,
    /// Steps before truncation. Default 1000 (the test horizon, and [`super::TRAINING_HORIZON`]).
    pub horizon: u32,
    /// Physics substeps per 0.1 s step. Default 2.
    pub substeps: usize,
    /// How far a corner of the ego's body may pass a road edge before it is out of the road (m). Default 0.
    pub out_of_road_margin: f32,
    /// Map generation.
    pub map: MapConfig,
    /// Traffic and obstacles.
    pub traffic: TrafficConfig,
    /// The ego's vehicle model.
    pub vehicle: VehicleConfig,
    /// Reward and cost.
    pub reward: RewardConfig,
}

impl Default for DrivingConfig {
    fn default() -> Self {
        Self {
            seeds: 0..100,
            horizon: 1000,
            substeps: 2,
            out_of_road_margin: 0.0,
            map: MapConfig::default(),
            traffic: TrafficConfig::default(),
            vehicle: VehicleConfig::default(),
            reward: RewardConfig::default(),
        }
    }
}

impl DrivingConfig {
    /// The training setting: seeds `0..100`, horizon [`super::TRAINING_HORIZON`].
    pub fn training() -> Self {
        Self {
            seeds: super::TRAIN_SEEDS,
            horizon: super::TRAINING_HORIZON,
            ..Self::default()
        }
    }

    /// The test setting: seeds `100..150`, horizon 1000.
    pub fn test() -> Self {
        Self {
            seeds: super::TEST_SEEDS,
            horizon: 1000,
            ..Self::default()
        }
    }
}

/// Seeds tried after a seed without a valid map before falling back to a straight road.
const FALLBACK_TRIES: u64 = 16;

/// What happened to one env in its last step (MetaDrive's step info).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct DrivingInfo {
    /// The ego touched a traffic car.
    pub crash_vehicle: bool,
    /// The ego touched an obstacle (broken-down car or cone).
    pub crash_object: bool,
    /// A corner of the ego's body left the road (ends the episode).
    pub out_of_road: bool,
    /// The ego reached the destination (ends the episode).
    pub arrive_dest: bool,
    /// Share of the route covered, in `[0, 1]`.
    pub route_completion: f32,
    /// Forward speed (m/s).
    pub speed: f32,
    /// Progress along the route this step (m), the driving term before weighting.
    pub progress: f32,
    /// Step reward.
    pub reward: f32,
    /// Step cost.
    pub cost: f32,
    /// The episode ended in a terminal state (arrival or leaving the road).
    pub terminated: bool,
    /// The episode was cut at the horizon.
    pub truncated: bool,
    /// Steps taken in the episode.
    pub steps: u32,
    /// The scene seed of the episode.
    pub scene_seed: u64,
}

/// N driving scenes stepped together.
pub struct DrivingEnv {
    cfg: DrivingConfig,
    n: usize,
    scenes: Vec<Scene>,
    infos: Vec<DrivingInfo>,
    steps: Vec<u32>,
    /// Whether each env's ego was in contact after its last step (crashes are charged when one begins).
    in_contact: Vec<bool>,
    rngs: Vec<ChaCha8Rng>,
    lidar: Lidar,
    obs_space: BoxSpace,
    act_space: BoxSpace,
}

impl DrivingEnv {
    /// `n` driving envs, not yet reset.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] when `n` is zero, the seed range is empty or a config is out of range.
    pub fn new(n: usize, cfg: DrivingConfig) -> Result<Self> {
        if n == 0 {
            return Err(Error::InvalidConfig(
                "driving batch needs at least one env".into(),
            ));
        }
        if cfg.seeds.is_empty() {
            return Err(Error::InvalidConfig("driving seed range is empty".into()));
        }
        if cfg.substeps == 0 || cfg.horizon == 0 {
            return Err(Error::InvalidConfig(
                "substeps and horizon must be positive".into(),
            ));
        }
        cfg.map.validate()?;
        let (low, high) = obs::bounds();
        Ok(Self {
            cfg,
            n,
            scenes: Vec::new(),
            infos: vec![DrivingInfo::default(); n],
            steps: vec![0; n],
            in_contact: vec![false; n],
            rngs: Vec::new(),
            lidar: Lidar::new(obs::LIDAR.len(), 50.0),
            obs_space: BoxSpace { low, high },
            act_space: BoxSpace::uniform(2, -1.0, 1.0),
        })
    }

    /// The config.
    pub fn config(&self) -> &DrivingConfig {
        &self.cfg
    }

    /// Env `i`'s scene (privileged state for teachers, rendering and tests).
    ///
    /// # Panics
    /// Before the first reset or when `i` is out of range.
    pub fn scene(&self, i: usize) -> &Scene {
        &self.scenes[i]
    }

    /// Env `i`'s scene, mutably (for tests that place objects).
    ///
    /// # Panics
    /// Before the first reset or when `i` is out of range.
    pub fn scene_mut(&mut self, i: usize) -> &mut Scene {
        &mut self.scenes[i]
    }

    /// Env `i`'s info from its last step (the last step of the episode that just ended, when one did).
    pub fn last_info(&self, i: usize) -> &DrivingInfo {
        &self.infos[i]
    }

    /// The lidar (for rendering its beams).
    pub fn lidar(&self) -> &Lidar {
        &self.lidar
    }

    /// Builds the scene of `seed` without an env (for rendering and tools).
    ///
    /// # Errors
    /// [`Error::MapGeneration`] when the seed has no valid map.
    pub fn build_scene(cfg: &DrivingConfig, seed: u64) -> Result<Scene> {
        let map = Map::generate(seed, &cfg.map)?;
        Ok(Scene::build(
            map,
            seed,
            &cfg.traffic,
            &cfg.vehicle,
            cfg.substeps,
        ))
    }

    /// Starts env `i` on scene `seed` (map and traffic both follow from it) and writes its observation.
    ///
    /// # Errors
    /// [`Error::MapGeneration`] when the seed has no valid map; [`Error::NotReset`] before [`BatchedEnv::reset`].
    pub fn reset_scene(&mut self, i: usize, seed: u64, obs: &mut [f32]) -> Result<()> {
        let scene = Self::build_scene(&self.cfg, seed)?;
        self.set_scene(i, scene, obs)
    }

    /// Puts a ready-made scene (e.g. a hand-built test road) into env `i` and writes its observation.
    ///
    /// # Errors
    /// [`Error::NotReset`] before [`BatchedEnv::reset`].
    pub fn set_scene(&mut self, i: usize, scene: Scene, obs: &mut [f32]) -> Result<()> {
        if self.scenes.len() != self.n {
            return Err(Error::NotReset);
        }
        let seed = scene.map.seed;
        self.scenes[i] = scene;
        self.infos[i] = DrivingInfo {
            scene_seed: seed,
            ..DrivingInfo::default()
        };
        self.steps[i] = 0;
        self.in_contact[i] = false;
        obs::write(&self.scenes[i], &self.lidar, &mut obs[..OBS_DIM]);
        Ok(())
    }

    /// Writes env `i`'s current observation.
    pub fn observe(&self, i: usize, obs: &mut [f32]) {
        obs::write(&self.scenes[i], &self.lidar, &mut obs[..OBS_DIM]);
    }

    /// Draws a scene seed from env `i`'s stream and builds it. A seed without a
    /// valid map (never seen with the default config) falls back to the next ones,
    /// and after [`FALLBACK_TRIES`] of them to a straight road.
    fn fresh_scene(&mut self, i: usize) -> Scene {
        let range = self.cfg.seeds.clone();
        let first = self.rngs[i].random_range(range);
        for k in 0..FALLBACK_TRIES {
            if let Ok(s) = Self::build_scene(&self.cfg, first.wrapping_add(k)) {
                return s;
            }
        }
        let m = &self.cfg.map;
        let map = Map::straight(m.min_lanes, 200.0, m.lane_width);
        Scene::build(
            map,
            first,
            &self.cfg.traffic,
            &self.cfg.vehicle,
            self.cfg.substeps,
        )
    }

    /// Steps env `i` alone, without the auto-reset (for rendering and tools): returns
    /// its info and writes the next observation into `next_obs[..OBS_DIM]`.
    ///
    /// # Errors
    /// [`Error::NotReset`] before the first reset, [`Error::BadAction`] for a non-finite action.
    ///
    /// # Panics
    /// When `i` is out of range.
    pub fn step_env(
        &mut self,
        i: usize,
        action: [f32; 2],
        next_obs: &mut [f32],
    ) -> Result<DrivingInfo> {
        if self.scenes.len() != self.n {
            return Err(Error::NotReset);
        }
        check_actions(&action, 1, 2)?;
        let info = self.step_one(i, action, &mut next_obs[..OBS_DIM]);
        self.infos[i] = info;
        Ok(info)
    }

    /// Steps env `i` once; returns the info and writes the true next observation.
    fn step_one(&mut self, i: usize, action: [f32; 2], next_obs: &mut [f32]) -> DrivingInfo {
        let cfg = &self.cfg;
        let rc = &cfg.reward;
        let scene = &mut self.scenes[i];
        let s_before = scene.ego.frenet.s.min(scene.map.dest_s);
        let contacts = scene.step(action, cfg.substeps);
        let map = &scene.map;
        let f = scene.ego.frenet;
        let out_of_road = scene.out_of_road(cfg.out_of_road_margin);
        let arrive = !out_of_road && f.s >= map.dest_s;
        let progress = f.s.min(map.dest_s) - s_before;
        let speed = scene.ego_speed();
        let contact = contacts.vehicle || contacts.object;
        let crash = contact && (rc.crash_every_step || !self.in_contact[i]);
        self.in_contact[i] = contact;
        let reward = if arrive {
            rc.success
        } else if out_of_road {
            -rc.out_of_road_penalty
        } else if crash {
            -rc.crash_penalty
        } else {
            rc.driving * progress + rc.speed * (speed / scene.vehicle.max_speed).max(0.0)
        };
        let cost = if out_of_road {
            rc.out_of_road_cost
        } else if crash {
            rc.crash_cost
        } else {
            0.0
        };
        self.steps[i] += 1;
        let info = DrivingInfo {
            crash_vehicle: contacts.vehicle,
            crash_object: contacts.object,
            out_of_road,
            arrive_dest: arrive,
            route_completion: ((f.s - map.start_s) / map.route_length()).clamp(0.0, 1.0),
            speed,
            progress,
            reward,
            cost,
            terminated: arrive || out_of_road,
            truncated: !(arrive || out_of_road) && self.steps[i] >= cfg.horizon,
            steps: self.steps[i],
            scene_seed: map.seed,
        };
        obs::write(scene, &self.lidar, next_obs);
        info
    }
}

impl BatchedEnv for DrivingEnv {
    fn num_envs(&self) -> usize {
        self.n
    }

    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }

    fn action_space(&self) -> &BoxSpace {
        &self.act_space
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.rngs = (0..self.n as u64)
            .map(|i| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                rng.set_stream(i);
                rng
            })
            .collect();
        let scenes: Vec<Scene> = (0..self.n).map(|i| self.fresh_scene(i)).collect();
        self.scenes = scenes;
        for i in 0..self.n {
            self.infos[i] = DrivingInfo {
                scene_seed: self.scenes[i].map.seed,
                ..DrivingInfo::default()
            };
            self.steps[i] = 0;
            self.in_contact[i] = false;
            obs::write(
                &self.scenes[i],
                &self.lidar,
                &mut obs[i * OBS_DIM..(i + 1) * OBS_DIM],
            );
        }
    }

    fn step(&mut self, actions: &[f32], out: &mut StepBatch) -> Result<()> {
        if self.scenes.len() != self.n {
            return Err(Error::NotReset);
        }
        check_actions(actions, self.n, 2)?;
        out.resize(self.n, OBS_DIM);
        for i in 0..self.n {
            let o = i * OBS_DIM..(i + 1) * OBS_DIM;
            let info = self.step_one(
                i,
                [actions[2 * i], actions[2 * i + 1]],
                &mut out.next_obs[o.clone()],
            );
            self.infos[i] = info;
            out.reward[i] = info.reward;
            out.cost[i] = info.cost;
            out.terminated[i] = info.terminated;
            out.truncated[i] = info.truncated;
            if out.terminated[i] || out.truncated[i] {
                // The finished episode's info stays readable until the next step.
                self.scenes[i] = self.fresh_scene(i);
                self.steps[i] = 0;
                self.in_contact[i] = false;
                obs::write(&self.scenes[i], &self.lidar, &mut out.obs[o]);
            } else {
                out.obs[o.clone()].copy_from_slice(&out.next_obs[o]);
            }
        }
        Ok(())
    }
}
