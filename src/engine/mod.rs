//! The serving core shared by every transport: sessions with bounded reuse caches, the
//! model on worker threads behind a bounded queue, and one error type.

mod backend;
mod error;
pub mod latency;
mod runner;
mod sessions;

pub use backend::Backend;
pub use error::EngineError;
pub use runner::{
    ActRequest, ActResponse, Engine, EngineConfig, EngineStats, ReuseOverride,
    DEFAULT_MAX_QUEUED_IMAGE_BYTES,
};
pub use sessions::{
    EvictionReason, Session, SessionHold, SessionInfo, SessionLimits, SessionStore, StoreStats,
    MAX_SESSION_ID_BYTES,
};
