//! The fields vla-serve reads from an openpi observation dict beyond openpi's own: the
//! warm-start sampler's `executed` and real-time chunking's `rtc` map (the JSON body's
//! keys), each checked and named in its errors.

use rmpv::Value;

use crate::engine::EngineError;
use crate::model::RtcOptions;
use crate::transport::convert::invalid;
use crate::transport::msgpack;

/// The value of the observation's top-level `key`; None without one (or for a body that
/// is not a map, which the mapping refuses on its own).
fn top_level<'a>(obs: &'a Value, key: &str) -> Option<&'a Value> {
    let Value::Map(top) = obs else {
        return None;
    };
    top.iter()
        .find(|(k, _)| k.as_str() == Some(key))
        .map(|(_, v)| v)
}

/// A count: nil for none, else a non-negative integer (clamped to u32), or an error
/// naming `field`.
fn count(v: &Value, field: &str) -> Result<Option<usize>, EngineError> {
    match v {
        Value::Nil => Ok(None),
        _ => v
            .as_u64()
            .map(|n| Some(n.min(u32::MAX as u64) as usize))
            .ok_or_else(|| invalid(field, "expected a non-negative integer")),
    }
}

/// The observation's `executed` (the warm-start sampler's shift, as the JSON body's), a
/// non-negative integer; None without one.
pub(super) fn executed_field(obs: &Value) -> Result<Option<usize>, EngineError> {
    top_level(obs, "executed").map_or(Ok(None), |v| count(v, "executed"))
}

/// The observation's `rtc` map (the same keys as the JSON body's `rtc`); None without
/// one. Counts must be non-negative integers, `hz` a number, `guidance` a bool.
pub(super) fn rtc_options(obs: &Value) -> Result<Option<RtcOptions>, EngineError> {
    let Some(rtc) = top_level(obs, "rtc") else {
        return Ok(None);
    };
    let entries = match rtc {
        Value::Nil => return Ok(None),
        Value::Map(m) => m,
        _ => return Err(invalid("rtc", "expected a map")),
    };
    let mut opts = RtcOptions::default();
    for (k, v) in entries {
        let key = k.as_str().unwrap_or("");
        let field = format!("rtc.{}", msgpack::shown(key));
        match key {
            "executed" => opts.executed = count(v, &field)?,
            "delay" => opts.delay = count(v, &field)?,
            "horizon" => opts.horizon = count(v, &field)?,
            "hz" => {
                opts.hz = match v {
                    Value::Nil => None,
                    _ => Some(
                        v.as_f64()
                            .ok_or_else(|| invalid(&field, "expected a number"))?
                            as f32,
                    ),
                }
            }
            "guidance" => {
                opts.guidance = v
                    .as_bool()
                    .ok_or_else(|| invalid(&field, "expected true or false"))?
            }
            _ => {
                return Err(invalid(
                    &field,
                    "unknown key (expected executed, delay, horizon, hz or guidance)",
                ))
            }
        }
    }
    Ok(Some(opts))
}
