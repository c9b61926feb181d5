//! What a transport hands the engine for one Act, and what it gets back.

use std::time::Duration;

use super::error::EngineError;
use crate::model::{InferOutput, OwnedObservation, ReuseConfig, RtcOptions, Sampler};

#[derive(Debug)]
pub struct ActRequest {
    pub observation: OwnedObservation,
    pub sampler: Option<Sampler>,
    pub seed: Option<u64>,
    pub reuse: ReuseOverride,
    /// Prefix-LLM reuse for this request; None: the server's setting.
    pub llm_reuse: Option<bool>,
    /// Real-time chunking against the session's committed chunk; None: off. The engine
    /// fills in the guidance cap and its latency estimate.
    pub rtc: Option<RtcOptions>,
}

/// A request's choice of temporal token reuse.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub enum ReuseOverride {
    /// The server's setting.
    #[default]
    Default,
    /// Recompute every vision token for this chunk.
    Off,
    /// Reuse with this fraction of tokens recomputed (the server's other settings).
    Rho(f32),
}

impl ReuseOverride {
    /// A request's reuse choice as every transport reads it: `enabled: false` recomputes
    /// every token; otherwise a `rho` that is given must be in (0, 1] (0 included: it is
    /// an error, not "the server's"), and an absent one keeps the server's settings.
    pub fn parse(enabled: bool, rho: Option<f32>) -> Result<ReuseOverride, EngineError> {
        match (enabled, rho) {
            (false, _) => Ok(ReuseOverride::Off),
            (true, None) => Ok(ReuseOverride::Default),
            (true, Some(rho)) if rho > 0.0 && rho <= 1.0 => Ok(ReuseOverride::Rho(rho)),
            (true, Some(rho)) => Err(EngineError::InvalidInput {
                field: "reuse.rho".into(),
                message: format!("must be in (0, 1], got {rho}"),
            }),
        }
    }

    /// The reuse settings of one request over the server's `default`.
    pub fn apply(self, default: Option<ReuseConfig>) -> Result<Option<ReuseConfig>, EngineError> {
        match self {
            ReuseOverride::Default => Ok(default),
            ReuseOverride::Off => Ok(None),
            ReuseOverride::Rho(rho) => {
                let cfg = ReuseConfig {
                    rho,
                    ..default.unwrap_or_default()
                };
                cfg.validate().map_err(|m| EngineError::InvalidInput {
                    field: "reuse.rho".into(),
                    message: m,
                })?;
                Ok(Some(cfg))
            }
        }
    }
}

pub struct ActResponse {
    pub session_id: String,
    pub output: InferOutput,
    /// Time between entering the queue and a worker taking the request.
    pub queue: Duration,
}

impl ActResponse {
    /// The request's whole time in the server: the transport's `decode`, the queue, the
    /// model.
    pub fn total(&self, decode: Duration) -> Duration {
        decode + self.queue + self.output.timings.total
    }
}
