//! vla-serve: an inference server for Vision-Language-Action robot policies.
//!
//! - [`model`]: the pi0 / pi0.5 and SmolVLA policies (ViT with temporal token reuse,
//!   prefix LLM, action expert, samplers).
//! - [`serve`], [`transport`]: the server, its gRPC, HTTP and websocket APIs, and its
//!   Prometheus metrics.
//! - [`engine`]: sessions, the bounded request queue and the model workers.
//! - [`bench`], [`calibrate`]: the benchmark and adaptor-fitting subcommands.
//! - [`synthetic`]: a temporally coherent synthetic camera stream.

pub mod bench;
pub mod calibrate;
pub mod cli;
pub mod engine;
pub mod model;
pub mod serve;
pub mod stats;
/// Re-exported from the client crate, which load-tests with the same frames.
pub use vla_synthetic as synthetic;
pub mod transport;
