//! The per-session reuse state of the ViT (temporal token reuse) and its refresh policy.
//!
//! A *full* chunk runs every patch token and stores, per layer, the keys and values plus
//! what reused tokens inherit: the attention output (`attention` mode) or the layer
//! output (`full` mode). The first layer's stored keys are the reference that a *reuse*
//! chunk compares its fresh first-layer keys with. A reuse chunk writes the rows it
//! recomputed back, so the reference follows the scene between refreshes.
//!
//! With prefix reuse (`llm`), the state also keeps the prefix LLM's K/V of the image
//! tokens, per layer: a reuse chunk then runs the Gemma prefix only over the image tokens
//! the ViT recomputed plus the language tokens (see `GemmaStack::forward`).
//!
//! The drift rule turns a planned reuse chunk into a full one when the first-layer keys
//! show that the scene moved too far from what the cache holds (see [`Drift`]).

use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

use crate::model::input::prompt_digest::PromptDigest;
use crate::model::layers::gemma::KvCache;
use crate::model::sampling::rtc::Committed;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReuseMode {
    /// The paper: attention for the updated queries only, the MLP over all tokens.
    Attention,
    /// Updated tokens alone go through attention and MLP; the others inherit the cached
    /// layer output.
    Full,
}

impl ReuseMode {
    pub fn as_str(self) -> &'static str {
        match self {
            ReuseMode::Attention => "attention",
            ReuseMode::Full => "full",
        }
    }
}

impl std::str::FromStr for ReuseMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "attention" => Ok(ReuseMode::Attention),
            "full" => Ok(ReuseMode::Full),
            _ => Err(format!(
                "unknown reuse mode `{s}` (expected `attention` or `full`)"
            )),
        }
    }
}

/// What the drift rule measures on a planned reuse chunk, from the cosine of every image
/// token's fresh first-layer key to the cached one (per camera; the worst camera counts).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DriftMetric {
    /// 1 - the mean key cosine.
    KeyCosine,
    /// The fraction of tokens whose key cosine is below [`CHANGED_COSINE`].
    ChangedFraction,
}

impl DriftMetric {
    pub fn as_str(self) -> &'static str {
        match self {
            DriftMetric::KeyCosine => "key-cosine",
            DriftMetric::ChangedFraction => "changed-fraction",
        }
    }
}

impl std::str::FromStr for DriftMetric {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "key-cosine" => Ok(DriftMetric::KeyCosine),
            "changed-fraction" => Ok(DriftMetric::ChangedFraction),
            _ => Err(format!(
                "unknown drift metric `{s}` (expected `changed-fraction` or `key-cosine`)"
            )),
        }
    }
}

/// A token counts as changed when its first-layer key cosine to the cache is below this
/// (the seed paper: most tokens of consecutive frames are above 0.98).
pub const CHANGED_COSINE: f32 = 0.98;

/// The drift rule: a planned reuse chunk whose drift (by `metric`) exceeds `threshold`
/// runs as a full chunk (`FullReason::Drift`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DriftRule {
    pub metric: DriftMetric,
    pub threshold: f32,
}

impl DriftRule {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.threshold > 0.0 && self.threshold <= 2.0) {
            return Err(format!(
                "drift threshold must be in (0, 2], got {}",
                self.threshold
            ));
        }
        Ok(())
    }

    pub fn fires(&self, drift: &Drift) -> bool {
        drift.value(self.metric) > self.threshold
    }
}

/// Token reuse settings; `None` where an option takes `Option<ReuseConfig>` disables reuse.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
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

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChunkKind {
    Full,
    Reuse,
}

impl ChunkKind {
    pub fn as_str(self) -> &'static str {
        match self {
            ChunkKind::Full => "full",
            ChunkKind::Reuse => "reuse",
        }
    }
}

/// Why a chunk ran the whole ViT.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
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

impl FullReason {
    pub const ALL: [FullReason; 8] = [
        FullReason::Cold,
        FullReason::Periodic,
        FullReason::PromptChanged,
        FullReason::CamerasChanged,
        FullReason::ImageSizeChanged,
        FullReason::ModeChanged,
        FullReason::ReuseDisabled,
        FullReason::Drift,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            FullReason::Cold => "cold",
            FullReason::Periodic => "periodic",
            FullReason::PromptChanged => "prompt_changed",
            FullReason::CamerasChanged => "cameras_changed",
            FullReason::ImageSizeChanged => "image_size_changed",
            FullReason::ModeChanged => "mode_changed",
            FullReason::ReuseDisabled => "reuse_disabled",
            FullReason::Drift => "drift",
        }
    }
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

/// One ViT layer's cached rows, all [cameras * tokens, width].
#[derive(Debug, Clone)]
pub struct LayerCache {
    pub k: Tensor,
    pub v: Tensor,
    /// The attention output (`attention` mode) or the layer output (`full` mode).
    pub inherited: Tensor,
}

#[derive(Debug, Clone)]
pub struct VitCache {
    pub layers: Vec<LayerCache>,
}

impl VitCache {
    pub fn size_bytes(&self) -> usize {
        self.layers
            .iter()
            .flat_map(|l| [&l.k, &l.v, &l.inherited])
            .map(|t| t.elem_count() * t.dtype().size_in_bytes())
            .sum()
    }
}

/// How far the scene moved from a session's cache, measured on a planned reuse chunk
/// from the first-layer key cosines (each the worst camera's).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Drift {
    /// 1 - mean cosine.
    pub key_cosine: f32,
    /// Fraction of tokens with cosine below [`CHANGED_COSINE`].
    pub changed_fraction: f32,
}

impl Drift {
    /// From the cosines of `cameras` consecutive runs of `per_camera` tokens.
    pub fn measure(sims: &[f32], per_camera: usize) -> Drift {
        let mut d = Drift {
            key_cosine: 0.0,
            changed_fraction: 0.0,
        };
        for cam in sims.chunks(per_camera.max(1)) {
            let n = cam.len() as f32;
            // NaN (a zero key) counts as fully changed.
            let cos = |s: f32| if s.is_nan() { -1.0 } else { s };
            let mean = cam.iter().map(|&s| cos(s)).sum::<f32>() / n;
            // NaN counts as changed too.
            let changed = cam
                .iter()
                .filter(|&&s| s.is_nan() || s < CHANGED_COSINE)
                .count() as f32
                / n;
            d.key_cosine = d.key_cosine.max(1.0 - mean);
            d.changed_fraction = d.changed_fraction.max(changed);
        }
        d
    }

    pub fn value(&self, metric: DriftMetric) -> f32 {
        match metric {
            DriftMetric::KeyCosine => self.key_cosine,
            DriftMetric::ChangedFraction => self.changed_fraction,
        }
    }
}

/// What the next chunk will be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkPlan {
    Full(FullReason),
    Reuse,
}

/// A session's reuse state; the caller owns one per session and passes it by `&mut`.
#[derive(Debug, Default)]
pub struct ReuseState {
    chunks: u64,
    reuse_since_full: u32,
    key: Option<ReuseKey>,
    cache: Option<VitCache>,
    /// Prefix reuse: the prefix LLM's image-token K/V per layer, as of the last chunk.
    prefix: Option<KvCache>,
    /// The chunk last returned, for real-time chunking's guidance of the next.
    committed: Option<Committed>,
}

impl ReuseState {
    pub fn new() -> Self {
        Self::default()
    }

    /// Chunks this state has served.
    pub fn chunks(&self) -> u64 {
        self.chunks
    }

    /// Exact bytes of the stored tensors, and of what the key keeps beside them.
    pub fn size_bytes(&self) -> usize {
        self.key.as_ref().map_or(0, ReuseKey::size_bytes)
            + self.cache.as_ref().map_or(0, VitCache::size_bytes)
            + self.prefix.as_ref().map_or(0, KvCache::size_bytes)
            + self.committed.as_ref().map_or(0, Committed::size_bytes)
    }

    /// What the cached reference was computed from (None without a cache).
    pub fn key(&self) -> Option<&ReuseKey> {
        self.key.as_ref()
    }

    /// The chunk this session last returned.
    pub fn committed(&self) -> Option<&Committed> {
        self.committed.as_ref()
    }

    /// Keeps the chunk just returned (None: the last one is dropped, not kept stale).
    pub fn commit(&mut self, chunk: Option<Committed>) {
        self.committed = chunk;
    }

    pub fn cache(&self) -> Option<&VitCache> {
        self.cache.as_ref()
    }

    /// Decides full or reuse for the next chunk; does not change the state.
    pub fn plan(&self, key: &ReuseKey, reuse: Option<&ReuseConfig>) -> ChunkPlan {
        let Some(cfg) = reuse else {
            return ChunkPlan::Full(FullReason::ReuseDisabled);
        };
        let (Some(old), Some(_)) = (&self.key, &self.cache) else {
            return ChunkPlan::Full(FullReason::Cold);
        };
        if old.prompt != key.prompt {
            ChunkPlan::Full(FullReason::PromptChanged)
        } else if old.cameras != key.cameras {
            ChunkPlan::Full(FullReason::CamerasChanged)
        } else if old.sizes != key.sizes {
            ChunkPlan::Full(FullReason::ImageSizeChanged)
        } else if old.mode != key.mode {
            ChunkPlan::Full(FullReason::ModeChanged)
        } else if self.reuse_since_full + 1 >= cfg.refresh_every {
            ChunkPlan::Full(FullReason::Periodic)
        } else {
            ChunkPlan::Reuse
        }
    }

    /// Records a full chunk; `cache` is None when reuse is disabled (nothing is kept).
    /// The prefix cache is dropped: a full chunk stores a new one after the prefix ran.
    pub fn store_full(&mut self, key: ReuseKey, cache: Option<VitCache>) {
        self.chunks += 1;
        self.reuse_since_full = 0;
        self.key = cache.as_ref().map(|_| key);
        self.cache = cache;
        self.prefix = None;
    }

    /// Takes the prefix cache out for this chunk's prefix; `store_prefix` puts the new one
    /// (or none, without prefix reuse) back.
    pub fn take_prefix(&mut self) -> Option<KvCache> {
        self.prefix.take()
    }

    /// Keeps the prefix K/V for the next chunk, only while a ViT cache is kept too.
    pub fn store_prefix(&mut self, prefix: Option<KvCache>) {
        self.prefix = prefix.filter(|_| self.cache.is_some());
    }

    /// Takes the cache out for a reuse chunk; `finish_reuse` puts the updated one back.
    pub fn take_cache(&mut self) -> Option<VitCache> {
        self.cache.take()
    }

    pub fn finish_reuse(&mut self, cache: VitCache) {
        self.chunks += 1;
        self.reuse_since_full += 1;
        self.cache = Some(cache);
    }

    /// Drops the cache (e.g. after an error mid-chunk) so the next chunk starts cold,
    /// the committed chunk with it: the byte cap must be able to free everything, and
    /// after an error the next RTC chunk is reported cold rather than guessed at.
    pub fn clear(&mut self) {
        self.key = None;
        self.cache = None;
        self.prefix = None;
        self.committed = None;
        self.reuse_since_full = 0;
    }
}

/// Cosine similarity of row i of `a` and `b` (both rows × width).
pub fn row_cosines(a: &[f32], b: &[f32], width: usize) -> Vec<f32> {
    a.chunks(width)
        .zip(b.chunks(width))
        .map(|(x, y)| {
            let (mut dot, mut nx, mut ny) = (0f32, 0f32, 0f32);
            for (p, q) in x.iter().zip(y) {
                dot += p * q;
                nx += p * p;
                ny += q * q;
            }
            dot / (nx.sqrt() * ny.sqrt()).max(1e-12)
        })
        .collect()
}

/// [`row_cosines`] of two [rows, width] tensors computed where they live: on a GPU only
/// the `rows` cosines cross to the host, not both key matrices.
pub fn row_cosines_on_device(a: &Tensor, b: &Tensor) -> candle_core::Result<Vec<f32>> {
    // Sums over a row in f32: half-precision caches would round the cosines near 1,
    // exactly where the selection and the drift rule look.
    let (a, b) = (&a.to_dtype(DType::F32)?, &b.to_dtype(DType::F32)?);
    let dot = (a * b)?.sum(1)?;
    let norms = (a.sqr()?.sum(1)?.sqrt()? * b.sqr()?.sum(1)?.sqrt()?)?;
    dot.div(&norms.clamp(1e-12f32, f32::INFINITY)?)?.to_vec1()
}

/// The rows a reuse chunk recomputes: per camera (`per_camera` consecutive cosines each),
/// the `count` least similar tokens, as indices into all cameras' rows, camera by camera.
pub fn select_rows(sims: &[f32], per_camera: usize, count: usize) -> Vec<u32> {
    sims.chunks(per_camera.max(1))
        .enumerate()
        .flat_map(|(c, cam)| {
            select_least_similar(cam, count)
                .into_iter()
                .map(move |i| (c * per_camera) as u32 + i)
        })
        .collect()
}

/// The `count` least similar tokens, lowest cosine first with ties broken by the lower
/// index (NaN counts as least similar); returned sorted by index.
pub fn select_least_similar(sims: &[f32], count: usize) -> Vec<u32> {
    let key = |s: f32| if s.is_nan() { f32::NEG_INFINITY } else { s };
    let mut order: Vec<u32> = (0..sims.len() as u32).collect();
    order.sort_by(|&i, &j| {
        key(sims[i as usize])
            .total_cmp(&key(sims[j as usize]))
            .then(i.cmp(&j))
    });
    order.truncate(count.min(sims.len()));
    order.sort_unstable();
    order
}

#[cfg(test)]
#[path = "reuse_tests.rs"]
mod tests;
