//! Reuse settings, the drift rule's settings, and what a chunk was (and why it was full).

use crate::model::input::prompt_digest::PromptDigest;
use crate::model::layers::vit_cache::ReuseMode;
use crate::model::reuse::drift::DriftRule;

/// Token reuse settings; `None` where an option takes `Option<ReuseConfig>` disables reuse.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReuseConfig {
    /// Fraction of patch tokens recomputed on a reuse chunk, in (0, 1].
    pub rho: f32,
    pub mode: ReuseMode,
    /// A full chunk every this many chunks (2: the paper's odd/even alternation).
    pub refresh_every: u32,
    /// Prefix-LLM token reuse: on a reuse chunk the Gemma prefix recomputes only the image
    /// tokens the ViT recomputed plus every language token.
    pub llm: bool,
    /// Refresh early when the scene drifted (None: only `refresh_every` and key changes).
    pub drift: Option<DriftRule>,
}

impl Default for ReuseConfig {
    fn default() -> Self {
        ReuseConfig {
            rho: 0.4,
            mode: ReuseMode::Attention,
            refresh_every: 2,
            llm: false,
            drift: None,
        }
    }
}

impl ReuseConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.rho > 0.0 && self.rho <= 1.0) {
            return Err(format!("reuse rho must be in (0, 1], got {}", self.rho));
        }
        if self.refresh_every == 0 {
            return Err("reuse refresh_every must be at least 1".into());
        }
        match &self.drift {
            Some(d) => d.validate(),
            None => Ok(()),
        }
    }

    /// Tokens recomputed per image on a reuse chunk: ceil(rho * N).
    pub fn tokens_to_update(&self, tokens_per_image: usize) -> usize {
        ((self.rho as f64 * tokens_per_image as f64).ceil() as usize).clamp(1, tokens_per_image)
    }
}

/// What a chunk was: the whole ViT ran (`Full`) or it reused the cache.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkKind {
    Full,
    Reuse,
}

/// Why a chunk ran the whole ViT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FullReason {
    Cold,
    Periodic,
    PromptChanged,
    CamerasChanged,
    ImageSizeChanged,
    ModeChanged,
    ReuseDisabled,
    /// The drift rule fired: the scene moved too far from the cache.
    Drift,
}

/// What the cached reference was computed from; any change forces a full chunk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReuseKey {
    pub prompt: PromptDigest,
    /// Cameras present, in the model's camera order.
    pub cameras: Vec<String>,
    /// The images' sizes as sent (before resizing), (height, width) per camera.
    pub sizes: Vec<(usize, usize)>,
    pub mode: ReuseMode,
}

impl ReuseKey {
    /// Bytes the key keeps (its prompt is a fixed-size digest; camera names are the
    /// model's own).
    pub fn size_bytes(&self) -> usize {
        PromptDigest::size_bytes()
            + self.cameras.iter().map(String::len).sum::<usize>()
            + self.sizes.len() * std::mem::size_of::<(usize, usize)>()
    }
}
