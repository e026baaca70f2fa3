//! The driving scenes' contract: determinism, valid maps, exact progress, crashes,
//! leaving the road, lidar distances and the cautious rule teacher.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ts2c_sim::driving::map::BlockKind;
use ts2c_sim::driving::obs::{LIDAR, OBS_DIM};
use ts2c_sim::driving::{
    AgentKind, DrivingConfig, DrivingEnv, Map, MapConfig, RuleTeacher, Scene, Teacher,
    TrafficConfig,
};
use ts2c_sim::{BatchedEnv, StepBatch};

fn empty_traffic() -> TrafficConfig {
    TrafficConfig {
        density: 0.0,
        obstacle_prob: 0.0,
        ..TrafficConfig::default()
    }
}

/// One env holding `scene`, its first observation, and the config.
fn env_with(scene: Scene) -> (DrivingEnv, Vec<f32>) {
    let mut env = DrivingEnv::new(1, DrivingConfig::default()).unwrap();
    let mut obs = vec![0.0; OBS_DIM];
    env.reset(0, &mut obs);
    env.set_scene(0, scene, &mut obs).unwrap();
    (env, obs)
}

fn straight_scene(length: f32, seed: u64) -> Scene {
    let cfg = DrivingConfig::default();
    Scene::build(
        Map::straight(2, length, 3.5),
        seed,
        &empty_traffic(),
        &cfg.vehicle,
        cfg.substeps,
    )
}

#[test]
fn same_seed_and_actions_give_bit_identical_observations() {
    let cfg = DrivingConfig::default();
    let run = || {
        let mut env = DrivingEnv::new(2, cfg.clone()).unwrap();
        let mut obs = vec![0.0; 2 * OBS_DIM];
        env.reset(7, &mut obs);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut out = StepBatch::default();
        let mut trace: Vec<u32> = obs.iter().map(|x| x.to_bits()).collect();
        for _ in 0..150 {
            let a: Vec<f32> = (0..4).map(|_| rng.random_range(-1.0..1.0)).collect();
            env.step(&a, &mut out).unwrap();
            trace.extend(out.obs.iter().chain(&out.next_obs).map(|x| x.to_bits()));
            trace.extend(out.reward.iter().map(|x| x.to_bits()));
        }
        trace
    };
    assert_eq!(run(), run());
}

#[test]
fn all_train_and_test_seeds_build_valid_maps() {
    let cfg = MapConfig::default();
    let mut kinds = std::collections::HashSet::new();
    for seed in 0..150 {
        let map = Map::generate(seed, &cfg).unwrap();
        map.validate().unwrap();
        assert!((3..=6).contains(&map.blocks.len()), "seed {seed}");
        assert!((2..=3).contains(&map.lanes), "seed {seed}");
        assert!(map.route_length() > 30.0);
        kinds.extend(map.blocks.iter().map(|b| b.kind));
        for p in map.pieces.iter().filter(|p| p.curvature != 0.0) {
            let r = 1.0 / p.curvature.abs();
            assert!((30.0..=150.0).contains(&r), "seed {seed}: radius {r}");
        }
        // The lane frame inverts the map's pose exactly.
        for k in 0..40 {
            let s = map.length() * k as f32 / 40.0;
            let d = map.half_width() * ((k % 7) as f32 / 3.0 - 1.0);
            let (q, _) = map.pose(s, d);
            let f = map.project(q, 0);
            assert!(
                (f.s - s).abs() < 2e-3 && (f.d - d).abs() < 2e-3,
                "seed {seed}: ({s}, {d}) -> ({}, {})",
                f.s,
                f.d
            );
        }
    }
    for k in [
        BlockKind::Straight,
        BlockKind::CurveLeft,
        BlockKind::CurveRight,
        BlockKind::SBend,
    ] {
        assert!(kinds.contains(&k), "{k:?} never drawn");
    }
}

/// Drives `scene` with `teacher` until the episode ends; returns the infos of every step.
fn drive(
    scene: Scene,
    teacher: &mut dyn Teacher,
    max_steps: usize,
) -> Vec<ts2c_sim::driving::DrivingInfo> {
    let (mut env, _) = env_with(scene);
    let mut out = StepBatch::default();
    let mut a = [0.0f32; 2];
    let mut infos = Vec::new();
    for _ in 0..max_steps {
        teacher.act(env.scene(0), &mut a);
        env.step(&a, &mut out).unwrap();
        infos.push(*env.last_info(0));
        if out.terminated[0] || out.truncated[0] {
            break;
        }
    }
    infos
}

#[test]
fn a_perfect_drive_earns_the_route_length_in_progress_and_the_cautious_teacher_arrives() {
    let cfg = DrivingConfig::default();
    let map = Map::generate(101, &cfg.map).unwrap();
    let route = map.route_length();
    let scene = Scene::build(map, 101, &empty_traffic(), &cfg.vehicle, cfg.substeps);
    let mut teacher = RuleTeacher::named("rule-low").unwrap();
    let infos = drive(scene, &mut teacher, 2000);
    let last = infos.last().unwrap();
    assert!(last.arrive_dest, "did not arrive: {last:?}");
    let progress: f32 = infos.iter().map(|i| i.progress).sum();
    assert!(
        (progress - route).abs() < 0.02 + 1e-4 * route,
        "progress {progress} vs route {route}"
    );
    assert_eq!(infos.iter().map(|i| i.cost).sum::<f32>(), 0.0);
    assert_eq!(last.reward, cfg.reward.success);
}

#[test]
fn driving_into_a_stopped_car_is_a_crash_with_cost_that_does_not_end_the_episode() {
    // A broken-down car is an obstacle (crash_object); a stopped traffic car is a vehicle.
    // By default a crash is charged once, when the contact begins; with
    // `crash_every_step` on every step in contact (MetaDrive's accounting).
    for every_step in [false, true] {
        for (kind, seed) in [(AgentKind::BrokenCar, 1), (AgentKind::Car, 5)] {
            let mut scene = straight_scene(200.0, seed);
            let f = scene.ego.frenet;
            scene.add_box(kind, f.s + 25.0, f.d, 2.25, 0.95);
            let mut cfg = DrivingConfig::default();
            cfg.reward.crash_every_step = every_step;
            let mut env = DrivingEnv::new(1, cfg).unwrap();
            let mut obs = vec![0.0; OBS_DIM];
            env.reset(0, &mut obs);
            env.set_scene(0, scene, &mut obs).unwrap();
            let mut out = StepBatch::default();
            let (mut contact_steps, mut charged, mut was_in_contact, mut onsets) = (0, 0, false, 0);
            for _ in 0..80 {
                env.step(&[0.0, 1.0], &mut out).unwrap();
                let info = *env.last_info(0);
                assert!(
                    !out.terminated[0] && !out.truncated[0],
                    "episode ended: {info:?}"
                );
                let contact = info.crash_object || info.crash_vehicle;
                if contact {
                    contact_steps += 1;
                    assert_eq!(info.crash_vehicle, kind == AgentKind::Car, "{info:?}");
                    onsets += usize::from(!was_in_contact);
                }
                if out.cost[0] > 0.0 {
                    assert!(contact, "cost without contact: {info:?}");
                    assert_eq!((out.cost[0], out.reward[0]), (1.0, -5.0));
                    charged += 1;
                }
                was_in_contact = contact;
            }
            assert!(contact_steps > 1, "never pressed into {kind:?}");
            let want = if every_step { contact_steps } else { onsets };
            assert_eq!(charged, want, "{kind:?}, every_step {every_step}");
        }
    }
}

#[test]
fn steering_off_the_road_ends_the_episode_with_cost() {
    let (mut env, _) = env_with(straight_scene(200.0, 2));
    let mut out = StepBatch::default();
    for step in 0..200 {
        env.step(&[1.0, 0.6], &mut out).unwrap();
        if out.terminated[0] {
            let info = env.last_info(0);
            assert!(info.out_of_road && !info.arrive_dest);
            assert_eq!(out.cost[0], 1.0);
            assert_eq!(out.reward[0], -5.0);
            return;
        }
        assert!(step < 150, "still on the road");
    }
    panic!("never left the road");
}

#[test]
fn a_lidar_beam_reads_the_distance_to_a_placed_box() {
    let mut scene = straight_scene(200.0, 3);
    let f = scene.ego.frenet;
    // A box 20 m ahead (its rear face 19 m from the ego's centre) and one 8 m to the left.
    scene.add_box(AgentKind::BrokenCar, f.s + 20.0, f.d, 1.0, 1.0);
    scene.add_box(AgentKind::Cone, f.s, f.d + 8.0, 0.5, 0.5);
    let (_, obs) = env_with(scene);
    let lidar = &obs[LIDAR];
    assert!(
        (lidar[0] * 50.0 - 19.0).abs() < 1e-3,
        "ahead: {}",
        lidar[0] * 50.0
    );
    assert!(
        (lidar[60] * 50.0 - 7.5).abs() < 1e-3,
        "left: {}",
        lidar[60] * 50.0
    );
    assert_eq!(lidar[120], 1.0);
    assert_eq!(lidar[180], 1.0);
}

#[test]
fn the_cautious_teacher_stops_behind_a_stopped_car_without_hitting_it() {
    let mut scene = straight_scene(300.0, 4);
    let f = scene.ego.frenet;
    let car_s = f.s + 80.0;
    scene.add_box(AgentKind::BrokenCar, car_s, f.d, 2.25, 0.95);
    let mut teacher = RuleTeacher::named("rule-low").unwrap();
    let infos = drive(scene, &mut teacher, 400);
    assert_eq!(infos.len(), 400, "episode ended early: {:?}", infos.last());
    assert!(
        infos
            .iter()
            .all(|i| !i.crash_object && !i.crash_vehicle && i.cost == 0.0)
    );
    let last = infos.last().unwrap();
    assert!(last.speed.abs() < 0.05, "still moving: {last:?}");
    assert!(
        last.route_completion * 300.0 < car_s - f.s - 4.5,
        "{last:?}"
    );
}

#[test]
fn renders_a_png_frame_and_a_short_gif() {
    use ts2c_sim::driving::{RenderConfig, render_gif, render_png};
    let dir = std::env::temp_dir().join(format!("ts2c-render-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let render = RenderConfig {
        width: 120,
        height: 90,
        every: 10,
        ..RenderConfig::default()
    };
    let cfg = DrivingConfig {
        horizon: 40,
        ..DrivingConfig::default()
    };
    render_png(&cfg, 100, &render, &dir.join("f.png")).unwrap();
    let mut teacher = RuleTeacher::named("rule-low").unwrap();
    let frames = render_gif(&cfg, 100, &mut teacher, &render, &dir.join("e.gif")).unwrap();
    assert_eq!(frames, 1 + 4);
    let png = std::fs::read(dir.join("f.png")).unwrap();
    let gif = std::fs::read(dir.join("e.gif")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert_eq!(&gif[..6], b"GIF89a");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn traffic_bodies_follow_their_lane_positions() {
    let cfg = DrivingConfig {
        traffic: TrafficConfig {
            density: 0.5,
            ..TrafficConfig::default()
        },
        ..DrivingConfig::default()
    };
    let mut env = DrivingEnv::new(1, cfg.clone()).unwrap();
    let mut obs = vec![0.0; OBS_DIM];
    env.reset(0, &mut obs);
    env.reset_scene(0, 105, &mut obs).unwrap();
    let mut out = StepBatch::default();
    for _ in 0..30 {
        env.step(&[0.0, 0.0], &mut out).unwrap();
    }
    let scene = env.scene(0);
    let moving = scene
        .agents
        .iter()
        .filter(|a| a.active && a.v > 1.0)
        .count();
    assert!(moving > 3, "only {moving} moving cars");
    for a in scene.agents.iter().filter(|a| a.active) {
        let (p, _) = scene.map.pose(a.s, a.d);
        let t = scene.world.colliders[a.collider].position().translation;
        assert!(
            (t.x - p[0]).hypot(t.y - p[1]) < 1e-3,
            "{a:?} at ({}, {}) vs {p:?}",
            t.x,
            t.y
        );
    }
}

#[test]
fn observations_stay_in_their_space_and_full_throttle_settles_at_top_speed() {
    let mut env = DrivingEnv::new(3, DrivingConfig::default()).unwrap();
    let mut obs = vec![0.0; 3 * OBS_DIM];
    env.reset(11, &mut obs);
    let space = env.observation_space().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut out = StepBatch::default();
    for _ in 0..200 {
        let a: Vec<f32> = (0..6).map(|_| rng.random_range(-1.0..1.0)).collect();
        env.step(&a, &mut out).unwrap();
        for (k, x) in out.next_obs.iter().chain(&out.obs).enumerate() {
            let j = k % OBS_DIM;
            assert!(
                x.is_finite() && *x >= space.low[j] && *x <= space.high[j],
                "obs[{j}] = {x}"
            );
        }
    }
    let (mut env, _) = env_with(straight_scene(2000.0, 6));
    for _ in 0..500 {
        env.step(&[0.0, 1.0], &mut out).unwrap();
    }
    let v = env.last_info(0).speed;
    assert!((18.5..=20.0).contains(&v), "speed {v}");
}
