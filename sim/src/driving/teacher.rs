//! Rule-based teachers: pure-pursuit lane keeping plus IDM speed control to the car
//! ahead, with a caution parameter; the most cautious never changes lanes (the
//! paper's Fig. 2 teacher by construction).
//!
//! Teachers read privileged scene state ([`Scene`]: map, ego pose, agents), not the
//! observation, so they stay exact and cheap; they write one action
//! `(steering, throttle/brake)` in `[-1, 1]`.

use super::map::Map;
use super::scene::{Idm, Scene};
use crate::error::{Error, Result};

/// A driver that acts in a scene.
pub trait Teacher: Send {
    /// Writes the action for the ego car of `scene` into `out[..2]`.
    fn act(&mut self, scene: &Scene, out: &mut [f32]);

    /// Forgets per-episode state (call at the start of each episode).
    fn reset(&mut self) {}
}

/// The names of the built-in teachers, best first.
pub const TEACHER_NAMES: [&str; 3] = ["rule-high", "rule-medium", "rule-low"];

/// When a rule teacher changes lanes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum LaneChange {
    /// Never: it follows or stops behind whatever is ahead.
    Never,
    /// Only around stopped cars and obstacles.
    AroundStopped,
    /// Whenever the car ahead is slower than it wants to go.
    Overtake,
}

/// Settings of a [`RuleTeacher`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RuleConfig {
    /// Caution in `[0, 1]`: longer headway, larger gaps, slower in curves.
    pub caution: f32,
    /// Cruise speed (m/s).
    pub cruise_speed: f32,
    /// When it changes lanes.
    pub lane_change: LaneChange,
}

impl RuleConfig {
    /// The built-in setting called `name` (see [`TEACHER_NAMES`]).
    ///
    /// # Errors
    /// [`Error::UnknownTeacher`] for any other name.
    pub fn named(name: &str) -> Result<Self> {
        match name {
            "rule-high" => Ok(Self {
                caution: 0.0,
                cruise_speed: 16.0,
                lane_change: LaneChange::Overtake,
            }),
            "rule-medium" => Ok(Self {
                caution: 0.5,
                cruise_speed: 12.0,
                lane_change: LaneChange::AroundStopped,
            }),
            "rule-low" => Ok(Self {
                caution: 1.0,
                cruise_speed: 10.0,
                lane_change: LaneChange::Never,
            }),
            other => Err(Error::UnknownTeacher(other.to_string())),
        }
    }

    /// Following headway T (s).
    fn headway(&self) -> f32 {
        1.0 + 1.0 * self.caution
    }

    /// Standstill gap s0 (m).
    fn min_gap(&self) -> f32 {
        2.5 + 2.5 * self.caution
    }

    /// Lateral acceleration allowed in curves (m/s^2).
    fn lat_accel(&self) -> f32 {
        3.5 - 1.5 * self.caution
    }
}

/// Lane keeping (pure pursuit) + IDM to the car ahead + optional lane changes.
#[derive(Clone, Debug)]
pub struct RuleTeacher {
    /// Its settings.
    pub cfg: RuleConfig,
    target_lane: Option<usize>,
    change_steps: u32,
}

/// Steps after which an unfinished lane change is given up.
const MAX_CHANGE_STEPS: u32 = 80;
/// Bumper gap the ego may close to a car it is swinging out around (m).
const SWING_GAP: f32 = 0.8;
/// Standstill gap behind a stopped car of a driver that may pass it (m).
const PASSING_GAP: f32 = 7.0;

impl RuleTeacher {
    /// A teacher with settings `cfg`.
    pub fn new(cfg: RuleConfig) -> Self {
        Self {
            cfg,
            target_lane: None,
            change_steps: 0,
        }
    }

    /// The lane it is changing into, if it is changing lanes.
    pub fn target_lane(&self) -> Option<usize> {
        self.target_lane
    }

    /// The built-in teacher called `name`.
    ///
    /// # Errors
    /// [`Error::UnknownTeacher`] for an unknown name.
    pub fn named(name: &str) -> Result<Self> {
        Ok(Self::new(RuleConfig::named(name)?))
    }

    /// The nearest agent ahead whose body overlaps the corridor of lateral offsets
    /// `d_lo..=d_hi` swept by the ego; returns the bumper gap and its speed.
    fn leader(scene: &Scene, s: f32, d_lo: f32, d_hi: f32) -> Option<(f32, f32)> {
        let hl = scene.vehicle.half_length;
        let hw = scene.vehicle.half_width + 0.3;
        let mut best: Option<(f32, f32)> = None;
        for a in scene
            .agents
            .iter()
            .filter(|a| a.active && a.s + a.half_length > s - hl)
        {
            if a.d + a.half_width < d_lo - hw || a.d - a.half_width > d_hi + hw {
                continue;
            }
            let gap = a.s - a.half_length - s - hl;
            if gap > -hl && best.is_none_or(|(g, _)| gap < g) {
                best = Some((gap, a.v));
            }
        }
        best
    }

    /// Whether lane `lane` is free enough to move into: nothing beside the ego, no car
    /// closing from behind, and the first agent ahead further than `need` metres.
    fn lane_free(scene: &Scene, lane: usize, s: f32, v: f32, need: f32) -> bool {
        let c = scene.map.lane_center(lane);
        let half = 0.5 * scene.map.lane_width;
        for a in scene
            .agents
            .iter()
            .filter(|a| a.active && (a.d - c).abs() < half + a.half_width)
        {
            let ds = a.s - s;
            let clear = a.half_length + scene.vehicle.half_length + 2.0;
            if ds > 0.0 && ds - clear < need {
                return false;
            }
            if ds <= 0.0 && -ds - clear < 6.0 + 2.5 * (a.v - v).max(0.0) {
                return false;
            }
        }
        true
    }

    fn choose_lane(
        &mut self,
        scene: &Scene,
        s: f32,
        v: f32,
        lane: usize,
        lead: Option<(f32, f32)>,
    ) {
        let Some((gap, v_lead)) = lead else { return };
        let wants = match self.cfg.lane_change {
            LaneChange::Never => false,
            LaneChange::AroundStopped => v_lead < 0.5 && gap < 40.0,
            LaneChange::Overtake => v_lead < self.cfg.cruise_speed - 3.0 && gap < 35.0,
        };
        if !wants {
            return;
        }
        // The target lane must let it get further than the current lane does.
        let need = gap.max(0.0) + 8.0;
        let lanes = scene.map.lanes;
        let mut candidates = [lane.checked_sub(1), (lane + 1 < lanes).then_some(lane + 1)];
        // Prefer passing on the left, as road rules ask.
        candidates.reverse();
        if let Some(c) = candidates
            .into_iter()
            .flatten()
            .find(|&c| Self::lane_free(scene, c, s, v, need))
        {
            self.target_lane = Some(c);
            self.change_steps = 0;
        }
    }
}

/// Highest curvature magnitude over `[s, s + ahead]` of the map (sampled every 5 m).
fn max_curvature_ahead(map: &Map, s: f32, ahead: f32) -> f32 {
    let mut k: f32 = 0.0;
    let mut u = 0.0;
    while u <= ahead {
        k = k.max(map.curvature(s + u).abs());
        u += 5.0;
    }
    k
}

impl Teacher for RuleTeacher {
    fn act(&mut self, scene: &Scene, out: &mut [f32]) {
        let map = &scene.map;
        let f = scene.ego.frenet;
        let (p, psi, ..) = scene.ego_kinematics();
        let v = scene.ego_speed();
        let lane = map.lane_of(f.d);
        if let Some(t) = self.target_lane {
            self.change_steps += 1;
            if (f.d - map.lane_center(t)).abs() < 0.3 || self.change_steps > MAX_CHANGE_STEPS {
                self.target_lane = None;
            }
        }
        let target = self.target_lane.unwrap_or(lane);
        let d_t = map.lane_center(target);
        let lead = Self::leader(scene, f.s, f.d.min(d_t), f.d.max(d_t));
        if self.target_lane.is_none() {
            self.choose_lane(scene, f.s, v, lane, lead);
        }
        let target = self.target_lane.unwrap_or(lane);
        let d_t = map.lane_center(target);
        // Pure pursuit on the target lane's centre line.
        let look = (5.0 + 0.6 * v.max(0.0)).clamp(6.0, 20.0);
        let (q, _) = map.pose(f.s + look, d_t);
        let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
        let (sn, cs) = psi.sin_cos();
        let (x, y) = (dx * cs + dy * sn, -dx * sn + dy * cs);
        let kappa = 2.0 * y / (x * x + y * y).max(1.0);
        let delta = (scene.vehicle.wheelbase * kappa).atan();
        out[0] = (delta / scene.vehicle.max_steer_deg.to_radians()).clamp(-1.0, 1.0);
        // Speed: cruise, slowed for curves ahead, IDM to the leader in the corridor.
        let brake_dist = v * v / 4.0 + 10.0;
        let k = max_curvature_ahead(map, f.s, brake_dist);
        let v_curve = if k > 0.0 {
            (self.cfg.lat_accel() / k).sqrt()
        } else {
            f32::INFINITY
        };
        let v_des = self
            .cfg
            .cruise_speed
            .min(v_curve)
            .min(scene.vehicle.max_speed);
        let mut idm = Idm {
            accel: 3.0,
            decel: 3.0,
            headway: self.cfg.headway(),
            min_gap: self.cfg.min_gap(),
        };
        let (gap, v_lead) = if self.target_lane.is_some() {
            // Changing lanes: follow the target lane's leader, and let the car that the
            // ego's body still overlaps be approached closer so the ego can swing out.
            let target = Self::leader(scene, f.s, d_t, d_t).unwrap_or((f32::INFINITY, 0.0));
            let beside = Self::leader(scene, f.s, f.d, f.d)
                .map_or((f32::INFINITY, 0.0), |(g, v)| {
                    (g + idm.min_gap - SWING_GAP, v)
                });
            if beside.0 < target.0 { beside } else { target }
        } else {
            let lead = Self::leader(scene, f.s, f.d.min(d_t), f.d.max(d_t));
            let (gap, v_lead) = lead.unwrap_or((f32::INFINITY, 0.0));
            // A driver that may pass stops further back, leaving room to swing out.
            if self.cfg.lane_change != LaneChange::Never && v_lead < 0.5 {
                idm.min_gap = idm.min_gap.max(PASSING_GAP);
            }
            (gap, v_lead)
        };
        let acc = idm.accel(v.max(0.0), v_des, gap, v_lead);
        let vc = &scene.vehicle;
        let drag = vc.engine_force / (vc.max_speed * vc.max_speed) * v * v.abs();
        out[1] = if self.target_lane.is_none() && v < 0.3 && gap < idm.min_gap + 1.5 {
            -1.0
        } else if acc >= 0.0 {
            ((acc * vc.mass + drag) / vc.engine_force).clamp(0.0, 1.0)
        } else {
            ((acc * vc.mass - drag) / vc.brake_force).clamp(-1.0, 0.0)
        };
    }

    fn reset(&mut self) {
        self.target_lane = None;
        self.change_steps = 0;
    }
}
