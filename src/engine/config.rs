//! How the engine is set up: workers, queue bounds and the defaults a request falls back to.

use std::time::Duration;

use super::sessions::SessionLimits;
use crate::model::sampling::rtc::{GuidanceMode, DEFAULT_MAX_GUIDANCE};
use crate::model::InferOptions;

#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// Requests waiting for a worker; one more is refused at once.
    pub queue_depth: usize,
    /// Model worker threads (each Act already uses every core through rayon).
    pub workers: usize,
    /// Most requests (each a different session's) a worker runs as one batch.
    pub max_batch: usize,
    /// How long a worker holding fewer than `max_batch` requests waits for more before it
    /// runs them (zero: it runs what is waiting at once).
    pub batch_wait: Duration,
    pub limits: SessionLimits,
    /// Sampler and reuse settings of requests that do not override them.
    pub defaults: InferOptions,
    /// Real-time chunking's guidance weight cap β.
    pub rtc_max_guidance: f32,
    /// Real-time chunking's form of guidance.
    pub rtc_guidance: GuidanceMode,
    /// Decoded image bytes of every admitted request together (waiting on its session,
    /// queued or running), at most: a request past it is refused as overloaded. The
    /// queue bounds how many requests wait; this bounds what they hold, since each may
    /// carry up to the per-request decoded budget.
    pub max_queued_image_bytes: usize,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            queue_depth: 64,
            workers: 1,
            max_batch: DEFAULT_MAX_BATCH,
            batch_wait: Duration::ZERO,
            limits: SessionLimits::default(),
            defaults: InferOptions::default(),
            rtc_max_guidance: DEFAULT_MAX_GUIDANCE,
            rtc_guidance: GuidanceMode::Constant,
            max_queued_image_bytes: DEFAULT_MAX_QUEUED_IMAGE_BYTES,
        }
    }
}

/// The default of [`EngineConfig::max_queued_image_bytes`]: 8 requests at the default
/// per-request decoded budget, or hundreds of ordinary ones (two 224 px cameras take
/// 300 KB).
pub const DEFAULT_MAX_QUEUED_IMAGE_BYTES: usize = 256 << 20;

/// The default of [`EngineConfig::max_batch`]: see `docs/performance.md` ("Cross-session
/// batching") for the measurement behind it.
pub const DEFAULT_MAX_BATCH: usize = 8;
