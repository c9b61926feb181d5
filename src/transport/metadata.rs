//! The served model and the server's default settings as JSON, shared by the HTTP API
//! and the status page.

use serde_json::{json, Value};

use crate::engine::Engine;
use crate::model::reuse::DriftPolicy;
use crate::model::ModelMetadata;
use crate::transport::wire::{self, WireName};

/// The model and the default sampler and reuse settings: `/v1/metadata`, and the status
/// page's model card.
pub(crate) fn metadata_json(e: &Engine) -> Value {
    let d = &e.config().defaults;
    // rho is an f32; printed through f64 it would show binary noise (0.4000000059…).
    let reuse = d.reuse.map(|r| {
        // The rule and which reuse chunks it checks: a request that turns prefix reuse on
        // gets a rule scoped to it even where the server's default leaves it off.
        let (rule, applies_to) = match r.drift {
            DriftPolicy::Off => (None, ""),
            DriftPolicy::Always(d) => (Some(d), "every_reuse_chunk"),
            DriftPolicy::WithPrefixReuse(d) => (Some(d), "prefix_reuse"),
        };
        let drift = rule.map(|d| {
            json!({"metric": d.metric.wire_name(), "threshold": (d.threshold as f64 * 1e6).round() / 1e6, "applies_to": applies_to})
        });
        json!({"rho": (r.rho as f64 * 1e6).round() / 1e6, "mode": r.mode.wire_name(), "refresh_every": r.refresh_every, "llm_reuse": r.llm, "drift": drift})
    });
    json!({
        "model": model_json(&e.backend().metadata(), e.backend().noise_shape()),
        "sampler": wire::sampler_json(d.sampler),
        "reuse": reuse,
    })
}

/// Every field of the model's metadata, under its own name, and the shape of a request's
/// `noise`.
fn model_json(m: &ModelMetadata, noise_shape: [usize; 2]) -> Value {
    json!({
        "name": m.name,
        "variant": m.variant.wire_name(),
        "cameras": m.cameras,
        "image_size": m.image_size,
        "action_horizon": m.action_horizon,
        "action_dim": m.action_dim,
        "noise_shape": noise_shape,
        "state_dim": m.state_dim,
        "max_prompt_tokens": m.max_prompt_tokens,
        "adaptor_fitted": m.adaptor_fitted,
        // An f32: rounded as rho is, so 0.3 does not read 0.30000001192….
        "two_step_mid_time": (m.two_step_mid_time as f64 * 1e6).round() / 1e6,
        "action_steps": m.action_steps,
        "tokenizer": m.tokenizer,
        "weights": m.weights,
        "dtype": m.dtype,
        "device": m.device,
    })
}
