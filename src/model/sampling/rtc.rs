//! Real-time chunking (RTC; Black, Galliker, Levine 2025, arXiv 2506.07339) on the
//! server side: a session keeps the chunk it last returned (the *committed* chunk) and
//! the next chunk's flow sampling is pulled toward the part of it the robot has not
//! executed yet, so the arm does not jump where it switches chunks.
//!
//! Alignment. A request's observation is taken when the robot has executed `e` actions
//! of the committed chunk C, so the new chunk's action i happens at the time of C[e + i]
//! and the guidance target is Y_i = C[e + i] (model units) while C lasts. During the call
//! the robot executes `d` more of C (the inference delay): it switches to the new chunk
//! at its action d, and the *boundary jump* is |N[d - 1] - C[e + d - 1]| in robot units
//! (see [`boundary_jump`]).
//!
//! Guidance (the paper's soft-masked prefix, in its constant-velocity form, as LeRobot
//! runs it, with no backward pass): in pi0's time (x at t = 1 is noise, t = 0 actions, a
//! step is x + dt * v with dt < 0) the clean estimate is x̂ = x - t v, and
//!
//!   v' = v - w(t) · W ⊙ (Y - x̂)
//!
//! The minus sign is the paper's `v + w W (Y - x̂)` under t = 1 - τ, whose velocity
//! points the other way: a step then moves x̂ a fraction |dt| w of the way toward Y.
//! w(t) = min(β, (t² + (1-t)²) / (t (1-t)), 1/|dt|): the paper's ΠGDM weight
//! (1-τ)/(τ r²_τ) with r²_τ = (1-τ)²/((1-τ)² + τ²) rewritten in t, capped by the
//! guidance cap β, and by 1/|dt| so no step moves x̂ past the target (two-step's first
//! step spans 0.7 of the time; the paper's β = 5 with 5 steps is exactly this bound).
//!
//! The paper's own guidance ([`GuidanceMode::Vjp`]) carries the error back through the
//! model: g = (Y - x̂)ᵀ diag(W) ∂x̂/∂x, a vector-Jacobian product of the action expert's
//! velocity with respect to its input x (the prefix K/V held constant), and
//!
//!   v' = v - w(t) · g,   g = e - t · (∂v/∂x)ᵀ e,   e = W ⊙ (Y - x̂)
//!
//! since ∂x̂/∂x = I - t ∂v/∂x; taking ∂v/∂x = 0 gives the constant form. The same signs
//! and weight w(t) apply: the paper's v + w g in its time τ = 1 - t, where v points the
//! other way. One extra backward pass per evaluation, through the differentiable route
//! of `cpu::autodiff`.

use candle_core::{Device, Tensor};
use serde::Serialize;
use std::time::{Duration, Instant};

use crate::model::error::{ModelError, Result};
use crate::model::input::prompt_digest::PromptDigest;
use crate::model::kernels::autodiff::Traced;

/// The paper's guidance weight cap β.
pub const DEFAULT_MAX_GUIDANCE: f32 = 5.0;

/// How guidance turns the error to the committed chunk into a velocity correction (see
/// the module's doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum GuidanceMode {
    /// The velocity taken as constant in x: no backward pass (LeRobot's form).
    #[default]
    Constant,
    /// The paper's vector-Jacobian product through the action expert: one backward pass
    /// per velocity evaluation.
    Vjp,
}

/// A request's RTC fields, and what the server adds to them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtcOptions {
    /// Actions of the committed chunk the robot had executed when it took this
    /// observation (its own count). None: estimated from the time since the chunk was
    /// sent and `hz`.
    pub executed: Option<usize>,
    /// Actions it will execute from the committed chunk while this call is served. None:
    /// estimated from the session's recent Act latency and `hz`, clamped to what the
    /// chunk can overlap.
    pub delay: Option<usize>,
    /// The execution horizon s: where the prefix weights reach 0 (d <= s <= H - d). None:
    /// H / 2 brought into that range.
    pub horizon: Option<usize>,
    /// The robot's control rate (actions per second), for the estimates.
    pub hz: Option<f32>,
    /// false: measure the boundary jump against the committed chunk but sample as if RTC
    /// were off (to compare the two on one robot).
    pub guidance: bool,
    /// The guidance weight cap β (the server's `--rtc-max-guidance`).
    pub max_guidance: f32,
    /// The guidance's form (the server's `--rtc-guidance`).
    pub mode: GuidanceMode,
    /// The session's recent Act latency (a windowed percentile over its own Acts, queue
    /// included), filled by the engine.
    pub latency: Option<Duration>,
}

impl Default for RtcOptions {
    fn default() -> Self {
        RtcOptions {
            executed: None,
            delay: None,
            horizon: None,
            hz: None,
            guidance: true,
            max_guidance: DEFAULT_MAX_GUIDANCE,
            mode: GuidanceMode::Constant,
            latency: None,
        }
    }
}

impl RtcOptions {
    /// A request's fields as the HTTP and gRPC messages carry them: counts as u32,
    /// guidance on unless switched off; the server's settings stay at their defaults.
    pub fn requested(
        executed: Option<u32>,
        delay: Option<u32>,
        horizon: Option<u32>,
        hz: Option<f32>,
        guidance: Option<bool>,
    ) -> RtcOptions {
        RtcOptions {
            executed: executed.map(|v| v as usize),
            delay: delay.map(|v| v as usize),
            horizon: horizon.map(|v| v as usize),
            hz,
            guidance: guidance.unwrap_or(true),
            ..RtcOptions::default()
        }
    }
}

/// The chunk a session last returned, kept for the next request's guidance.
#[derive(Debug, Clone)]
pub struct Committed {
    /// [horizon, robot_dim] as sent.
    pub robot: Vec<f32>,
    pub robot_dim: usize,
    /// [horizon, model_dim] in model units (normalised, padded), what guidance targets.
    pub model: Vec<f32>,
    pub model_dim: usize,
    pub horizon: usize,
    /// A chunk for another prompt is another task's plan: never guided toward.
    pub prompt: PromptDigest,
    pub sent_at: Instant,
}

impl Committed {
    pub fn size_bytes(&self) -> usize {
        (self.robot.len() + self.model.len()) * std::mem::size_of::<f32>()
            + PromptDigest::size_bytes()
    }
}

/// Where a number came from: the client's request or the server's estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    Request,
    Estimated,
    /// The server's estimate was more than the chunk can overlap (d > H - d, past the
    /// requested execution horizon, or past the committed chunk's end), so the largest
    /// delay that fits was used instead: the robot will likely reach the end of the
    /// guided prefix before the chunk arrives.
    Clamped,
}

impl Source {
    pub const ALL: [Source; 3] = [Source::Request, Source::Estimated, Source::Clamped];

    pub fn as_str(self) -> &'static str {
        match self {
            Source::Request => "request",
            Source::Estimated => "estimated",
            Source::Clamped => "clamped",
        }
    }
}

/// Why an RTC request got an unguided (cold) chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ColdReason {
    /// The session has returned no chunk yet (or lost it with its cache).
    NoCommittedChunk,
    /// The committed chunk was for another prompt.
    PromptChanged,
    /// The robot has executed the whole committed chunk, or will have before this one
    /// arrives (e + d > H).
    CommittedChunkExhausted,
}

impl ColdReason {
    pub fn as_str(self) -> &'static str {
        match self {
            ColdReason::NoCommittedChunk => "no_committed_chunk",
            ColdReason::PromptChanged => "prompt_changed",
            ColdReason::CommittedChunkExhausted => "committed_chunk_exhausted",
        }
    }
}

/// What RTC did for one chunk, for the reply and the metrics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RtcFacts {
    /// `guided`, `measured` (guidance off) or `cold`.
    pub status: &'static str,
    pub cold_reason: Option<ColdReason>,
    /// e, d and s as used (0 on a cold chunk), and where e and d came from.
    pub executed: usize,
    pub executed_source: Source,
    pub delay: usize,
    pub delay_source: Source,
    pub horizon: usize,
    /// L2 in robot units between the committed action the robot is on when the new chunk
    /// arrives and the new chunk's action for that step; None on a cold chunk.
    pub boundary_jump: Option<f32>,
}

/// A resolved RTC request against a committed chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub executed: usize,
    pub executed_source: Source,
    pub delay: usize,
    pub delay_source: Source,
    pub horizon: usize,
    /// Per action of the new chunk, [H].
    pub weights: Vec<f32>,
}

impl Plan {
    /// The prefix weights W as a tensor [H, 1], broadcast over the action dimension.
    pub fn weights_tensor(&self, device: &Device) -> Result<Tensor> {
        Ok(Tensor::from_vec(
            self.weights.clone(),
            (self.weights.len(), 1),
            device,
        )?)
    }
}

/// What an RTC request resolves to.
#[derive(Debug, Clone, PartialEq)]
pub enum Resolution {
    Cold(ColdReason),
    Plan(Plan),
}

impl Resolution {
    /// The facts of a chunk sampled under this resolution (`guided`: with a guide),
    /// `actions` in robot units, `committed` the chunk it followed.
    pub fn facts(&self, guided: bool, actions: &[f32], committed: Option<&Committed>) -> RtcFacts {
        let (status, cold_reason, plan) = match self {
            Resolution::Cold(why) => ("cold", Some(*why), None),
            Resolution::Plan(p) if guided => ("guided", None, Some(p)),
            Resolution::Plan(p) => ("measured", None, Some(p)),
        };
        RtcFacts {
            status,
            cold_reason,
            executed: plan.map_or(0, |p| p.executed),
            executed_source: plan.map_or(Source::Request, |p| p.executed_source),
            delay: plan.map_or(0, |p| p.delay),
            delay_source: plan.map_or(Source::Request, |p| p.delay_source),
            horizon: plan.map_or(0, |p| p.horizon),
            boundary_jump: plan
                .zip(committed)
                .map(|(p, c)| boundary_jump(actions, c, p)),
        }
    }
}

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

/// The paper's soft mask (its eq. 5): 1 for i < d, c_i (e^{c_i} - 1) / (e - 1) with
/// c_i = (end - i) / (end - d + 1) for d <= i < end, 0 from `end` on.
pub fn prefix_weights(d: usize, end: usize, h: usize) -> Vec<f32> {
    (0..h)
        .map(|i| {
            if i < d.min(end) {
                1.0
            } else if i < end {
                let c = (end - i) as f64 / (end - d + 1) as f64;
                (c * c.exp_m1() / std::f64::consts::E.exp_m1()) as f32
            } else {
                0.0
            }
        })
        .collect()
}

/// The guidance weight at time `t` for a step spanning `step` of the time (see the
/// module's doc).
pub fn guidance_weight(t: f32, max_guidance: f32, step: f32) -> f32 {
    let t = t as f64;
    let ideal = if t <= 0.0 || t >= 1.0 {
        f64::INFINITY
    } else {
        (t * t + (1.0 - t) * (1.0 - t)) / (t * (1.0 - t))
    };
    ideal.min(max_guidance as f64).min(1.0 / step as f64) as f32
}

/// The guided velocity field for one chunk: the target and weights as tensors.
pub struct Guide {
    target: Tensor,
    /// [H, 1], broadcast over the action dimension.
    weights: Tensor,
    max_guidance: f32,
    mode: GuidanceMode,
}

impl Guide {
    /// Y_i = committed[e + i] for i < H - e (zero after, where the weight is 0).
    pub fn new(plan: &Plan, c: &Committed, max_guidance: f32, device: &Device) -> Result<Guide> {
        let (h, dim) = (c.horizon, c.model_dim);
        let mut target = vec![0f32; h * dim];
        let rest = &c.model[plan.executed * dim..];
        target[..rest.len()].copy_from_slice(rest);
        Ok(Guide {
            target: Tensor::from_vec(target, (h, dim), device)?,
            weights: plan.weights_tensor(device)?,
            max_guidance,
            mode: GuidanceMode::Constant,
        })
    }

    /// This guide with its correction taken in `mode`.
    pub fn with_mode(self, mode: GuidanceMode) -> Guide {
        Guide { mode, ..self }
    }

    pub fn mode(&self) -> GuidanceMode {
        self.mode
    }

    /// The plan's prefix weights W, [H, 1] f32: 1 for the first d actions, decaying to 0 at
    /// the execution horizon. Two-step fades a fitted adaptor's correction out by them
    /// ([`sampler::combine`](crate::model::sampling::sampler::combine)).
    pub fn prefix_weights(&self) -> &Tensor {
        &self.weights
    }

    /// The guided velocity at `x`, `t` for a step spanning `step`, where `field` is the
    /// model's velocity at t (called once, on x or on a tracked copy of it).
    pub fn guided(
        &self,
        x: &Tensor,
        t: f32,
        step: f32,
        field: impl FnOnce(&Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        match self.mode {
            GuidanceMode::Constant => self.velocity(x, t, field(x)?, step),
            GuidanceMode::Vjp => self.velocity_vjp(x, t, step, field),
        }
    }

    /// W ⊙ (Y - (x - t v)): the weighted error of the clean estimate.
    fn weighted_error(&self, x: &Tensor, t: f32, v: &Tensor) -> Result<Tensor> {
        let dtype = x.dtype();
        let clean = (x - (v * t as f64)?)?;
        Ok(
            (self.target.to_dtype(dtype)? - clean)?
                .broadcast_mul(&self.weights.to_dtype(dtype)?)?,
        )
    }

    /// v' = v - w(t) W ⊙ (Y - (x - t v)) for a step spanning `step` of the time.
    pub fn velocity(&self, x: &Tensor, t: f32, v: Tensor, step: f32) -> Result<Tensor> {
        let w = guidance_weight(t, self.max_guidance, step);
        if w == 0.0 {
            return Ok(v);
        }
        let err = self.weighted_error(x, t, &v)?;
        Ok((v - (err * w as f64)?)?)
    }

    /// v' = v - w(t) g with g = (Y - x̂)ᵀ diag(W) ∂x̂/∂x = e - t (∂v/∂x)ᵀ e, the
    /// Jacobian by a backward pass: `field` runs on a tracked copy of `x` with this
    /// thread's model stages differentiable (`cpu::autodiff`), and (∂v/∂x)ᵀ e is the
    /// gradient of <e, v> (e held constant) with respect to x.
    pub fn velocity_vjp(
        &self,
        x: &Tensor,
        t: f32,
        step: f32,
        field: impl FnOnce(&Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let w = guidance_weight(t, self.max_guidance, step);
        if w == 0.0 {
            return field(x);
        }
        let traced = Traced::run(x, field)?;
        let v = traced.value();
        let err = self.weighted_error(x, t, &v)?;
        let g = (&err - (traced.vjp(&err)? * t as f64)?)?;
        Ok((v - (g * w as f64)?)?)
    }
}

/// L2 between the committed action the robot is on when the new chunk arrives (the
/// d-th it executes during the call, C[e + d - 1]; C[e] when d = 0) and the new chunk's
/// action for that same step, N[d - 1]: what the robot does next, N[d], continues N, so
/// this is the step in position the switch adds to the motion. Both [H, dim], robot
/// units.
pub fn boundary_jump(new: &[f32], c: &Committed, plan: &Plan) -> f32 {
    let dim = c.robot_dim;
    let j = plan
        .delay
        .saturating_sub(1)
        .min(c.horizon - plan.executed - 1);
    let a = &new[j * dim..(j + 1) * dim];
    let b = &c.robot[(plan.executed + j) * dim..(plan.executed + j + 1) * dim];
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

#[cfg(test)]
#[path = "rtc_tests.rs"]
mod tests;
