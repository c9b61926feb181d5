//! The one error type of the model layer. Transports map it to HTTP codes and gRPC
//! status once; every variant names the field or tensor it is about.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum ModelError {
    /// The client sent something the model cannot use; `field` names it.
    #[error("invalid {field}: {message}")]
    InvalidInput { field: String, message: String },

    #[error("missing tensor `{name}` (expected shape {expected:?})")]
    MissingTensor { name: String, expected: Vec<usize> },

    #[error("tensor `{name}` has shape {actual:?}, expected {expected:?}")]
    TensorShape {
        name: String,
        expected: Vec<usize>,
        actual: Vec<usize>,
    },

    #[error("model config: {0}")]
    Config(String),

    #[error("tokenizer: {0}")]
    Tokenizer(String),

    #[error("{path}: {message}")]
    Io { path: String, message: String },

    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl ModelError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        ModelError::InvalidInput {
            field: field.into(),
            message: message.into(),
        }
    }

    pub fn io(path: impl AsRef<std::path::Path>, err: impl std::fmt::Display) -> Self {
        ModelError::Io {
            path: path.as_ref().display().to_string(),
            message: err.to_string(),
        }
    }
}

pub type Result<T, E = ModelError> = std::result::Result<T, E>;
