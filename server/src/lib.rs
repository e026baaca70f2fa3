//! ts2c services: a run's roles (arbiter, learner, simulator workers) as a
//! library, joined over zenoh and served over gRPC. The `ts2c` binary
//! (`server/cmd/`) is glue over it.
//!
//! # Layout
//!
//! Each layer is a folder and depends only on those above it in this list:
//! - [`roles`]: domain logic, no I/O: [`roles::arbiter::Arbiter`] (teacher,
//!   Q-ensemble, rule), [`roles::learner::Learner`] (replay, SAC student),
//!   [`roles::worker::Worker`] (envs, local policy), tasks and teachers, checkpoints;
//! - [`service`]: each role on its own thread behind a bounded queue
//!   ([`service::ArbiterHandle`], [`service::LearnerHandle`]) and the external
//!   teacher's [`service::TeacherLink`];
//! - [`wire`]: every protobuf <-> domain conversion and every check of outside input;
//! - [`grpc`] and [`zenoh`]: transport adapters (all zenoh keys in [`zenoh::keys`]);
//! - [`run`]: the role loops, the one assembly of a run, recorder, evaluation, report;
//! - [`experiment`]: sweeps of runs over seeds and settings, their summaries and
//!   figures ([`plot`]).
//!
//! A transition's path: `run::worker` (a `roles::worker::Worker` step) ->
//! `wire::transitions` -> `zenoh::outbox` -> `run::learner` -> `wire::transitions`
//! -> `service::LearnerHandle` -> `roles::learner::Learner::push`; what was stored
//! goes on to `ts2c/<run>/stored` -> `run::arbiter` -> the ensemble.
//!
//! Bad input is answered with a gRPC status (or its zenoh twin) and counted; it
//! never reaches a role. The library does not depend on clap, anyhow or indicatif.

pub mod error;
pub mod experiment;
pub mod fuzzing;
pub mod grpc;
pub mod plot;
pub mod roles;
pub mod run;
pub mod service;
pub mod stop;
pub mod web;
pub mod wire;
pub mod zenoh;

pub use error::{Result, ServiceError};
