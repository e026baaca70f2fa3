//! The one error type of the learning core.

/// What can go wrong in the learning core.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is out of range or inconsistent.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// Data has the wrong length or dimensions for the net or store it meets.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// A value that must be finite is NaN or infinite.
    #[error("non-finite value: {0}")]
    NonFinite(String),
    /// Reading or writing a checkpoint or replay file failed.
    #[error("i/o error on {path}: {source}")]
    Io {
        /// The file involved.
        path: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A checkpoint or replay file is malformed or from an incompatible run.
    #[error("bad file format: {0}")]
    Format(String),
}

/// Result alias for the learning core.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.display().to_string(),
            source,
        }
    }
}
