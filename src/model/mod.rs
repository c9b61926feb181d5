//! The pi0-architecture policy: SigLIP ViT with temporal token reuse, Gemma prefix LLM,
//! Gemma action expert with flow matching, and the Euler / two-step samplers.

pub mod adapter;
pub mod config;
pub mod cpu;
pub mod demo;
pub mod device;
pub mod error;
pub mod expert;
pub mod flops;
pub mod gemma;
mod gemma_split;
pub mod image;
pub mod lerobot;
pub mod policy;
pub mod precision;
pub mod preprocess;
pub mod prompt_digest;
pub mod resize;
pub mod reuse;
pub mod robot_io;
pub mod rtc;
pub mod safetensors_write;
pub mod sampler;
pub mod tokenizer;
pub mod vit;
pub mod weights;

#[cfg(test)]
pub(crate) mod test_util;

pub use config::{ModelConfig, Variant};
pub use error::{ModelError, Result};
pub use image::ImageView;
pub use policy::{
    InferOptions, InferOutput, LoadOptions, ModelMetadata, Policy, ReuseFacts, StageTimings,
};
pub use preprocess::{Observation, OwnedObservation};
pub use reuse::{ChunkKind, FullReason, ReuseConfig, ReuseMode, ReuseState};
pub use rtc::{RtcFacts, RtcOptions};
pub use sampler::{Sampler, MAX_EULER_STEPS};
