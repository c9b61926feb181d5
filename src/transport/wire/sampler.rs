//! A sampler's wire name (`two-step`, `euler-N`, `warm-N`), the one wire value with a number in it,
//! so strum cannot derive it.

use crate::model::sampling::warm::MAX_WARM_STEPS;
use crate::model::{Sampler, MAX_EULER_STEPS};

/// The name [`parse_sampler`] reads back: `two-step` or `euler-N`.
pub fn sampler_name(s: Sampler) -> String {
    match s {
        Sampler::Euler { steps } => format!("euler-{steps}"),
        Sampler::TwoStep => "two-step".into(),
        Sampler::Warm { steps } => format!("warm-{steps}"),
    }
}

/// `two-step` (also `two_step`, `2step`), `euler` (10 steps), `euler-N` (also `euler:N`)
/// with N in 1..=[`MAX_EULER_STEPS`], or `warm-N` (also `warm:N`) with N in
/// 1..=[`MAX_WARM_STEPS`].
pub fn parse_sampler(s: &str) -> Result<Sampler, String> {
    let count = |prefix: &str| {
        s.strip_prefix(&format!("{prefix}-"))
            .or_else(|| s.strip_prefix(&format!("{prefix}:")))
            .map(str::parse::<usize>)
    };
    match s {
        "two-step" | "two_step" | "2step" => return Ok(Sampler::TwoStep),
        "euler" => return Ok(Sampler::Euler { steps: 10 }),
        _ => {}
    }
    match (count("euler"), count("warm")) {
        (Some(Ok(n)), _) if (1..=MAX_EULER_STEPS).contains(&n) => Ok(Sampler::Euler { steps: n }),
        (_, Some(Ok(n))) if (1..=MAX_WARM_STEPS).contains(&n) => Ok(Sampler::Warm { steps: n }),
        _ => Err(format!(
            "unknown sampler `{s}` (expected `two-step`, `euler`, `euler-N` with N in \
             1..={MAX_EULER_STEPS}, or `warm-N` with N in 1..={MAX_WARM_STEPS})"
        )),
    }
}

/// The sampler as `/v1/metadata` shows it: `{"kind": "euler", "steps": N}` or
/// `{"kind": "two_step"}`.
pub fn sampler_json(s: Sampler) -> serde_json::Value {
    match s {
        Sampler::Euler { steps } => serde_json::json!({"kind": "euler", "steps": steps}),
        Sampler::TwoStep => serde_json::json!({"kind": "two_step"}),
        Sampler::Warm { steps } => serde_json::json!({"kind": "warm", "steps": steps}),
    }
}
