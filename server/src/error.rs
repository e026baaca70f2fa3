//! The one error type of the services, and the one table that maps it to
//! gRPC status codes (and back, for zenoh replies that carry a code name).

use std::path::PathBuf;

use tonic::Code;

/// What a service can refuse or fail at.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed: wrong lengths, NaN or inf, empty batch, not protobuf.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// The request is larger than the service accepts, or its queue is full.
    #[error("resource exhausted: {0}")]
    ResourceExhausted(String),
    /// An unknown run id or env id.
    #[error("not found: {0}")]
    NotFound(String),
    /// The request does not fit the state it is sent to (a step of an env
    /// that was given no action: before its reset, or after its episode ended).
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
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
    /// Reading or writing a file (checkpoint, run directory) failed.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file or directory involved.
        path: PathBuf,
        /// The underlying error: in the message (which a gRPC status carries),
        /// not as a source too, or a CLI's error chain would print it twice.
        error: std::io::Error,
    },
    /// Transport setup or use failed (binding, zenoh session, a put).
    #[error("transport: {0}")]
    Transport(String),
    /// A bug: a thread could not start, a task panicked.
    #[error("internal: {0}")]
    Internal(String),
}

/// Result alias for the services.
pub type Result<T, E = ServiceError> = std::result::Result<T, E>;

/// Every gRPC code a [`ServiceError`] maps to, with the name zenoh error
/// replies carry (`CODE: message`); the one table both transports use.
const CODE_NAMES: [(Code, &str); 8] = [
    (Code::InvalidArgument, "INVALID_ARGUMENT"),
    (Code::FailedPrecondition, "FAILED_PRECONDITION"),
    (Code::ResourceExhausted, "RESOURCE_EXHAUSTED"),
    (Code::NotFound, "NOT_FOUND"),
    (Code::Unavailable, "UNAVAILABLE"),
    (Code::DeadlineExceeded, "DEADLINE_EXCEEDED"),
    (Code::Aborted, "ABORTED"),
    (Code::Internal, "INTERNAL"),
];

impl ServiceError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            error: source,
        }
    }

    /// The gRPC code of this error.
    pub fn code(&self) -> Code {
        match self {
            Self::InvalidArgument(_) => Code::InvalidArgument,
            Self::ResourceExhausted(_) => Code::ResourceExhausted,
            Self::NotFound(_) => Code::NotFound,
            Self::FailedPrecondition(_) => Code::FailedPrecondition,
            Self::Unavailable(_) => Code::Unavailable,
            Self::DeadlineExceeded(_) => Code::DeadlineExceeded,
            Self::OutOfOrder(_) => Code::Aborted,
            Self::Core(_) | Self::Io { .. } | Self::Transport(_) | Self::Internal(_) => {
                Code::Internal
            }
        }
    }

    /// The error a peer reported with `code` and `message` (the inverse of [`ServiceError::code`]).
    pub fn from_code(code: Code, message: String) -> Self {
        match code {
            Code::InvalidArgument => Self::InvalidArgument(message),
            Code::ResourceExhausted => Self::ResourceExhausted(message),
            Code::NotFound => Self::NotFound(message),
            Code::FailedPrecondition => Self::FailedPrecondition(message),
            Code::Unavailable => Self::Unavailable(message),
            Code::DeadlineExceeded => Self::DeadlineExceeded(message),
            Code::Aborted => Self::OutOfOrder(message),
            _ => Self::Transport(message),
        }
    }

    /// A refusal of bad input (counted by the services), as opposed to a failure.
    pub fn is_refusal(&self) -> bool {
        matches!(
            self,
            Self::InvalidArgument(_) | Self::ResourceExhausted(_) | Self::NotFound(_)
        )
    }

    /// A failure that may pass by itself (a peer not there yet or paused, a full
    /// queue, a dropped link): worth trying again after a wait, unlike bad input or
    /// a bug here. A peer's own INTERNAL reply reads as [`ServiceError::Transport`]
    /// ([`ServiceError::from_reply`]), so it is tried again too, a bounded number of times.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            Self::Unavailable(_)
                | Self::Transport(_)
                | Self::DeadlineExceeded(_)
                | Self::ResourceExhausted(_)
        )
    }

    /// `CODE: message`, the text of a zenoh error reply.
    pub fn to_reply(&self) -> String {
        let code = self.code();
        let name = CODE_NAMES
            .iter()
            .find(|(c, _)| *c == code)
            .map_or("INTERNAL", |(_, n)| n);
        format!("{name}: {self}")
    }

    /// Reads a zenoh error reply written by [`ServiceError::to_reply`].
    pub fn from_reply(text: &str) -> Self {
        let (name, message) = text.split_once(": ").unwrap_or(("INTERNAL", text));
        let code = CODE_NAMES
            .iter()
            .find(|(_, n)| *n == name)
            .map_or(Code::Internal, |(c, _)| *c);
        match code {
            Code::Internal => Self::Transport(text.to_string()),
            code => Self::from_code(code, message.to_string()),
        }
    }
}

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        tonic::Status::new(e.code(), e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_io_error_says_its_cause_once_in_a_chain() {
        let e = ServiceError::io(
            "/runs/x",
            std::io::Error::new(std::io::ErrorKind::StorageFull, "no space left"),
        );
        assert_eq!(e.to_string(), "/runs/x: no space left");
        // A chain printer (anyhow's `{:#}`) walks the sources: none repeats it.
        assert!(std::error::Error::source(&e).is_none());
    }

    #[test]
    fn zenoh_replies_carry_the_grpc_code_both_ways() {
        let errors = [
            ServiceError::InvalidArgument("x".into()),
            ServiceError::ResourceExhausted("x".into()),
            ServiceError::NotFound("x".into()),
            ServiceError::FailedPrecondition("x".into()),
            ServiceError::Unavailable("x".into()),
            ServiceError::DeadlineExceeded("x".into()),
            ServiceError::OutOfOrder("x".into()),
        ];
        for e in errors {
            let back = ServiceError::from_reply(&e.to_reply());
            assert_eq!(back.code(), e.code(), "{e}");
        }
        let io = ServiceError::io("/x", std::io::Error::other("disk full"));
        assert_eq!(tonic::Status::from(io).code(), Code::Internal);
        assert!(matches!(
            ServiceError::from_reply("garbage"),
            ServiceError::Transport(_)
        ));
    }
}
