//! Network transports over the shared [`crate::engine::Engine`]: gRPC on its own port;
//! HTTP, msgpack bodies and the openpi websocket on the other. LeRobot's async-inference
//! service shares the gRPC port.

use axum::extract::FromRef;
use std::sync::Arc;

use crate::engine::Engine;
use crate::transport::metrics::Metrics;

mod act;
pub use act::DecodePool;
pub mod auth;
pub mod convert;
pub mod grpc;
mod grpc_codec;
pub mod http;
pub mod listener;
mod map_only;
mod metadata;
pub mod metrics;
pub mod msgpack;
mod noise;
pub mod openpi;
mod status;
mod websocket;
pub mod wire;

#[cfg(test)]
mod fuzz_tests;

/// What every handler of a transport needs.
#[derive(Clone)]
pub struct AppState {
    pub engine: Arc<Engine>,
    /// How openpi observation dicts (websocket, msgpack bodies) map onto the model.
    pub openpi: Arc<openpi::OpenpiMapping>,
    /// When set, Act, session and metadata calls need `authorization: Bearer KEY`.
    pub api_key: Option<Arc<str>>,
    /// Bodies, messages and websocket frames over this many bytes are refused.
    pub max_request_bytes: usize,
    /// This server's Prometheus registry (`/metrics`).
    pub metrics: Metrics,
    /// Where requests are decoded.
    pub decode: DecodePool,
    /// Decoded bytes of one request's images, at most (checked before decoding).
    pub max_decoded_bytes: usize,
    /// How long an openpi websocket request waits for room in a full queue.
    pub ws_queue_wait: std::time::Duration,
    /// How LeRobot's async-inference service answers.
    pub lerobot: grpc::lerobot::Options,
}

/// A duration in milliseconds, as every transport reports timings.
pub(crate) use crate::stats::ms;

impl FromRef<AppState> for Arc<Engine> {
    fn from_ref(app: &AppState) -> Arc<Engine> {
        app.engine.clone()
    }
}
