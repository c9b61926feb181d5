//! What a transport hands the engine for one Act, and what it gets back.

use std::sync::Arc;
use std::time::Duration;

use super::error::EngineError;
use crate::model::policy::{check_noise, noise_shape_error};
use crate::model::{InferOutput, OwnedObservation, ReuseConfig, RtcOptions, Sampler};

#[derive(Debug)]
pub struct ActRequest {
    pub observation: OwnedObservation,
    pub sampler: Option<Sampler>,
    pub seed: Option<u64>,
    /// The sampler's initial noise; wins over `seed`. None: drawn from `seed`.
    pub noise: Option<RequestNoise>,
    pub reuse: ReuseOverride,
    /// Prefix-LLM reuse for this request; None: the server's setting.
    pub llm_reuse: Option<bool>,
    /// Real-time chunking against the session's committed chunk; None: off. The engine
    /// fills in the guidance cap and its latency estimate.
    pub rtc: Option<RtcOptions>,
    /// Actions of the session's last chunk the robot had executed when it took this
    /// observation, for the warm-start sampler; None: the server's `--warm-executed`.
    pub executed: Option<usize>,
}

/// A request's initial noise as its transport read it: the flow-matching sampler's x_1,
/// `[action_horizon, the model's action dim]` (`InferOptions::noise`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RequestNoise {
    /// Row-major.
    pub values: Vec<f32>,
    /// [rows, columns] where the client's form has them (a nested array, a 2-D numpy
    /// array); None for a flat array, read row-major.
    pub shape: Option<[usize; 2]>,
}

impl RequestNoise {
    /// The noise for a model whose noise shape is `shape`; another shape (or length), or a
    /// value that is not finite, is refused naming `noise`.
    pub fn check(self, shape: [usize; 2]) -> Result<Arc<[f32]>, EngineError> {
        if let Some([rows, columns]) = self.shape.filter(|&s| s != shape) {
            return Err(noise_shape_error(shape, format!("{rows} x {columns}")).into());
        }
        check_noise(&self.values, shape)?;
        Ok(self.values.into())
    }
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
    /// Time between entering the queue and its batch starting on a worker (what it
    /// waited for its batch included).
    pub queue: Duration,
    pub batch: BatchFacts,
}

/// The batch a request ran in (cross-session batching, `EngineConfig::max_batch`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BatchFacts {
    /// Requests of different sessions that ran as one pass, this one included.
    pub size: usize,
    /// How long the worker held the batch open for more requests after taking its first
    /// (part of `queue`).
    pub wait: Duration,
}

impl ActResponse {
    /// The request's whole time in the server: the transport's `decode`, the queue, the
    /// model.
    pub fn total(&self, decode: Duration) -> Duration {
        decode + self.queue + self.output.timings.total
    }
}

#[cfg(test)]
mod tests {
    use super::RequestNoise;

    #[test]
    fn a_noise_is_checked_against_the_models_shape() {
        let noise = |values: Vec<f32>, shape| RequestNoise { values, shape };
        let ok = noise(vec![0.5; 6], Some([2, 3])).check([2, 3]).unwrap();
        assert_eq!(&ok[..], [0.5; 6]);
        assert!(noise(vec![0.5; 6], None).check([2, 3]).is_ok());
        let err = |n: RequestNoise| n.check([2, 3]).unwrap_err().to_string();
        let e = err(noise(vec![0.5; 6], Some([3, 2])));
        assert!(
            e.starts_with("invalid noise: expected 2 x 3 = 6 values"),
            "{e}"
        );
        assert!(e.ends_with("got 3 x 2"), "{e}");
        let e = err(noise(vec![0.5; 5], None));
        assert!(e.ends_with("got 5"), "{e}");
        let mut bad = vec![0.5; 6];
        bad[4] = f32::INFINITY;
        let e = err(noise(bad, Some([2, 3])));
        assert!(e.contains("value 4 (row 1, column 1) is inf"), "{e}");
    }
}
