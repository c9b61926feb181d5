//! The engine's error: one enum that each transport maps once to its status codes.

use thiserror::Error;

use crate::model::ModelError;

#[derive(Debug, Error)]
pub enum EngineError {
    /// Bad client input; `field` names it.
    #[error("invalid {field}: {message}")]
    InvalidInput { field: String, message: String },
    #[error("unknown session `{0}`")]
    SessionNotFound(String),
    /// The request queue is full, or every session slot is busy.
    #[error("overloaded: {0}")]
    Overloaded(String),
    #[error("deadline exceeded before the model ran")]
    DeadlineExceeded,
    #[error("missing or wrong API key")]
    Unauthenticated,
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("internal error: {0}")]
    Internal(String),
}

/// The most of an error's text a client is sent: messages quote what the client sent
/// (a key, a name), and a few megabytes of it echoed back would be refused by the
/// client's own metadata limits (gRPC) and fill the logs.
pub const MAX_CLIENT_MESSAGE: usize = 1024;

/// `s` cut to at most `max` bytes at a character boundary, saying how long it was.
pub fn clipped(s: &str, max: usize) -> std::borrow::Cow<'_, str> {
    if s.len() <= max {
        return s.into();
    }
    let mut end = max;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}… ({} bytes in all)", &s[..end], s.len()).into()
}

impl EngineError {
    /// The error as a client reads it (HTTP's `error`, gRPC's status message), clipped.
    pub fn client_message(&self) -> String {
        clipped(&self.to_string(), MAX_CLIENT_MESSAGE).into_owned()
    }
}

impl From<ModelError> for EngineError {
    fn from(e: ModelError) -> Self {
        match e {
            ModelError::InvalidInput { field, message } => {
                EngineError::InvalidInput { field, message }
            }
            other => EngineError::Internal(other.to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_client_message_is_clipped_at_a_character_boundary() {
        let e = EngineError::InvalidInput {
            field: "key".into(),
            message: "é".repeat(1 << 20),
        };
        let m = e.client_message();
        assert!(m.len() <= MAX_CLIENT_MESSAGE + 40, "{}", m.len());
        assert!(m.starts_with("invalid key: éé"));
        assert!(
            m.ends_with(&format!("({} bytes in all)", e.to_string().len())),
            "{m}"
        );
        assert_eq!(clipped("short", 10), "short");
    }
}
