//! The client's error: one variant per way a call can fail, carrying the server's message.

use thiserror::Error;
use tonic::Code;

#[derive(Debug, Error)]
pub enum ClientError {
    /// The address is malformed or the server cannot be reached (after retries).
    #[error("cannot reach the server: {0}")]
    Connect(String),
    /// The server refused the request's content; the message names the field.
    #[error("{0}")]
    InvalidArgument(String),
    #[error("missing or wrong API key: {0}")]
    Unauthenticated(String),
    #[error("not found: {0}")]
    NotFound(String),
    /// Full request queue or a message over the size cap: back off and retry.
    #[error("server overloaded: {0}")]
    Overloaded(String),
    #[error("deadline exceeded: {0}")]
    DeadlineExceeded(String),
    /// The server is shutting down or the connection broke (after retries).
    #[error("server unavailable: {0}")]
    Unavailable(String),
    /// Anything else the server answered, with its status code.
    #[error("server error ({code:?}): {message}")]
    Server { code: Code, message: String },
    /// An answer that does not hold what the API promises.
    #[error("malformed answer: {0}")]
    Protocol(String),
    /// The input could not be prepared (e.g. JPEG encoding failed).
    #[error("{0}")]
    Input(String),
}

impl From<tonic::Status> for ClientError {
    fn from(s: tonic::Status) -> Self {
        let m = s.message().to_string();
        // A connection that broke under a call (the server went away) comes back from
        // tonic as UNKNOWN with the transport error as its source.
        let broken_connection = std::error::Error::source(&s)
            .is_some_and(|e| e.downcast_ref::<tonic::transport::Error>().is_some());
        if s.code() == Code::Unknown && broken_connection {
            return ClientError::Unavailable(m);
        }
        match s.code() {
            Code::InvalidArgument => ClientError::InvalidArgument(m),
            Code::Unauthenticated => ClientError::Unauthenticated(m),
            Code::NotFound => ClientError::NotFound(m),
            Code::ResourceExhausted => ClientError::Overloaded(m),
            Code::DeadlineExceeded => ClientError::DeadlineExceeded(m),
            // tonic reports its own client-side timeout as CANCELLED "Timeout expired".
            Code::Cancelled if m.contains("Timeout expired") => ClientError::DeadlineExceeded(m),
            Code::Unavailable => ClientError::Unavailable(m),
            code => ClientError::Server { code, message: m },
        }
    }
}

impl ClientError {
    /// A short, bounded name for reports (`errors by kind`).
    pub fn kind(&self) -> &'static str {
        match self {
            ClientError::Connect(_) => "connect",
            ClientError::InvalidArgument(_) => "invalid_argument",
            ClientError::Unauthenticated(_) => "unauthenticated",
            ClientError::NotFound(_) => "not_found",
            ClientError::Overloaded(_) => "overloaded",
            ClientError::DeadlineExceeded(_) => "deadline_exceeded",
            ClientError::Unavailable(_) => "unavailable",
            ClientError::Server { .. } => "server",
            ClientError::Protocol(_) => "protocol",
            ClientError::Input(_) => "input",
        }
    }

    /// Whether retrying the same call may succeed: the connection failed, not the request.
    pub fn is_transient(&self) -> bool {
        matches!(self, ClientError::Connect(_) | ClientError::Unavailable(_))
    }
}
