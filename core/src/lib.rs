//! The learning core of ts2c: everything that is math, nothing that is I/O.
//!
//! Central types: [`Mlp`] (dense ReLU nets over a GEMM kernel), [`SquashedGaussian`]
//! (the tanh-Gaussian policy), [`Sac`] (the student, with the TS2C intervention
//! penalty), [`QEnsemble`] (the teacher's value ensemble), the intervention rules
//! behind [`InterventionRule`], the [`ReplayStore`] ring and safetensors checkpoints.
//! This crate must not depend on tokio, tonic, zenoh or rapier: services and
//! environments build on it, never the reverse.
//! Every net is generic over [`Real`] so the same code runs in `f64` against the
//! torch/SB3 reference values and in `f32` for training.

pub mod adam;
pub mod batch;
pub mod bc;
pub mod checkpoint;
pub mod egpo;
pub mod ensemble;
pub mod error;
pub mod intervention;
mod linalg;
pub mod mlp;
mod parallel;
pub mod policy;
pub mod ppo;
pub mod real;
pub mod replay;
pub mod sac;

pub use adam::{Adam, AdamConfig};
pub use batch::Batch;
pub use checkpoint::Checkpoint;
pub use egpo::{EgpoConfig, PidLagrangian};
pub use ensemble::{EnsembleConfig, EnsembleValues, NextAction, QEnsemble};
pub use error::{Error, Result};
pub use intervention::{
    Branch, Decision, DecisionQuery, InterventionRule, RuleConfig, TeacherGaussian,
};
pub use mlp::{Mlp, MlpCache, MlpShape};
pub use policy::{PolicyCache, PolicyConfig, SquashedGaussian};
pub use real::Real;
pub use replay::{ReplayStore, Transition};
pub use sac::{Critic, EgpoTerms, Sac, SacConfig, SacStats};
