//! Client for vla-serve's gRPC API (`proto/vla/v1/policy.proto`).
//!
//! ```no_run
//! # async fn demo() -> Result<(), vla_client::ClientError> {
//! use vla_client::{Client, ClientConfig, Image, Observation};
//! let client = Client::connect(ClientConfig::new("http://127.0.0.1:50051")).await?;
//! let mut session = client.session(None).await?;
//! let frame = vec![0u8; 224 * 224 * 3];
//! let obs = Observation::new("pick up the cube")
//!     .image("base_0_rgb", Image::rgb8(224, 224, &frame))
//!     .state(&[0.0; 8]);
//! let result = session.act(&obs).await?;
//! println!("{} actions of {} dims", result.horizon, result.action_dim);
//! # Ok(()) }
//! ```
//!
//! Sessions live on the server; if one was evicted (idle, memory cap) or the request
//! reached another replica, the next Act simply starts cold there: a full chunk, no error.

mod broker;
mod client;
mod error;
pub mod load;
mod observation;

pub use broker::{ActionBroker, Switch};
pub use client::{ActResult, Client, ClientConfig, ControlLoop, Metadata, Session, Timings};
pub use error::ClientError;
pub use observation::{Image, Observation, Sampler};
/// The synthetic camera stream the load tester sends.
pub use vla_synthetic as synthetic;

/// Code generated from `proto/` at build time.
pub mod pb {
    tonic::include_proto!("vla.v1");
}
