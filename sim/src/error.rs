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
    /// No valid map was found for a seed.
    #[error("no valid map for seed {seed} after {tries} tries")]
    MapGeneration {
        /// The seed.
        seed: u64,
        /// How many routes were tried (0 when a given map failed its check).
        tries: usize,
    },
    /// A teacher name is not one of the built-in ones.
    #[error("unknown teacher {0:?} (known: rule-low, rule-medium, rule-high)")]
    UnknownTeacher(String),
    /// Writing a file failed.
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    /// Encoding an image failed.
    #[error("image encoding: {0}")]
    Encode(String),
    /// The learning core refused something (shapes, checkpoint).
    #[error(transparent)]
    Core(#[from] ts2c_core::Error),
}

/// Result alias for the environments.
pub type Result<T, E = Error> = std::result::Result<T, E>;
