//! The domain logic of a run's three roles, with no I/O: the [`arbiter`]
//! (teacher, Q-ensemble, intervention rule, the [`calibration`] of its
//! thresholds), the [`learner`] (replay store and
//! SAC student) and the [`worker`] (a batch of environments and the student's
//! local policy), plus what they share: the [`streams`] of transitions of a batch of envs (a remote client's
//! too, through an [`env_session`]), the [`task`]s and their teachers, the
//! [`transition`] they pass around and the [`checkpoint`] shape.
//!
//! Nothing here may use tokio, zenoh, tonic or protobuf types: the layers
//! above (`service`, `wire`, `grpc`, `zenoh`, `run`) put these objects on
//! threads and behind transports.

pub mod arbiter;
pub mod calibration;
pub mod checkpoint;
pub mod env_session;
pub mod learner;
pub mod streams;
pub mod task;
pub mod transition;
pub mod worker;
