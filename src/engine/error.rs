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
