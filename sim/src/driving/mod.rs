//! Top-down driving scenes on rapier2d, shaped like MetaDrive: procedural maps,
//! IDM traffic and obstacles, a 259-value lidar observation, reward and cost,
//! rule-based teachers, evaluation, rendering, geometry for live viewers and a
//! speed benchmark.
//!
//! Central types: [`Map`] (a seeded route with exact lane-frame projection),
//! [`Scene`] (the saveable world: map, agents, rapier bodies), [`DrivingEnv`]
//! (N scenes behind [`crate::BatchedEnv`]) and [`Teacher`] (rule-based drivers).
//! Design decision: the lidar ray-casts only agents whose bounding circle is in
//! range, and only along the beams that circle spans, so 240 beams cost a few
//! dozen ray casts; road edges enter the observation as lane-frame distances.

pub mod bench;
pub mod env;
pub mod eval;
pub mod map;
pub mod obs;
pub mod render;
pub mod scene;
pub mod teacher;
pub mod view;

pub use bench::{BenchReport, bench};
pub use env::{DrivingConfig, DrivingEnv, DrivingInfo, RewardConfig};
pub use eval::{EvalSummary, evaluate, evaluate_teacher};
pub use map::{Frenet, Map, MapConfig};
pub use obs::OBS_DIM;
pub use render::{
    Control, Frame, Recording, RenderConfig, record_shared_episode, render_frame, render_gif,
    render_png, save_gif, save_png,
};
pub use scene::{Agent, AgentId, AgentKind, Lidar, Scene, TrafficConfig, VehicleConfig};
pub use teacher::{RuleTeacher, Teacher};
pub use view::{BodyView, EgoView, PosesView, RoadView};

/// Time of one env step (s).
pub const STEP_DT: f32 = 0.1;

/// Training scene seeds.
pub const TRAIN_SEEDS: std::ops::Range<u64> = 0..100;
/// Held-out test scene seeds.
pub const TEST_SEEDS: std::ops::Range<u64> = 100..150;
/// Steps before a training episode is cut: 1000, the test horizon, on the
/// 2-core budget (a stalled student wastes at most 1000 of its steps per
/// episode; the rule teachers finish in about 600). The paper trains at 2000
/// (its appendix tables), which `deploy/configs/paper/` sets.
pub const TRAINING_HORIZON: u32 = 1000;
