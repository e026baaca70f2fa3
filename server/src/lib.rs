//! ts2c services: the arbiter (teacher, Q-ensemble, intervention rule) behind
//! gRPC and zenoh, and the pieces the `ts2c` binary is glued from.
//!
//! Central types: [`arbiter::Arbiter`] (domain logic, no I/O),
//! [`service::ArbiterHandle`] (the arbiter on its own thread behind a bounded
//! queue), [`grpc`] (tonic adapters, health, reflection) and [`convert`]
//! (every check of outside input, in one place). Bad input is answered with a
//! gRPC status and counted; it never reaches the arbiter or a replay store.

pub mod arbiter;
pub mod bus;
pub mod config;
pub mod convert;
pub mod embedded;
pub mod error;
pub mod grpc;
pub mod learner;
pub mod learner_service;
pub mod recorder;
pub mod service;
mod service_thread;
pub mod stop;
pub mod teacher_link;
pub mod worker;
pub mod zenoh_io;

pub use error::{Result, ServiceError};
