//! One driving scene: a map, IDM traffic and obstacles as kinematic and fixed rapier
//! bodies, the ego car as a dynamic rapier body with a velocity-level vehicle model,
//! contacts for crashes and ray casts for the lidar.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;

use super::map::{Frenet, Map, wrap_angle};

/// Traffic and obstacle parameters.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TrafficConfig {
    /// Probability that a 25 m lane slot holds a traffic car (MetaDrive's
    /// `traffic_density` is the same idea). Default 0.15.
    pub density: f32,
    /// Share of slow cars among traffic. Default 0.3.
    pub slow_fraction: f32,
    /// Desired speed range of slow cars (m/s). Default 2..5.
    pub slow_speed: (f32, f32),
    /// Desired speed range of the other cars (m/s). Default 7..13.
    pub speed: (f32, f32),
    /// Probability that a block (after the first) holds a stopped obstacle. Default 0.6.
    pub obstacle_prob: f32,
    /// Share of obstacles that are broken-down cars (the rest are rows of cones). Default 0.6.
    pub broken_car_fraction: f32,
}

impl Default for TrafficConfig {
    fn default() -> Self {
        Self {
            density: 0.15,
            slow_fraction: 0.3,
            slow_speed: (2.0, 5.0),
            speed: (7.0, 13.0),
            obstacle_prob: 0.6,
            broken_car_fraction: 0.6,
        }
    }
}

/// The ego car's vehicle model.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct VehicleConfig {
    /// Half length of the body (m). Default 2.25.
    pub half_length: f32,
    /// Half width of the body (m). Default 0.95.
    pub half_width: f32,
    /// Wheelbase (m). Default 2.7.
    pub wheelbase: f32,
    /// Mass (kg). Default 1200.
    pub mass: f32,
    /// Steering limit (degrees, MetaDrive's 40). Default 40.
    pub max_steer_deg: f32,
    /// Engine force at full throttle (N). Default 5000.
    pub engine_force: f32,
    /// Brake force at full brake (N). Default 9000.
    pub brake_force: f32,
    /// Top speed (m/s); quadratic drag makes full throttle settle there. Default 20.
    pub max_speed: f32,
    /// Tire grip: friction coefficient, bounds lateral acceleration to `grip * 9.81`. Default 1.0.
    pub grip: f32,
    /// Yaw acceleration the tires can give (rad/s^2). Default 12.
    pub max_yaw_accel: f32,
}

impl Default for VehicleConfig {
    fn default() -> Self {
        Self {
            half_length: 2.25,
            half_width: 0.95,
            wheelbase: 2.7,
            mass: 1200.0,
            max_steer_deg: 40.0,
            engine_force: 5000.0,
            brake_force: 9000.0,
            max_speed: 20.0,
            grip: 1.0,
            max_yaw_accel: 12.0,
        }
    }
}

/// IDM parameters of the traffic cars.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Idm {
    /// Maximum acceleration a (m/s^2).
    pub accel: f32,
    /// Comfortable deceleration b (m/s^2).
    pub decel: f32,
    /// Time headway T (s).
    pub headway: f32,
    /// Minimum gap s0 (m).
    pub min_gap: f32,
}

impl Default for Idm {
    fn default() -> Self {
        Self {
            accel: 1.5,
            decel: 2.0,
            headway: 1.5,
            min_gap: 2.0,
        }
    }
}

impl Idm {
    /// IDM acceleration at speed `v` towards desired speed `v0`, with `gap` metres
    /// (bumper to bumper) to a leader at speed `v_lead` (`gap = inf` for none).
    pub fn accel(&self, v: f32, v0: f32, gap: f32, v_lead: f32) -> f32 {
        let free = if v0 > 0.0 {
            1.0 - (v / v0).powi(4)
        } else {
            -1.0
        };
        if !gap.is_finite() {
            return self.accel * free;
        }
        let s_star = self.min_gap
            + (v * self.headway + v * (v - v_lead) / (2.0 * (self.accel * self.decel).sqrt()))
                .max(0.0);
        let g = gap.max(0.1);
        self.accel * (free - (s_star / g).powi(2))
    }
}

/// What an agent of the scene is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum AgentKind {
    /// A traffic car driven by IDM.
    Car,
    /// A broken-down car standing in its lane.
    BrokenCar,
    /// A traffic cone.
    Cone,
}

impl AgentKind {
    /// Whether hitting it counts as a vehicle crash (else an object crash).
    pub fn is_vehicle(self) -> bool {
        self == AgentKind::Car
    }
}

/// Index of an agent in [`Scene::agents`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct AgentId(pub usize);

/// A traffic car or obstacle, in the lane frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Agent {
    /// What it is.
    pub kind: AgentKind,
    /// Its lane.
    pub lane: usize,
    /// Arc length of its centre (m).
    pub s: f32,
    /// Lateral offset of its centre (m).
    pub d: f32,
    /// Speed along the lane (m/s).
    pub v: f32,
    /// Desired speed (m/s); 0 for obstacles.
    pub v0: f32,
    /// Half length (m).
    pub half_length: f32,
    /// Half width (m).
    pub half_width: f32,
    /// Whether it is still on the road (cars leave at the road's end).
    pub active: bool,
    /// Its rapier body.
    pub body: RigidBodyHandle,
    /// Its rapier collider.
    pub collider: ColliderHandle,
}

/// The ego car's state that is not in its rapier body.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EgoState {
    /// Steering angle (rad), positive to the left.
    pub steer: f32,
    /// The last action applied, `(steering, throttle/brake)` in `[-1, 1]`.
    pub last_action: [f32; 2],
    /// Lane-frame pose of the centre after the last step.
    pub frenet: Frenet,
}

/// Crash flags of one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Contacts {
    /// The ego touched a traffic car.
    pub vehicle: bool,
    /// The ego touched an obstacle (broken-down car or cone).
    pub object: bool,
}

/// Collider tag of the ego car in `user_data`; agents carry `index + 1`.
const EGO_TAG: u128 = 0;
/// Cars leave the scene this far before the road's end (m).
const LEAVE_MARGIN: f32 = 6.0;
/// Penetration (negative distance) or gap below which a contact counts as a crash (m).
const CRASH_DIST: f32 = 0.02;
/// Half size of a cone (m).
const CONE_HALF: f32 = 0.25;

/// A whole scene: saveable world state. Scratch buffers live in [`Lidar`].
pub struct Scene {
    /// The road.
    pub map: Map,
    /// Traffic cars and obstacles.
    pub agents: Vec<Agent>,
    /// The rapier world.
    pub world: PhysicsWorld,
    /// The ego car's body.
    pub ego_body: RigidBodyHandle,
    /// The ego car's collider.
    pub ego_collider: ColliderHandle,
    /// The ego's non-physical state.
    pub ego: EgoState,
    /// Vehicle model.
    pub vehicle: VehicleConfig,
    /// Traffic car-following model.
    pub idm: Idm,
}

impl Scene {
    /// Builds the scene of `map` with traffic drawn from `seed`.
    pub fn build(
        map: Map,
        seed: u64,
        traffic: &TrafficConfig,
        vehicle: &VehicleConfig,
        substeps: usize,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0074_7261_6666_6963);
        let mut world = PhysicsWorld {
            gravity: Vector::ZERO,
            ..PhysicsWorld::default()
        };
        world.integration_parameters.dt = super::STEP_DT / substeps.max(1) as f32;
        world.integration_parameters.num_solver_iterations = 1;
        let ego_lane = rng.random_range(0..map.lanes);
        let (p, psi) = map.pose(map.start_s, map.lane_center(ego_lane));
        let body = RigidBodyBuilder::dynamic()
            .pose(Pose::new(Vector::new(p[0], p[1]), psi))
            .can_sleep(false)
            .build();
        let area = 4.0 * vehicle.half_length * vehicle.half_width;
        let collider = ColliderBuilder::cuboid(vehicle.half_length, vehicle.half_width)
            .density(vehicle.mass / area)
            .friction(0.3)
            .restitution(0.0)
            .user_data(EGO_TAG)
            .build();
        let (ego_body, ego_collider) = world.insert(body, collider);
        let frenet = map.project(p, 0);
        let mut scene = Self {
            agents: Vec::new(),
            world,
            ego_body,
            ego_collider,
            ego: EgoState {
                frenet,
                ..EgoState::default()
            },
            vehicle: vehicle.clone(),
            idm: Idm::default(),
            map,
        };
        scene.place_obstacles(&mut rng, traffic);
        scene.place_traffic(&mut rng, traffic, ego_lane);
        scene
    }

    fn place_obstacles(&mut self, rng: &mut ChaCha8Rng, cfg: &TrafficConfig) {
        let blocks = self.map.blocks.clone();
        for b in blocks.iter().skip(1) {
            let hi = (b.s1 - 15.0).min(self.map.dest_s - 15.0);
            let lo = b.s0 + 10.0;
            if hi <= lo || !rng.random_bool(f64::from(cfg.obstacle_prob.clamp(0.0, 1.0))) {
                continue;
            }
            let s = rng.random_range(lo..hi);
            let lane = rng.random_range(0..self.map.lanes);
            let d = self.map.lane_center(lane);
            if rng.random_bool(f64::from(cfg.broken_car_fraction.clamp(0.0, 1.0))) {
                self.add_agent(AgentKind::BrokenCar, lane, s, d, 0.0, 2.25, 0.95);
            } else {
                for (ds, dd) in [(0.0, 0.0), (1.5, -1.1), (1.5, 1.1)] {
                    self.add_agent(
                        AgentKind::Cone,
                        lane,
                        s + ds,
                        d + dd,
                        0.0,
                        CONE_HALF,
                        CONE_HALF,
                    );
                }
            }
        }
    }

    fn place_traffic(&mut self, rng: &mut ChaCha8Rng, cfg: &TrafficConfig, ego_lane: usize) {
        const SLOT: f32 = 25.0;
        let end = self.map.dest_s - 10.0;
        let n_slots = ((end - 5.0) / SLOT).max(0.0) as usize;
        for lane in 0..self.map.lanes {
            for k in 0..n_slots {
                let s = 5.0 + SLOT * (k as f32 + rng.random_range(0.0..0.6));
                let p = rng.random_bool(f64::from(cfg.density.clamp(0.0, 1.0)));
                let slow = rng.random_bool(f64::from(cfg.slow_fraction.clamp(0.0, 1.0)));
                let (lo, hi) = if slow { cfg.slow_speed } else { cfg.speed };
                let v0 = if hi > lo {
                    rng.random_range(lo..hi)
                } else {
                    lo
                };
                let near_ego = (s - self.map.start_s).abs() < 12.0
                    || (lane == ego_lane && (s - self.map.start_s).abs() < 25.0);
                let blocked = self
                    .agents
                    .iter()
                    .any(|a| a.lane == lane && (a.s - s).abs() < 12.0);
                if p && !near_ego && !blocked {
                    let d = self.map.lane_center(lane);
                    self.add_agent(AgentKind::Car, lane, s, d, v0, 2.25, 0.95);
                    if let Some(a) = self.agents.last_mut() {
                        a.v = 0.8 * v0;
                    }
                }
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn add_agent(
        &mut self,
        kind: AgentKind,
        lane: usize,
        s: f32,
        d: f32,
        v0: f32,
        hl: f32,
        hw: f32,
    ) {
        let (p, psi) = self.map.pose(s, d);
        let pose = Pose::new(Vector::new(p[0], p[1]), psi);
        let builder = if kind == AgentKind::Car {
            RigidBodyBuilder::kinematic_position_based()
        } else {
            RigidBodyBuilder::fixed()
        };
        let tag = self.agents.len() as u128 + 1;
        let collider = ColliderBuilder::cuboid(hl, hw)
            .friction(0.3)
            .restitution(0.0)
            .user_data(tag)
            .build();
        let (body, collider) = self.world.insert(builder.pose(pose).build(), collider);
        self.agents.push(Agent {
            kind,
            lane,
            s,
            d,
            v: 0.0,
            v0,
            half_length: hl,
            half_width: hw,
            active: true,
            body,
            collider,
        });
    }

    /// The ego's world position, heading (rad), velocity and yaw rate (rad/s).
    pub fn ego_kinematics(&self) -> ([f32; 2], f32, [f32; 2], f32) {
        let b = &self.world.bodies[self.ego_body];
        let t = b.translation();
        let v = b.linvel();
        ([t.x, t.y], b.rotation().angle(), [v.x, v.y], b.angvel())
    }

    /// The ego's speed along its heading (m/s).
    pub fn ego_speed(&self) -> f32 {
        let (_, psi, v, _) = self.ego_kinematics();
        v[0] * psi.cos() + v[1] * psi.sin()
    }

    /// Lanes the ego's body overlaps, as a bit set.
    pub fn ego_lanes(&self) -> u32 {
        let d = self.ego.frenet.d;
        let w = self.vehicle.half_width;
        let mut set = 0;
        for lane in 0..self.map.lanes {
            let c = self.map.lane_center(lane);
            if (d - c).abs() < 0.5 * self.map.lane_width + w {
                set |= 1 << lane;
            }
        }
        set
    }

    /// The nearest agent ahead in `lane` of a car at arc length `s` (its id and bumper gap),
    /// over agents that are `active`.
    pub fn leader(
        &self,
        lane: usize,
        s: f32,
        half_length: f32,
        skip: Option<usize>,
    ) -> Option<(AgentId, f32)> {
        let mut best: Option<(AgentId, f32)> = None;
        for (j, a) in self.agents.iter().enumerate() {
            if Some(j) == skip || !a.active || a.lane != lane || a.s <= s {
                continue;
            }
            let gap = a.s - s - a.half_length - half_length;
            if best.is_none_or(|(_, g)| gap < g) {
                best = Some((AgentId(j), gap));
            }
        }
        best
    }

    /// Advances the scene by `dt` seconds in `substeps` physics steps under the ego
    /// action `(steering, throttle/brake)` in `[-1, 1]`; returns the crash flags.
    pub fn step(&mut self, action: [f32; 2], substeps: usize) -> Contacts {
        let n = substeps.max(1);
        let h = super::STEP_DT / n as f32;
        let a = [action[0].clamp(-1.0, 1.0), action[1].clamp(-1.0, 1.0)];
        self.ego.steer = a[0] * self.vehicle.max_steer_deg.to_radians();
        self.ego.last_action = a;
        let mut contacts = Contacts::default();
        for _ in 0..n {
            self.step_traffic(h);
            self.apply_vehicle_model(a[1], h);
            self.world.step();
            self.collect_contacts(&mut contacts);
        }
        let (p, ..) = self.ego_kinematics();
        self.ego.frenet = self.map.project(p, self.ego.frenet.piece);
        contacts
    }

    fn step_traffic(&mut self, h: f32) {
        let ego_lanes = self.ego_lanes();
        let (ego_s, ego_v) = (self.ego.frenet.s, self.ego_speed().max(0.0));
        let leave = self.map.length() - LEAVE_MARGIN;
        for i in 0..self.agents.len() {
            let a = &self.agents[i];
            if a.kind != AgentKind::Car || !a.active {
                continue;
            }
            let (mut gap, mut v_lead) = (f32::INFINITY, 0.0);
            if let Some((j, g)) = self.leader(a.lane, a.s, a.half_length, Some(i)) {
                (gap, v_lead) = (g, self.agents[j.0].v);
            }
            if ego_lanes & (1 << a.lane) != 0 && ego_s > a.s {
                let g = ego_s - a.s - a.half_length - self.vehicle.half_length;
                if g < gap {
                    (gap, v_lead) = (g, ego_v);
                }
            }
            let acc = self.idm.accel(a.v, a.v0, gap, v_lead).max(-8.0);
            let a = &mut self.agents[i];
            a.v = (a.v + acc * h).max(0.0);
            a.s += a.v * h;
            if a.s > leave {
                a.active = false;
                if let Some(c) = self.world.colliders.get_mut(a.collider) {
                    c.set_enabled(false);
                }
                continue;
            }
            let (p, psi) = self.map.pose(a.s, a.d);
            if let Some(b) = self.world.bodies.get_mut(a.body) {
                b.set_next_kinematic_position(Pose::new(Vector::new(p[0], p[1]), psi));
            }
        }
    }

    /// Sets the ego body's velocity from the vehicle model for one substep of `h` seconds:
    /// engine and brake along the heading with quadratic drag, a kinematic-bicycle yaw
    /// rate bounded by grip, and lateral slip removed up to the grip limit.
    fn apply_vehicle_model(&mut self, pedal: f32, h: f32) {
        let vc = &self.vehicle;
        let Some(b) = self.world.bodies.get_mut(self.ego_body) else {
            return;
        };
        let psi = b.rotation().angle();
        let (sn, cs) = psi.sin_cos();
        let v = b.linvel();
        let (mut vx, mut vy) = (v.x * cs + v.y * sn, -v.x * sn + v.y * cs);
        let mut w = b.angvel();
        let m = vc.mass;
        let drag = vc.engine_force / (vc.max_speed * vc.max_speed);
        let throttle = pedal.max(0.0);
        let brake = (-pedal).max(0.0);
        let ax = (throttle * vc.engine_force - drag * vx * vx.abs()) / m;
        vx += ax * h;
        let dv_brake = brake * vc.brake_force / m * h + 0.02 * h;
        vx = if vx > 0.0 {
            (vx - dv_brake).max(0.0)
        } else {
            (vx + dv_brake).min(0.0)
        };
        let g_lat = vc.grip * 9.81;
        let mut w_target = vx * self.ego.steer.tan() / vc.wheelbase;
        if vx.abs() > 0.1 {
            let w_max = g_lat / vx.abs();
            w_target = w_target.clamp(-w_max, w_max);
        }
        w += (w_target - w).clamp(-vc.max_yaw_accel * h, vc.max_yaw_accel * h);
        vy -= vy.clamp(-g_lat * h, g_lat * h);
        b.set_linvel(Vector::new(vx * cs - vy * sn, vx * sn + vy * cs), true);
        b.set_angvel(w, true);
    }

    fn collect_contacts(&self, out: &mut Contacts) {
        for pair in self
            .world
            .narrow_phase
            .contact_pairs_with(self.ego_collider)
        {
            let Some((_, c)) = pair.find_deepest_contact() else {
                continue;
            };
            if c.dist > CRASH_DIST {
                continue;
            }
            let other = if pair.collider1 == self.ego_collider {
                pair.collider2
            } else {
                pair.collider1
            };
            let Some(col) = self.world.colliders.get(other) else {
                continue;
            };
            let tag = col.user_data;
            if tag == EGO_TAG {
                continue;
            }
            match self.agents.get((tag - 1) as usize) {
                Some(a) if a.kind.is_vehicle() => out.vehicle = true,
                Some(_) => out.object = true,
                None => {}
            }
        }
    }

    /// Heading error of the ego to the reference line (rad).
    pub fn heading_error(&self) -> f32 {
        let (_, psi, ..) = self.ego_kinematics();
        wrap_angle(psi - self.ego.frenet.heading)
    }

    /// Whether a corner of the ego's body is beyond a road edge by more than `margin`
    /// metres (MetaDrive ends an episode when the car touches the road's edge line),
    /// or the ego is off either end of the road.
    pub fn out_of_road(&self, margin: f32) -> bool {
        let f = &self.ego.frenet;
        let (sn, cs) = self.heading_error().sin_cos();
        let reach = self.vehicle.half_length * sn.abs() + self.vehicle.half_width * cs.abs();
        f.d.abs() + reach > self.map.half_width() + margin || f.s < 0.0 || f.s > self.map.length()
    }

    /// Adds a fixed box (an obstacle in the lane frame), e.g. for tests; returns its id.
    pub fn add_box(
        &mut self,
        kind: AgentKind,
        s: f32,
        d: f32,
        half_length: f32,
        half_width: f32,
    ) -> AgentId {
        let lane = self.map.lane_of(d);
        self.add_agent(kind, lane, s, d, 0.0, half_length, half_width);
        // Contacts and positions of the new body are valid after the next step.
        AgentId(self.agents.len() - 1)
    }

    /// Removes every agent (traffic and obstacles) from the scene.
    pub fn clear_agents(&mut self) {
        for a in self.agents.drain(..) {
            self.world.remove_body(a.body);
        }
    }
}

/// Lidar: beam geometry and reusable scratch buffers.
#[derive(Clone, Debug)]
pub struct Lidar {
    /// Number of beams over 360 degrees, beam 0 straight ahead, counter-clockwise.
    pub beams: usize,
    /// Range (m).
    pub range: f32,
    /// Beam directions in the ego frame, `(cos, sin)`.
    dirs: Vec<[f32; 2]>,
}

impl Lidar {
    /// A lidar of `beams` beams and `range` metres.
    pub fn new(beams: usize, range: f32) -> Self {
        let dirs = (0..beams)
            .map(|k| {
                let a = std::f32::consts::TAU * k as f32 / beams as f32;
                [a.cos(), a.sin()]
            })
            .collect();
        Self { beams, range, dirs }
    }

    /// Writes each beam's hit distance over the range (1 where nothing is hit) into `out`.
    ///
    /// Beams hit traffic cars and obstacles (as MetaDrive's lidar does; road edges come
    /// as their own observation). A broad phase keeps this cheap: only agents whose
    /// bounding circle is within range are considered, and each is ray-cast (rapier's
    /// shape ray cast on its collider) only along the beams its circle spans.
    pub fn scan(&self, scene: &Scene, out: &mut [f32]) {
        let out = &mut out[..self.beams];
        out.fill(1.0);
        let (p, psi, ..) = scene.ego_kinematics();
        let (sn, cs) = psi.sin_cos();
        let origin = Vector::new(p[0], p[1]);
        let step = std::f32::consts::TAU / self.beams as f32;
        for a in scene.agents.iter().filter(|a| a.active) {
            let Some(col) = scene.world.colliders.get(a.collider) else {
                continue;
            };
            let t = col.position().translation;
            let (dx, dy) = (t.x - p[0], t.y - p[1]);
            let dist = (dx * dx + dy * dy).sqrt();
            let radius = (a.half_length * a.half_length + a.half_width * a.half_width).sqrt();
            if dist - radius > self.range {
                continue;
            }
            // The beams whose angle (in the ego frame) lies within the circle's span.
            let (k0, k1) = if dist <= radius {
                (0, self.beams as i64 - 1)
            } else {
                let centre = (-dx * sn + dy * cs).atan2(dx * cs + dy * sn);
                let half = (radius / dist).asin();
                (
                    ((centre - half) / step).floor() as i64,
                    ((centre + half) / step).ceil() as i64,
                )
            };
            for k in k0..=k1 {
                let idx = k.rem_euclid(self.beams as i64) as usize;
                let [c, s] = self.dirs[idx];
                let dir = Vector::new(c * cs - s * sn, c * sn + s * cs);
                let ray = Ray::new(origin, dir);
                if let Some(toi) = col.shape().cast_ray(col.position(), &ray, self.range, true) {
                    let r = toi / self.range;
                    if r < out[idx] {
                        out[idx] = r;
                    }
                }
            }
        }
    }
}
