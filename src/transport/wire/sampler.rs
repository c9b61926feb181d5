//! A sampler's wire name (`two-step`, `euler-N`), the one wire value with a number in it,
//! so strum cannot derive it.

use crate::model::{Sampler, MAX_EULER_STEPS};

/// The name [`parse_sampler`] reads back: `two-step` or `euler-N`.
pub fn sampler_name(s: Sampler) -> String {
    match s {
        Sampler::Euler { steps } => format!("euler-{steps}"),
        Sampler::TwoStep => "two-step".into(),
    }
}

/// `two-step` (also `two_step`, `2step`), `euler` (10 steps) or `euler-N` (also
/// `euler:N`) with N in 1..=[`MAX_EULER_STEPS`].
pub fn parse_sampler(s: &str) -> Result<Sampler, String> {
    match s {
        "two-step" | "two_step" | "2step" => Ok(Sampler::TwoStep),
        "euler" => Ok(Sampler::Euler { steps: 10 }),
        _ => match s
            .strip_prefix("euler-")
            .or_else(|| s.strip_prefix("euler:"))
            .map(str::parse::<usize>)
        {
            Some(Ok(n)) if (1..=MAX_EULER_STEPS).contains(&n) => Ok(Sampler::Euler { steps: n }),
            _ => Err(format!(
                "unknown sampler `{s}` (expected `two-step`, `euler` or `euler-N` with N in 1..={MAX_EULER_STEPS})"
            )),
        },
    }
}

/// The sampler as `/v1/metadata` shows it: `{"kind": "euler", "steps": N}` or
/// `{"kind": "two_step"}`.
pub fn sampler_json(s: Sampler) -> serde_json::Value {
    match s {
        Sampler::Euler { steps } => serde_json::json!({"kind": "euler", "steps": steps}),
        Sampler::TwoStep => serde_json::json!({"kind": "two_step"}),
    }
}
