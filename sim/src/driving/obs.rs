//! The 259-value observation: layout table and the function that fills it.
//! Every index is documented in `docs/driving.md` at the workspace root.

use std::ops::Range;

use super::map::wrap_angle;
use super::scene::{Lidar, Scene};

/// Lidar beams (240 over 360 degrees, beam 0 straight ahead, counter-clockwise).
pub const LIDAR: Range<usize> = 0..240;
/// Ego state (9 values).
pub const EGO: Range<usize> = 240..249;
/// Navigation: next two checkpoints, 5 values each.
pub const NAV: Range<usize> = 249..259;
/// Observation size.
pub const OBS_DIM: usize = 259;

/// Distance to the left road edge over the road width, in `[0, 1]`.
pub const EGO_LEFT_EDGE: usize = 240;
/// Distance to the right road edge over the road width, in `[0, 1]`.
pub const EGO_RIGHT_EDGE: usize = 241;
/// Heading error to the lane over pi, in `[-1, 1]` (positive: pointing left of the lane).
pub const EGO_HEADING_ERR: usize = 242;
/// Forward speed over the top speed, in `[-1, 1]`.
pub const EGO_SPEED: usize = 243;
/// Steering angle over the steering limit, in `[-1, 1]`.
pub const EGO_STEER: usize = 244;
/// Last steering action, in `[-1, 1]`.
pub const EGO_LAST_STEER: usize = 245;
/// Last throttle/brake action, in `[-1, 1]`.
pub const EGO_LAST_PEDAL: usize = 246;
/// Yaw rate over [`YAW_RATE_SCALE`], in `[-1, 1]`.
pub const EGO_YAW_RATE: usize = 247;
/// Lateral offset from the current lane's centre over half a lane width, in `[-1, 1]`.
pub const EGO_LANE_OFFSET: usize = 248;

/// Values per navigation checkpoint.
pub const NAV_PER_CHECKPOINT: usize = 5;
/// Yaw rate normalisation (rad/s).
pub const YAW_RATE_SCALE: f32 = 2.0;
/// Checkpoint position normalisation (m).
pub const NAV_POS_SCALE: f32 = 50.0;
/// Checkpoint arc-distance normalisation (m).
pub const NAV_DIST_SCALE: f32 = 200.0;
/// Curvature normalisation: the tightest default radius (m).
pub const NAV_RADIUS_SCALE: f32 = 30.0;

/// Lower and upper bounds of each value.
pub fn bounds() -> (Vec<f32>, Vec<f32>) {
    let mut low = vec![-1.0; OBS_DIM];
    let high = vec![1.0; OBS_DIM];
    for i in LIDAR.chain([EGO_LEFT_EDGE, EGO_RIGHT_EDGE]) {
        low[i] = 0.0;
    }
    for c in 0..2 {
        low[NAV.start + c * NAV_PER_CHECKPOINT + 4] = 0.0;
    }
    (low, high)
}

/// Fills `out[..OBS_DIM]` from the scene.
pub fn write(scene: &Scene, lidar: &Lidar, out: &mut [f32]) {
    lidar.scan(scene, &mut out[LIDAR]);
    let map = &scene.map;
    let f = scene.ego.frenet;
    let width = 2.0 * map.half_width();
    let (p, psi, _, yaw_rate) = scene.ego_kinematics();
    let e = &mut out[EGO];
    e[0] = ((map.half_width() - f.d) / width).clamp(0.0, 1.0);
    e[1] = ((map.half_width() + f.d) / width).clamp(0.0, 1.0);
    e[2] = wrap_angle(psi - f.heading) / std::f32::consts::PI;
    e[3] = (scene.ego_speed() / scene.vehicle.max_speed).clamp(-1.0, 1.0);
    e[4] = (scene.ego.steer / scene.vehicle.max_steer_deg.to_radians()).clamp(-1.0, 1.0);
    e[5] = scene.ego.last_action[0];
    e[6] = scene.ego.last_action[1];
    e[7] = (yaw_rate / YAW_RATE_SCALE).clamp(-1.0, 1.0);
    let lane = map.lane_of(f.d);
    e[8] = ((f.d - map.lane_center(lane)) / (0.5 * map.lane_width)).clamp(-1.0, 1.0);
    // Checkpoints: the ends of the current and the next block (the destination when
    // the route has no more blocks).
    let nav = &mut out[NAV];
    let b0 = map.block_at(f.s.max(0.0));
    let (sn, cs) = psi.sin_cos();
    nav.fill(0.0);
    for c in 0..2 {
        let Some(&block) = map
            .blocks
            .get((b0 + c).min(map.blocks.len().saturating_sub(1)))
        else {
            break;
        };
        let target = block.s1.min(map.dest_s);
        let (q, _) = map.pose(target, 0.0);
        let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
        let o = &mut nav[c * NAV_PER_CHECKPOINT..(c + 1) * NAV_PER_CHECKPOINT];
        o[0] = ((dx * cs + dy * sn) / NAV_POS_SCALE).clamp(-1.0, 1.0);
        o[1] = ((-dx * sn + dy * cs) / NAV_POS_SCALE).clamp(-1.0, 1.0);
        let first = map.piece_at(block.s0);
        let last = map.piece_at(block.s1 - 1e-3);
        let k = map
            .pieces
            .get(first..=last.max(first))
            .unwrap_or(&[])
            .iter()
            .map(|p| p.curvature)
            .find(|k| *k != 0.0)
            .unwrap_or(0.0);
        o[2] = (k * NAV_RADIUS_SCALE).clamp(-1.0, 1.0);
        let (_, h0) = map.pose(block.s0, 0.0);
        let (_, h1) = map.pose(block.s1 - 1e-3, 0.0);
        o[3] = wrap_angle(h1 - h0) / std::f32::consts::PI;
        o[4] = ((target - f.s) / NAV_DIST_SCALE).clamp(0.0, 1.0);
    }
}
