//! Resolving a request's RTC options against the session's committed chunk into a plan:
//! which of the committed actions the new chunk continues, and how many.

use std::time::{Duration, Instant};

use crate::model::error::{ModelError, Result};
use crate::model::input::prompt_digest::PromptDigest;
use crate::model::sampling::rtc::guide::prefix_weights;
use crate::model::sampling::rtc::options::{
    ColdReason, Committed, Plan, Resolution, RtcOptions, Source,
};

fn invalid(field: &str, message: impl Into<String>) -> ModelError {
    ModelError::invalid(format!("rtc.{field}"), message)
}

/// Actions in `time` at `hz`, rounded up: an action the robot has started counts.
fn actions_in(time: Duration, hz: f32) -> usize {
    (time.as_secs_f64() * hz as f64 - 1e-9).ceil().max(0.0) as usize
}

/// Resolves e, d and s for a chunk of `horizon` actions, or says why the chunk is cold.
/// Errors name the field the client sent: an invalid rate, a count past the chunk, a
/// requested d > H - d, or a requested horizon outside [max(d, 1), H - d]. A number the
/// server estimates never makes an error: an estimated delay past what the chunk can
/// overlap (d > H - d, past the requested s, or past the committed chunk's end) is
/// clamped to the largest that fits, and says so ([`Source::Clamped`]). A requested d
/// the robot runs out of the committed chunk within (e + d > H) makes a cold chunk.
pub fn resolve(
    opts: &RtcOptions,
    committed: Option<&Committed>,
    prompt: impl Into<PromptDigest>,
    horizon: usize,
    now: Instant,
) -> Result<Resolution> {
    if let Some(hz) = opts.hz {
        if !(hz.is_finite() && hz > 0.0) {
            return Err(invalid("hz", format!("must be a positive rate, got {hz}")));
        }
    }
    if !(opts.max_guidance.is_finite() && opts.max_guidance >= 0.0) {
        return Err(invalid("max_guidance", "must be finite and non-negative"));
    }
    for (field, v) in [("executed", opts.executed), ("delay", opts.delay)] {
        if v.is_some_and(|v| v > horizon) {
            return Err(invalid(
                field,
                format!("{} exceeds the chunk's {horizon} actions", v.unwrap()),
            ));
        }
    }
    let h = horizon;
    let check_overlap = |d: usize, source: Source| -> Result<usize> {
        if d > h - d.min(h) {
            let how = match source {
                Source::Request => "rtc.delay",
                Source::Estimated | Source::Clamped => "the estimated delay",
            };
            return Err(invalid(
                "delay",
                format!(
                    "{how} d = {d} exceeds H - d = {} (H = {h}): the robot would run out of \
                     the new chunk's overlap before it arrives; ask more often, or send a \
                     smaller rtc.delay",
                    h - d.min(h)
                ),
            ));
        }
        let s = opts.horizon.unwrap_or((h / 2).clamp(d, h - d));
        // s = 0 would weigh nothing: an unguided chunk reported as guided.
        let low = d.max(1);
        if s < low || s > h - d {
            return Err(invalid(
                "horizon",
                format!(
                    "must be in [max(d, 1), H - d] = [{low}, {}], got {s}",
                    h - d
                ),
            ));
        }
        Ok(s)
    };
    if let Some(s) = opts.horizon {
        if s == 0 || s > h {
            return Err(invalid(
                "horizon",
                format!("must be in [1, H] = [1, {h}], got {s}"),
            ));
        }
    }
    // Explicit numbers are checked even for a cold chunk, so a client learns of a bad
    // request on its first call, not its second.
    if let Some(d) = opts.delay {
        check_overlap(d, Source::Request)?;
    }
    let Some(c) = committed else {
        return Ok(Resolution::Cold(ColdReason::NoCommittedChunk));
    };
    if c.prompt != prompt.into() {
        return Ok(Resolution::Cold(ColdReason::PromptChanged));
    }
    let need_hz = |what: &str| {
        invalid(
            "hz",
            format!("the control rate is needed to estimate {what}; send rtc.hz or rtc.{what}"),
        )
    };
    let (executed, executed_source) = match opts.executed {
        Some(e) => (e, Source::Request),
        None => {
            let hz = opts.hz.ok_or_else(|| need_hz("executed"))?;
            // The robot's own count is the one to trust; this one also counts the
            // network's time as execution.
            let e = actions_in(now.saturating_duration_since(c.sent_at), hz);
            (e.min(h), Source::Estimated)
        }
    };
    if executed >= h {
        return Ok(Resolution::Cold(ColdReason::CommittedChunkExhausted));
    }
    let (delay, delay_source) = match opts.delay {
        Some(d) => (d, Source::Request),
        None => {
            let hz = opts.hz.ok_or_else(|| need_hz("delay"))?;
            let latency = opts.latency.ok_or_else(|| {
                invalid(
                    "delay",
                    "the server has no Act latency to estimate it from yet",
                )
            })?;
            let d = actions_in(latency, hz);
            // The largest d with d <= s <= H - d, within what is left of the committed
            // chunk (e + d <= H).
            let fits = match opts.horizon {
                Some(s) => s.min(h - s),
                None => h / 2,
            }
            .min(h - executed);
            match d > fits {
                true => (fits, Source::Clamped),
                false => (d, Source::Estimated),
            }
        }
    };
    if executed + delay > h {
        // The client's own numbers say the robot runs out of the committed chunk before
        // this one arrives: nothing of it is left to overlap.
        return Ok(Resolution::Cold(ColdReason::CommittedChunkExhausted));
    }
    let s = check_overlap(delay, delay_source)?;
    // No target past the committed chunk's end.
    let end = s.min(h - executed);
    Ok(Resolution::Plan(Plan {
        executed,
        executed_source,
        delay,
        delay_source,
        horizon: s,
        weights: prefix_weights(delay, end, h),
    }))
}
