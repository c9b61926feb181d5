//! Reuse settings, the drift rule's settings, and what a chunk was (and why it was full).

use crate::model::input::prompt_digest::PromptDigest;
use crate::model::layers::vit_cache::ReuseMode;
use crate::model::reuse::drift::{DriftMetric, DriftRule};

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
    /// When a planned reuse chunk refreshes early because the scene drifted.
    pub drift: DriftPolicy,
}

/// Which planned reuse chunks the drift rule checks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DriftPolicy {
    /// None: only `refresh_every` and key changes refresh.
    Off,
    /// Every planned reuse chunk.
    Always(DriftRule),
    /// Only chunks that also reuse the prefix LLM's K/V (the default, with
    /// [`DriftPolicy::PREFIX_REUSE_RULE`]): a stale prefix is what a large move of the
    /// scene breaks, while ViT reuse alone loses nothing to it (docs/demo-policy.md).
    WithPrefixReuse(DriftRule),
}

impl DriftPolicy {
    /// The rule prefix reuse gets unless told otherwise: a planned reuse chunk runs in full
    /// when 80 % of a camera's tokens changed (first-layer key cosine below 0.98).
    pub const PREFIX_REUSE_RULE: DriftRule = DriftRule {
        metric: DriftMetric::ChangedFraction,
        threshold: 0.8,
    };
}

impl Default for DriftPolicy {
    fn default() -> Self {
        DriftPolicy::WithPrefixReuse(DriftPolicy::PREFIX_REUSE_RULE)
    }
}

impl Default for ReuseConfig {
    fn default() -> Self {
        ReuseConfig {
            rho: 0.4,
            mode: ReuseMode::Attention,
            refresh_every: 2,
            llm: false,
            drift: DriftPolicy::default(),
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
        match self.drift {
            DriftPolicy::Off => Ok(()),
            DriftPolicy::Always(d) | DriftPolicy::WithPrefixReuse(d) => d.validate(),
        }
    }

    /// The drift rule a planned reuse chunk with these settings checks, if any.
    pub fn drift_rule(&self) -> Option<DriftRule> {
        match self.drift {
            DriftPolicy::Off => None,
            DriftPolicy::Always(d) => Some(d),
            DriftPolicy::WithPrefixReuse(d) => self.llm.then_some(d),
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
