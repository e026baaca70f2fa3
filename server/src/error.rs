//! The one error type of the services, and how it maps to gRPC status codes.

/// What a service can refuse or fail at.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed: wrong lengths, NaN or inf, empty batch.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// The request is larger than the service accepts, or its queue is full.
    #[error("resource exhausted: {0}")]
    ResourceExhausted(String),
    /// An unknown run id or env id.
    #[error("not found: {0}")]
    NotFound(String),
    /// The service is shutting down or its worker is gone.
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// The service did not answer in time.
    #[error("deadline exceeded: {0}")]
    DeadlineExceeded(String),
    /// Transitions arrived with a gap in their (worker, env) seqs: the missing
    /// ones must come first (they were lost in transit); nothing was stored.
    #[error("aborted: {0}")]
    OutOfOrder(String),
    /// The learning core failed (a bug or a bad checkpoint, not bad input).
    #[error(transparent)]
    Core(#[from] ts2c_core::Error),
    /// Transport setup failed (binding, zenoh session).
    #[error("transport: {0}")]
    Transport(String),
}

/// Result alias for the services.
pub type Result<T, E = ServiceError> = std::result::Result<T, E>;

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        let msg = e.to_string();
        match e {
            ServiceError::InvalidArgument(_) => tonic::Status::invalid_argument(msg),
            ServiceError::ResourceExhausted(_) => tonic::Status::resource_exhausted(msg),
            ServiceError::NotFound(_) => tonic::Status::not_found(msg),
            ServiceError::Unavailable(_) => tonic::Status::unavailable(msg),
            ServiceError::DeadlineExceeded(_) => tonic::Status::deadline_exceeded(msg),
            ServiceError::OutOfOrder(_) => tonic::Status::aborted(msg),
            ServiceError::Core(_) | ServiceError::Transport(_) => tonic::Status::internal(msg),
        }
    }
}
