//! The served model and the server's default settings as JSON, shared by the HTTP API
//! and the status page.

use crate::engine::Engine;

/// The model and the default sampler and reuse settings: `/v1/metadata`, and the status
/// page's model card.
pub(crate) fn metadata_json(e: &Engine) -> serde_json::Value {
    let d = e.config().defaults;
    // rho is an f32; printed through f64 it would show binary noise (0.4000000059…).
    let reuse = d.reuse.map(|r| {
        let drift = r.drift.map(|d| {
            serde_json::json!({"metric": d.metric, "threshold": (d.threshold as f64 * 1e6).round() / 1e6})
        });
        serde_json::json!({"rho": (r.rho as f64 * 1e6).round() / 1e6, "mode": r.mode, "refresh_every": r.refresh_every, "llm_reuse": r.llm, "drift": drift})
    });
    serde_json::json!({
        "model": e.backend().metadata(),
        "sampler": d.sampler,
        "reuse": reuse,
    })
}
