//! What an inference call takes and gives, and what the model says of itself.

use std::sync::Arc;
use std::time::Duration;

use crate::model::config::Variant;
use crate::model::error::ModelError;
use crate::model::reuse::{ChunkKind, Drift, FullReason, ReuseConfig};
use crate::model::sampling::rtc::{RtcFacts, RtcOptions};
use crate::model::sampling::sampler::Sampler;
use crate::model::sampling::warm::{WarmFacts, WarmStart};
use candle_core::Tensor;

#[derive(Debug, Clone, PartialEq)]
pub struct InferOptions {
    pub sampler: Sampler,
    /// None: every chunk runs the full ViT and no reference is kept.
    pub reuse: Option<ReuseConfig>,
    /// Seeds the initial noise, so a request is reproducible. Ignored when `noise` is
    /// given.
    pub seed: Option<u64>,
    /// The sampler's starting point x_1 itself, row-major [`Policy::noise_shape`]
    /// (`action_horizon` x the model's padded action dim, as LeRobot's
    /// `predict_action_chunk(batch, noise=...)` takes it without its batch axis); it wins
    /// over `seed`. Every value must be finite. None: drawn from `seed`.
    ///
    /// [`Policy::noise_shape`]: crate::model::Policy::noise_shape
    pub noise: Option<Arc<[f32]>>,
    /// Real-time chunking against the session's committed chunk; None: off.
    pub rtc: Option<RtcOptions>,
    /// The warm-start sampler's settings (read only when `sampler` is `Sampler::Warm`).
    pub warm: WarmStart,
}

impl Default for InferOptions {
    /// The paper's configuration: two-step sampling and token reuse at rho = 0.4.
    fn default() -> Self {
        InferOptions {
            sampler: Sampler::TwoStep,
            reuse: Some(ReuseConfig::default()),
            seed: None,
            noise: None,
            rtc: None,
            warm: WarmStart::default(),
        }
    }
}

/// Refuses a request's initial noise ([`InferOptions::noise`]) of another length than
/// `shape` (`[action_horizon, the model's action dim]`), or holding a value that is not
/// finite; the error names `noise`.
pub fn check_noise(noise: &[f32], shape: [usize; 2]) -> Result<(), ModelError> {
    if noise.len() != shape[0] * shape[1] {
        return Err(noise_shape_error(shape, noise.len()));
    }
    match noise.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(ModelError::invalid(
            "noise",
            format!(
                "value {i} (row {}, column {}) is {}; every value must be finite",
                i / shape[1],
                i % shape[1],
                noise[i]
            ),
        )),
    }
}

/// The error for a noise of another shape than `shape`; `got` is what was sent (a count,
/// or the rows and columns of a nested array).
pub fn noise_shape_error(shape: [usize; 2], got: impl std::fmt::Display) -> ModelError {
    let [h, d] = shape;
    ModelError::invalid(
        "noise",
        format!(
            "expected {h} x {d} = {} values (action_horizon x the model's padded action \
             dim, row-major), got {got}",
            h * d
        ),
    )
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    pub vit: Duration,
    pub llm: Duration,
    /// All sampler steps (and pi0's state token).
    pub action: Duration,
    pub total: Duration,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReuseFacts {
    pub kind: ChunkKind,
    /// Set for full chunks.
    pub full_reason: Option<FullReason>,
    /// ViT patch tokens recomputed, of all image tokens.
    pub tokens_recomputed: usize,
    pub tokens_total: usize,
    /// Prefix-LLM tokens recomputed (image and language), of the whole prefix; fewer only
    /// on a reuse chunk with prefix reuse.
    pub prefix_tokens_recomputed: usize,
    pub prefix_tokens_total: usize,
    /// The scene's drift from the cache, measured on every planned reuse chunk (also
    /// when the drift rule then made it a full chunk).
    pub drift: Option<Drift>,
}

pub struct InferOutput {
    /// Row-major [horizon, action_dim].
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    pub timings: StageTimings,
    pub reuse: ReuseFacts,
    /// 0-based index of this chunk in its session.
    pub chunk_index: u64,
    pub prompt_tokens: usize,
    pub prompt_truncated: bool,
    /// The ViT's projected tokens, [cameras * tokens, vlm width].
    pub image_tokens: Tensor,
    /// What real-time chunking did; None when the request did not ask for it.
    pub rtc: Option<RtcFacts>,
    /// What warm start did; None unless the chunk was asked of the warm-start sampler.
    pub warm: Option<WarmFacts>,
}

/// What a client needs to know about the loaded model.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelMetadata {
    pub name: String,
    pub variant: Variant,
    pub cameras: Vec<String>,
    pub image_size: usize,
    pub action_horizon: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    /// The state's robot units per normalised unit, joint by joint (its std or half
    /// range); empty when the policy does not normalise its state.
    pub state_scale: Vec<f32>,
    pub max_prompt_tokens: usize,
    /// Whether two-step sampling uses a fitted adaptor (else plain two-step Euler).
    pub adaptor_fitted: bool,
    /// Where two-step sampling takes its second velocity (the adaptor's when fitted).
    pub two_step_mid_time: f32,
    /// Actions of each chunk to execute before the next call (LeRobot's
    /// `n_action_steps`); the horizon when the model does not say.
    pub action_steps: usize,
    pub tokenizer: &'static str,
    pub weights: String,
    /// The compute dtype (`f32`, `bf16`, `f16`).
    pub dtype: &'static str,
    /// Where the model runs: `cpu` or `cuda:N`.
    pub device: String,
}
