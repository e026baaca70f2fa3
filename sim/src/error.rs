//! The one error type of the environments.

/// What can go wrong when driving an environment.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An action batch has the wrong length or a non-finite entry.
    #[error("bad action: {0}")]
    BadAction(String),
    /// `step` was called before `reset`.
    #[error("environment stepped before reset")]
    NotReset,
    /// A configuration value is out of range.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// The learning core refused something (shapes, checkpoint).
    #[error(transparent)]
    Core(#[from] ts2c_core::Error),
}

/// Result alias for the environments.
pub type Result<T, E = Error> = std::result::Result<T, E>;
