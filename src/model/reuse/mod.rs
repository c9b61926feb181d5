//! The per-session reuse state of the ViT (temporal token reuse) and its refresh policy.
//!
//! A *full* chunk runs every patch token and stores, per layer, the keys and values plus
//! what reused tokens inherit: the attention output (`attention` mode) or the layer
//! output (`layer` mode). The first layer's stored keys are the reference that a *reuse*
//! chunk compares its fresh first-layer keys with. A reuse chunk writes the rows it
//! recomputed back, so the reference follows the scene between refreshes.
//!
//! With prefix reuse (`llm`), the state also keeps the prefix LLM's K/V of the image
//! tokens, per layer: a reuse chunk then runs the Gemma prefix only over the image tokens
//! the ViT recomputed plus the language tokens (see `GemmaStack::forward`).
//!
//! The drift rule turns a planned reuse chunk into a full one when the first-layer keys
//! show that the scene moved too far from what the cache holds (see [`Drift`]); by
//! default it checks only chunks that reuse the prefix too ([`DriftPolicy`]).

mod config;
mod drift;
mod state;

pub use crate::model::layers::vit_cache::ReuseMode;
pub use config::{ChunkKind, DriftPolicy, FullReason, ReuseConfig, ReuseKey};
pub use drift::{select_least_similar, select_rows, Drift, DriftMetric, DriftRule, CHANGED_COSINE};
pub use state::{ChunkPlan, ReuseState};

#[cfg(test)]
mod tests;
