//! Why a pickle was refused.

use super::budget::OverBudget;

/// Why a pickle was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PickleError {
    #[error("the pickle ends early (at byte {0})")]
    Truncated(usize),
    #[error("the pickle names the global `{0}`, which this server does not accept")]
    Global(String),
    #[error("opcode {name} at byte {at} is not accepted")]
    Opcode { name: String, at: usize },
    #[error("malformed pickle at byte {at}: {message}")]
    Malformed { at: usize, message: String },
    #[error(transparent)]
    OverBudget(#[from] OverBudget),
}
