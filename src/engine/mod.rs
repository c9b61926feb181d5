//! The serving core shared by every transport: sessions with bounded reuse caches, the
//! model on worker threads behind a bounded queue, and one error type.

mod backend;
mod batch;
mod config;
mod error;
mod images;
mod request;
mod runner;
pub mod session_latency;
mod sessions;

pub use backend::{Backend, BackendItem, SessionState};
pub use config::{EngineConfig, DEFAULT_MAX_BATCH, DEFAULT_MAX_QUEUED_IMAGE_BYTES};
pub use error::{clipped, EngineError, MAX_CLIENT_MESSAGE};
pub use images::ImageHold;
pub use request::{ActRequest, ActResponse, BatchFacts, RequestNoise, ReuseOverride};
pub use runner::{Engine, EngineStats};
pub use sessions::{
    EvictionReason, Session, SessionHold, SessionInfo, SessionLimits, SessionStore, StoreStats,
    MAX_SESSION_ID_BYTES,
};
