//! The flow-matching VLA policies: pi0 / pi0.5 (SigLIP ViT with temporal token reuse,
//! Gemma prefix LLM, Gemma action expert) and SmolVLA (SigLIP with a pixel-shuffle
//! connector, a Llama-style prefix, a cross-attending expert), with the Euler / two-step
//! samplers.
//!
//! Folders by job, each importing only the ones listed after it:
//!
//! | folder | job |
//! |---|---|
//! | [`policy`] | the glue: loading a [`Policy`] and running one observation through it |
//! | [`load`] | where a model comes from (LeRobot directories, the demo) and where it runs |
//! | [`reuse`] | temporal token reuse: the per-session caches and when to refresh them |
//! | [`sampling`] | samplers, the two-step adaptor, real-time chunking's guidance |
//! | [`input`] | frames, prompt and state turned into the network's inputs, and back |
//! | [`layers`] | the network's forward code: ViT, Gemma stacks, the action expert |
//! | [`weights`] | named tensors from safetensors (or seeded), and writing them |
//! | [`kernels`] | the CPU hot path: matmuls, attention, element-wise kernels |
//!
//! [`config`] and [`error`] are below them all ([`presets`] just above them); [`flops`] counts the work of a config.

pub mod config;
pub mod error;
pub mod flops;
pub mod input;
pub mod kernels;
pub mod layers;
pub mod load;
pub mod policy;
pub mod presets;
pub mod reuse;
pub mod sampling;
pub mod weights;

#[cfg(test)]
pub(crate) mod test_util;

pub use config::{ModelConfig, Variant};
pub use error::{ModelError, Result};
pub use input::image::ImageView;
pub use input::preprocess::{Observation, OwnedObservation};
pub use policy::{
    BatchItem, InferOptions, InferOutput, LoadOptions, ModelMetadata, Policy, ReuseFacts,
    StageTimings,
};
pub use reuse::{ChunkKind, FullReason, ReuseConfig, ReuseMode, ReuseState};
pub use sampling::rtc::{RtcFacts, RtcOptions};
pub use sampling::sampler::{Sampler, MAX_EULER_STEPS};
pub use sampling::warm::{WarmFacts, WarmStart};
