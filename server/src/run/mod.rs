//! The loops that make a run, over zenoh: the arbiter's ([`arbiter`]), the
//! learner's ([`learner`]), the workers' ([`worker`]) and the remote envs' sessions
//! ([`remote_envs`]); the [`assembly`]
//! that builds, restores, spawns and exposes each role, used by both the
//! [`embedded`] run and the role processes; the [`recorder`] with its
//! [`evaluate`]-ion and [`report`]; and the run [`config`] every role reads,
//! from the TOML of [`config_file`]; the [`dir_lock`] that keeps a run's
//! directories to one process.

pub mod arbiter;
pub mod assembly;
pub mod baseline;
pub mod config;
pub mod config_file;
pub mod dir_lock;
pub mod embedded;
pub mod evaluate;
pub mod learner;
pub mod prometheus;
pub mod recorder;
pub mod remote_envs;
pub mod report;
pub mod scene_feed;
pub mod slots;
pub mod value_check;
pub mod worker;

pub use config::{Method, MissingWorker, Task, TrainConfig};
pub use embedded::train;
pub use recorder::Progress;
pub use report::RunReport;
