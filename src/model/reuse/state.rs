//! A session's reuse state: the ViT cache, the prefix LLM's K/V and the chunk last
//! returned, and the refresh policy that decides full or reuse.

use crate::model::layers::gemma::KvCache;
use crate::model::layers::vit_cache::VitCache;
use crate::model::reuse::config::{FullReason, ReuseConfig, ReuseKey};
use crate::model::sampling::rtc::Committed;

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

    /// Tokens of the prefix K/V kept from the last chunk (None: none kept).
    pub fn prefix_len(&self) -> Option<usize> {
        self.prefix.as_ref().map(KvCache::len)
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
