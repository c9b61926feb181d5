//! A request's RTC options, the committed chunk a session keeps, and what a reply reports
//! of the plan it served.

use candle_core::{Device, Tensor};
use std::time::{Duration, Instant};

use crate::model::error::Result;
use crate::model::input::prompt_digest::PromptDigest;

/// The paper's guidance weight cap β.
pub const DEFAULT_MAX_GUIDANCE: f32 = 5.0;

/// How guidance turns the error to the committed chunk into a velocity correction (see
/// the module's doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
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
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Request,
    Estimated,
    /// The server's estimate was more than the chunk can overlap (d > H - d, past the
    /// requested execution horizon, or past the committed chunk's end), so the largest
    /// delay that fits was used instead: the robot will likely reach the end of the
    /// guided prefix before the chunk arrives.
    Clamped,
}

/// Why an RTC request got an unguided (cold) chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColdReason {
    /// The session has returned no chunk yet (or lost it with its cache).
    NoCommittedChunk,
    /// The committed chunk was for another prompt.
    PromptChanged,
    /// The robot has executed the whole committed chunk, or will have before this one
    /// arrives (e + d > H).
    CommittedChunkExhausted,
}

/// What RTC did with a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtcStatus {
    /// Sampled with guidance toward the committed chunk.
    Guided,
    /// Planned against the committed chunk, sampled without guidance (guidance off), so
    /// its boundary jump is measured.
    Measured,
    /// No committed chunk to follow (see `cold_reason`).
    Cold,
}

/// What RTC did for one chunk, for the reply and the metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtcFacts {
    pub status: RtcStatus,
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
            Resolution::Cold(why) => (RtcStatus::Cold, Some(*why), None),
            Resolution::Plan(p) if guided => (RtcStatus::Guided, None, Some(p)),
            Resolution::Plan(p) => (RtcStatus::Measured, None, Some(p)),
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
