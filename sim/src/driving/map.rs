//! Procedural road maps from a seed: a route of blocks (straight, curve, S-bend)
//! along an exact reference line, with lane-frame projection `(s, d)`.
//!
//! The reference line is the road's centre line, made of analytic pieces (line
//! segments and circular arcs) so that arc length, headings and projections are
//! exact: a car driving the centre line covers exactly [`Map::route_length`].
//! Lateral offsets `d` are positive to the left of the driving direction; lane 0
//! is the rightmost lane.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};

/// Map generation parameters.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct MapConfig {
    /// Fewest blocks in a route. Default 3.
    pub min_blocks: usize,
    /// Most blocks in a route. Default 6.
    pub max_blocks: usize,
    /// Fewest lanes. Default 2.
    pub min_lanes: usize,
    /// Most lanes. Default 3.
    pub max_lanes: usize,
    /// Lane width (m). Default 3.5.
    pub lane_width: f32,
    /// Curve radius range on the centre line (m). Default 30..150.
    pub radius: (f32, f32),
    /// Curve angle range (degrees). Default 30..120.
    pub angle_deg: (f32, f32),
    /// Straight block length range (m). Default 40..120.
    pub straight_len: (f32, f32),
    /// Length of the first straight, where the ego car starts (m). Default 40.
    pub start_len: f32,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            min_blocks: 3,
            max_blocks: 6,
            min_lanes: 2,
            max_lanes: 3,
            lane_width: 3.5,
            radius: (30.0, 150.0),
            angle_deg: (30.0, 120.0),
            straight_len: (40.0, 120.0),
            start_len: 40.0,
        }
    }
}

impl MapConfig {
    /// Checks the ranges.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] when a range is empty or a value is not positive.
    pub fn validate(&self) -> Result<()> {
        let ok = self.min_blocks >= 1
            && self.min_blocks <= self.max_blocks
            && self.min_lanes >= 1
            && self.min_lanes <= self.max_lanes
            && self.lane_width > 0.0
            && self.radius.0 > 0.5 * self.lane_width * self.max_lanes as f32 + 1.0
            && self.radius.0 <= self.radius.1
            && self.angle_deg.0 > 0.0
            && self.angle_deg.0 <= self.angle_deg.1
            && self.angle_deg.1 <= 150.0
            && self.straight_len.0 > 0.0
            && self.straight_len.0 <= self.straight_len.1
            && self.start_len > 10.0;
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "map config out of range: {self:?}"
            )))
        }
    }
}

/// The kind of a route block.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum BlockKind {
    /// A straight road.
    Straight,
    /// A curve to the left.
    CurveLeft,
    /// A curve to the right.
    CurveRight,
    /// Two opposite curves in a row.
    SBend,
}

/// One block of a route: its kind and where it lies along the reference line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Block {
    /// What kind of block.
    pub kind: BlockKind,
    /// Arc length where the block starts (m).
    pub s0: f32,
    /// Arc length where it ends (m).
    pub s1: f32,
}

/// One analytic piece of the reference line: a segment (`curvature == 0`) or an arc.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Piece {
    /// Start point.
    pub p0: [f32; 2],
    /// Heading at the start (rad).
    pub psi0: f32,
    /// Signed curvature (1/m), positive to the left.
    pub curvature: f32,
    /// Arc length at the start (m).
    pub s0: f32,
    /// Length (m).
    pub len: f32,
}

impl Piece {
    /// The point at local arc length `u` and lateral offset `d`, and the heading there.
    #[inline]
    pub fn pose(&self, u: f32, d: f32) -> ([f32; 2], f32) {
        let psi = self.psi0 + self.curvature * u;
        let (s, c) = psi.sin_cos();
        let [x, y] = if self.curvature == 0.0 {
            let (s0, c0) = self.psi0.sin_cos();
            [self.p0[0] + c0 * u, self.p0[1] + s0 * u]
        } else {
            let (s0, c0) = self.psi0.sin_cos();
            let k = self.curvature;
            [self.p0[0] + (s - s0) / k, self.p0[1] - (c - c0) / k]
        };
        ([x - s * d, y + c * d], psi)
    }

    /// Projects a point: local arc length `u` (unclamped) and lateral offset `d`.
    #[inline]
    pub fn project(&self, q: [f32; 2]) -> (f32, f32) {
        let (s0, c0) = self.psi0.sin_cos();
        if self.curvature == 0.0 {
            let (dx, dy) = (q[0] - self.p0[0], q[1] - self.p0[1]);
            (dx * c0 + dy * s0, -dx * s0 + dy * c0)
        } else {
            let k = self.curvature;
            let r0 = 1.0 / k;
            // Centre = p0 + n0 / k with n0 the left normal.
            let (cx, cy) = (self.p0[0] - s0 * r0, self.p0[1] + c0 * r0);
            let (vx, vy) = (q[0] - cx, q[1] - cy);
            let r = (vx * vx + vy * vy).sqrt();
            // The reference point at heading psi is c + (sin psi, -cos psi) / k.
            let phi = if k > 0.0 {
                vx.atan2(-vy)
            } else {
                (-vx).atan2(vy)
            };
            let dpsi = wrap_angle(phi - self.psi0);
            let mut u = dpsi / k;
            // Take the branch nearest the piece, so points just before its start read u < 0.
            let turn = std::f32::consts::TAU / k.abs();
            if u > self.len + 0.5 * (turn - self.len) {
                u -= turn;
            } else if u < -0.5 * (turn - self.len) {
                u += turn;
            }
            (u, k.signum() * (r0.abs() - r))
        }
    }
}

/// Wraps an angle into `(-pi, pi]`.
#[inline]
pub fn wrap_angle(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w <= -PI { w + TAU } else { w }
}

/// A point in the lane frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Frenet {
    /// Arc length along the reference line (m).
    pub s: f32,
    /// Lateral offset, positive to the left (m).
    pub d: f32,
    /// Heading of the reference line at `s` (rad).
    pub heading: f32,
    /// Index of the piece that holds `s` (a hint for the next projection).
    pub piece: usize,
}

/// A road: reference line, lanes, blocks and destination.
#[derive(Clone, Debug, PartialEq)]
pub struct Map {
    /// The seed the map came from.
    pub seed: u64,
    /// Pieces of the reference line, in order.
    pub pieces: Vec<Piece>,
    /// Route blocks, in order.
    pub blocks: Vec<Block>,
    /// Number of lanes.
    pub lanes: usize,
    /// Lane width (m).
    pub lane_width: f32,
    /// Arc length where the ego car starts (m).
    pub start_s: f32,
    /// Arc length of the destination (m).
    pub dest_s: f32,
}

/// How far beyond the destination the road goes on (m), so cars near it stay on the map.
const RUN_OUT: f32 = 20.0;
/// Arc length of the ego's start from the beginning of the road (m).
const START_S: f32 = 10.0;
/// Spacing of the samples of the overlap check (m).
const CHECK_STEP: f32 = 4.0;
/// Separation in arc length beyond which two samples must be apart (m).
const CHECK_ARC: f32 = 40.0;
/// Clearance kept between two stretches of road that are far apart along the route (m).
const CHECK_CLEARANCE: f32 = 6.0;
/// Distance off the road beyond which a projection double-checks its piece (m).
const FAR: f32 = 10.0;
/// Tries before map generation gives up on a seed.
const MAX_TRIES: usize = 64;

impl Map {
    /// Builds the map of `seed`: the first valid route among deterministic tries.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] on a bad config, [`Error::MapGeneration`] when no valid
    /// route was found (never seen with the default config).
    pub fn generate(seed: u64, cfg: &MapConfig) -> Result<Self> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d61_705f_7365_6564);
        for _ in 0..MAX_TRIES {
            let map = Self::sample(seed, cfg, &mut rng);
            if map.validate().is_ok() {
                return Ok(map);
            }
        }
        Err(Error::MapGeneration {
            seed,
            tries: MAX_TRIES,
        })
    }

    /// A straight road of `length` metres (start to destination) with `lanes` lanes.
    pub fn straight(lanes: usize, length: f32, lane_width: f32) -> Self {
        let mut b = Builder::default();
        b.line(START_S + length + RUN_OUT);
        let blocks = vec![Block {
            kind: BlockKind::Straight,
            s0: 0.0,
            s1: b.s,
        }];
        Self {
            seed: 0,
            pieces: b.pieces,
            blocks,
            lanes,
            lane_width,
            start_s: START_S,
            dest_s: START_S + length,
        }
    }

    fn sample(seed: u64, cfg: &MapConfig, rng: &mut ChaCha8Rng) -> Self {
        let n_blocks = rng.random_range(cfg.min_blocks..=cfg.max_blocks);
        let lanes = rng.random_range(cfg.min_lanes..=cfg.max_lanes);
        let mut b = Builder::default();
        let mut blocks = Vec::with_capacity(n_blocks);
        // The first block is a straight where the ego starts.
        b.line(cfg.start_len);
        blocks.push(Block {
            kind: BlockKind::Straight,
            s0: 0.0,
            s1: b.s,
        });
        let radius = |rng: &mut ChaCha8Rng| rng.random_range(cfg.radius.0..=cfg.radius.1);
        let angle = |rng: &mut ChaCha8Rng| {
            rng.random_range(cfg.angle_deg.0..=cfg.angle_deg.1)
                .to_radians()
        };
        for _ in 1..n_blocks {
            let s0 = b.s;
            let kind = match rng.random_range(0..4u8) {
                0 => BlockKind::Straight,
                1 => BlockKind::CurveLeft,
                2 => BlockKind::CurveRight,
                _ => BlockKind::SBend,
            };
            match kind {
                BlockKind::Straight => {
                    b.line(rng.random_range(cfg.straight_len.0..=cfg.straight_len.1))
                }
                BlockKind::CurveLeft => b.arc(radius(rng), angle(rng)),
                BlockKind::CurveRight => b.arc(radius(rng), -angle(rng)),
                BlockKind::SBend => {
                    let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                    let (r, a) = (radius(rng), angle(rng).min(90f32.to_radians()));
                    b.arc(r, sign * a);
                    b.line(10.0);
                    b.arc(r, -sign * a);
                }
            }
            blocks.push(Block { kind, s0, s1: b.s });
        }
        let dest_s = b.s;
        b.line(RUN_OUT);
        if let Some(last) = blocks.last_mut() {
            last.s1 = b.s;
        }
        Self {
            seed,
            pieces: b.pieces,
            blocks,
            lanes,
            lane_width: cfg.lane_width,
            start_s: START_S,
            dest_s,
        }
    }

    /// Checks that the road never overlaps itself and the destination lies on it.
    ///
    /// # Errors
    /// [`Error::MapGeneration`] when it does not hold.
    pub fn validate(&self) -> Result<()> {
        let bad = Error::MapGeneration {
            seed: self.seed,
            tries: 0,
        };
        if self.pieces.is_empty()
            || self.dest_s <= self.start_s
            || self.dest_s.is_nan()
            || self.dest_s > self.length()
        {
            return Err(bad);
        }
        let half = self.half_width();
        if self
            .pieces
            .iter()
            .any(|p| p.curvature.abs() * (half + 1.0) >= 1.0)
        {
            return Err(bad);
        }
        let n = (self.length() / CHECK_STEP) as usize + 1;
        let pts: Vec<[f32; 2]> = (0..n)
            .map(|i| self.pose(i as f32 * CHECK_STEP, 0.0).0)
            .collect();
        let min_d = 2.0 * half + CHECK_CLEARANCE;
        let skip = (CHECK_ARC / CHECK_STEP) as usize;
        for i in 0..n {
            for j in i + skip..n {
                let (dx, dy) = (pts[i][0] - pts[j][0], pts[i][1] - pts[j][1]);
                if dx * dx + dy * dy < min_d * min_d {
                    return Err(bad);
                }
            }
        }
        Ok(())
    }

    /// Total length of the reference line (m), a little past the destination.
    pub fn length(&self) -> f32 {
        self.pieces.last().map_or(0.0, |p| p.s0 + p.len)
    }

    /// Length of the route from the ego's start to the destination (m).
    pub fn route_length(&self) -> f32 {
        self.dest_s - self.start_s
    }

    /// Half the road's width (m).
    pub fn half_width(&self) -> f32 {
        0.5 * self.lanes as f32 * self.lane_width
    }

    /// Lateral offset of lane `lane`'s centre (m); lane 0 is the rightmost.
    pub fn lane_center(&self, lane: usize) -> f32 {
        -self.half_width() + self.lane_width * (lane as f32 + 0.5)
    }

    /// The lane whose band holds lateral offset `d` (clamped to the road).
    pub fn lane_of(&self, d: f32) -> usize {
        let k = ((d + self.half_width()) / self.lane_width).floor();
        (k.max(0.0) as usize).min(self.lanes.saturating_sub(1))
    }

    /// Index of the piece holding arc length `s` (clamped to the road).
    pub fn piece_at(&self, s: f32) -> usize {
        let i = self.pieces.partition_point(|p| p.s0 <= s);
        i.saturating_sub(1)
    }

    /// World position and heading at arc length `s` and lateral offset `d`.
    pub fn pose(&self, s: f32, d: f32) -> ([f32; 2], f32) {
        match self.pieces.get(self.piece_at(s)) {
            Some(p) => p.pose(s - p.s0, d),
            None => ([0.0, d], 0.0),
        }
    }

    /// Projects a world point into the lane frame, searching from piece `hint` outwards
    /// (pass the previous [`Frenet::piece`]; any index works, a near one is faster).
    pub fn project(&self, q: [f32; 2], hint: usize) -> Frenet {
        let Some(last) = self.pieces.len().checked_sub(1) else {
            return Frenet::default();
        };
        let mut i = hint.min(last);
        // Walk towards the piece whose range holds the projection; pieces are long
        // compared with a step, so this ends after one or two moves.
        for _ in 0..self.pieces.len() {
            let p = &self.pieces[i];
            let (u, _) = p.project(q);
            if u < 0.0 && i > 0 {
                let prev = &self.pieces[i - 1];
                let (up, _) = prev.project(q);
                if up <= prev.len {
                    i -= 1;
                    continue;
                }
                break;
            }
            if u > p.len && i < last {
                let next = &self.pieces[i + 1];
                let (un, _) = next.project(q);
                if un >= 0.0 {
                    i += 1;
                    continue;
                }
            }
            break;
        }
        let f = self.frenet_on(i, q);
        let (back, _) = self.pose(f.s, f.d);
        let inside = f.s >= 0.0 && f.s <= self.length();
        if inside
            && f.d.abs() <= self.half_width() + FAR
            && (back[0] - q[0]).hypot(back[1] - q[1]) < 0.5
        {
            return f;
        }
        // Far from where the walk ended (a stale hint): take the nearest piece.
        let mut best = (f32::INFINITY, f);
        for j in 0..self.pieces.len() {
            let p = &self.pieces[j];
            let (u, d) = p.project(q);
            let (c, _) = p.pose(u.clamp(0.0, p.len), 0.0);
            let dist = (c[0] - q[0]).hypot(c[1] - q[1]).max(d.abs());
            if dist < best.0 {
                best = (dist, self.frenet_on(j, q));
            }
        }
        best.1
    }

    fn frenet_on(&self, i: usize, q: [f32; 2]) -> Frenet {
        let p = &self.pieces[i];
        let (u, d) = p.project(q);
        let last = self.pieces.len() - 1;
        let u = if i == 0 || i == last {
            u
        } else {
            u.clamp(0.0, p.len)
        };
        Frenet {
            s: p.s0 + u,
            d,
            heading: p.psi0 + p.curvature * u.clamp(0.0, p.len),
            piece: i,
        }
    }

    /// Signed curvature of the reference line at `s` (1/m).
    pub fn curvature(&self, s: f32) -> f32 {
        self.pieces
            .get(self.piece_at(s))
            .map_or(0.0, |p| p.curvature)
    }

    /// Index of the block holding arc length `s`.
    pub fn block_at(&self, s: f32) -> usize {
        self.blocks.partition_point(|b| b.s0 <= s).saturating_sub(1)
    }
}

/// Appends pieces head to tail.
#[derive(Default)]
struct Builder {
    pieces: Vec<Piece>,
    p: [f32; 2],
    psi: f32,
    s: f32,
}

impl Builder {
    fn push(&mut self, curvature: f32, len: f32) {
        let piece = Piece {
            p0: self.p,
            psi0: self.psi,
            curvature,
            s0: self.s,
            len,
        };
        let (p, psi) = piece.pose(len, 0.0);
        self.pieces.push(piece);
        self.p = p;
        self.psi = psi;
        self.s += len;
    }

    fn line(&mut self, len: f32) {
        // Merge with a straight before, so projection never meets two collinear pieces.
        if let Some(last) = self.pieces.last_mut()
            && last.curvature == 0.0
        {
            last.len += len;
            let (p, _) = last.pose(last.len, 0.0);
            self.p = p;
            self.s += len;
            return;
        }
        self.push(0.0, len);
    }

    /// An arc of `radius` turning by `angle` (positive = left).
    fn arc(&mut self, radius: f32, angle: f32) {
        self.push(angle.signum() / radius, radius * angle.abs());
    }
}
