//! A driving scene as plain geometry for a live viewer (the browser's canvas):
//! the road as polylines once per episode, then the poses of the ego car and
//! the traffic each step. World coordinates in metres, y up, headings in
//! radians; serialised as JSON by whoever publishes it.

use serde::Serialize;

use super::map::Map;
use super::scene::{AgentKind, Scene};

/// Spacing of the road's polyline points (m).
const ROAD_STEP: f32 = 2.0;

/// The road of an episode.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RoadView {
    /// The left edge (`d = +half width`), from the start to the end.
    pub left: Vec<[f32; 2]>,
    /// The right edge.
    pub right: Vec<[f32; 2]>,
    /// The lines between lanes, one polyline each.
    pub lane_lines: Vec<Vec<[f32; 2]>>,
    /// The destination strip, a polygon.
    pub destination: Vec<[f32; 2]>,
}

impl RoadView {
    /// The road of `map`.
    pub fn of(map: &Map) -> Self {
        let n = (map.length() / ROAD_STEP).ceil() as usize;
        let line = |d: f32| -> Vec<[f32; 2]> {
            (0..=n)
                .map(|k| map.pose((k as f32 * ROAD_STEP).min(map.length()), d).0)
                .collect()
        };
        let hw = map.half_width();
        let destination = [
            (map.dest_s, hw),
            (map.dest_s + 1.0, hw),
            (map.dest_s + 1.0, -hw),
            (map.dest_s, -hw),
        ]
        .map(|(s, d)| map.pose(s, d).0)
        .to_vec();
        Self {
            left: line(hw),
            right: line(-hw),
            lane_lines: (1..map.lanes)
                .map(|lane| line(-hw + map.lane_width * lane as f32))
                .collect(),
            destination,
        }
    }
}

/// A traffic car or an obstacle.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BodyView {
    /// `car`, `slow_car`, `broken` or `cone`.
    pub kind: &'static str,
    /// Centre (m).
    pub x: f32,
    /// Centre (m).
    pub y: f32,
    /// Heading (rad).
    pub heading: f32,
    /// Half length (m).
    pub half_length: f32,
    /// Half width (m).
    pub half_width: f32,
}

/// The ego car.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EgoView {
    /// Centre (m).
    pub x: f32,
    /// Centre (m).
    pub y: f32,
    /// Heading (rad).
    pub heading: f32,
    /// Speed (m/s).
    pub speed: f32,
    /// Half length (m).
    pub half_length: f32,
    /// Half width (m).
    pub half_width: f32,
    /// It hit a car or an obstacle in the last step.
    pub crashed: bool,
}

/// The moving parts of a scene at one step.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PosesView {
    /// The ego car.
    pub ego: EgoView,
    /// Active traffic and obstacles.
    pub bodies: Vec<BodyView>,
}

impl PosesView {
    /// The poses in `scene`; `crashed` as the last step found it.
    pub fn of(scene: &Scene, crashed: bool) -> Self {
        let (p, heading, v, _) = scene.ego_kinematics();
        let bodies = scene
            .agents
            .iter()
            .filter(|a| a.active)
            .map(|a| {
                let (c, h) = scene.map.pose(a.s, a.d);
                BodyView {
                    kind: match a.kind {
                        AgentKind::Car if a.v0 < 6.0 => "slow_car",
                        AgentKind::Car => "car",
                        AgentKind::BrokenCar => "broken",
                        AgentKind::Cone => "cone",
                    },
                    x: c[0],
                    y: c[1],
                    heading: h,
                    half_length: a.half_length,
                    half_width: a.half_width,
                }
            })
            .collect();
        Self {
            ego: EgoView {
                x: p[0],
                y: p[1],
                heading,
                speed: v[0].hypot(v[1]),
                half_length: scene.vehicle.half_length,
                half_width: scene.vehicle.half_width,
                crashed,
            },
            bodies,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::driving::{DrivingConfig, DrivingEnv};

    #[test]
    fn the_road_and_the_poses_of_a_scene_are_where_the_map_puts_them() {
        let scene = DrivingEnv::build_scene(&DrivingConfig::training(), 3).unwrap();
        let road = RoadView::of(&scene.map);
        let hw = scene.map.half_width();
        assert_eq!(road.left.len(), road.right.len());
        assert_eq!(road.lane_lines.len(), scene.map.lanes - 1);
        // The first points of the edges are a road's width apart.
        let (l, r) = (road.left[0], road.right[0]);
        assert!(((l[0] - r[0]).hypot(l[1] - r[1]) - 2.0 * hw).abs() < 1e-3);
        let poses = PosesView::of(&scene, false);
        let (p, ..) = scene.ego_kinematics();
        assert_eq!([poses.ego.x, poses.ego.y], p);
        assert_eq!(
            poses.bodies.len(),
            scene.agents.iter().filter(|a| a.active).count()
        );
        let json = serde_json::to_string(&poses).unwrap();
        assert!(json.contains("\"ego\"") && json.contains("\"half_width\""));
    }
}
