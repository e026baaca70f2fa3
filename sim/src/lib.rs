//! Environments for ts2c behind one batched trait, and the local training loop.
//!
//! Central types: [`BatchedEnv`] (reset(seed) / step(actions) over N envs with
//! observation and action spaces), [`Pendulum`] (gymnasium's Pendulum-v1,
//! exactly), [`driving::DrivingEnv`] (top-down driving scenes on rapier2d) and
//! [`train::train_sac`] (a synchronous SAC loop for checks of the learning core). Environments never touch the network; the distributed worker
//! loop lives with the services.

pub mod driving;
pub mod env;
pub mod error;
pub mod pendulum;
pub mod pendulum_teacher;
pub mod plot;
pub mod train;
pub mod train_ppo;

pub use env::{BatchedEnv, BoxSpace, StepBatch};
pub use error::{Error, Result};
pub use pendulum::Pendulum;
