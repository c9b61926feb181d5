//! Warm-start sampling: a chunk started from the session's last one instead of from pure
//! noise. Consecutive chunks of a closed loop plan nearly the same motion, offset by the
//! actions the robot executed in between, so the flow need not be integrated from t = 1.
//!
//! In pi0's time (x at t = 1 is noise, at t = 0 actions; a training sample at t is
//! `t · noise + (1 - t) · actions`), the last chunk C, shifted by the `e` actions the robot
//! executed when it took this observation (row i is C[i + e], the last row repeated past
//! C's end), is noised to the start time τ as a training sample would be,
//!
//!   x_τ = τ · noise + (1 - τ) · shift(C, e),
//!
//! and integrated from τ to 0 in `steps` Euler steps (dt = -τ / steps): one or two
//! velocity evaluations where a cold chunk needs ten. The published recipe is τ = 0.5, one
//! step; the default is 0.7, measured on the demo policy. A chunk with nothing sound to start from starts cold (see [`ColdReason`]); it is
//! then sampled by the two-step sampler, with the fitted adaptor where there is one.

use candle_core::{Device, Tensor};

use crate::model::error::{ModelError, Result};
use crate::model::input::prompt_digest::PromptDigest;
use crate::model::sampling::rtc::Committed;
use crate::model::sampling::steps::{drive, EulerSteps};

/// The start time τ measured best on the demo policy (docs/demo-policy.md: 0.7 of 0.3-0.9,
/// for one step and for two). The published recipe's 0.5, half the last chunk and half
/// fresh noise, lost 12 to 26 points there: nearer the last plan, the policy answers
/// less of what it now sees.
pub const DEFAULT_WARM_START_TIME: f32 = 0.7;

/// Most velocity evaluations a warm-started chunk may take: the point is few.
pub const MAX_WARM_STEPS: usize = 4;

/// Refuses a warm-start step count outside 1..=[`MAX_WARM_STEPS`], naming `sampler`.
pub fn check_steps(steps: usize) -> Result<()> {
    if (1..=MAX_WARM_STEPS).contains(&steps) {
        return Ok(());
    }
    Err(ModelError::invalid(
        "sampler",
        format!("warm start takes 1 to {MAX_WARM_STEPS} steps, got {steps}"),
    ))
}

/// A request's warm-start settings (used by `Sampler::Warm` only).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WarmStart {
    /// τ, in (0, 1): how much of the start is fresh noise.
    pub start_time: f32,
    /// Actions of the session's last chunk the robot had executed when it took this
    /// observation. None: the RTC plan's count when the request asks for RTC, else the
    /// request is refused naming `executed`.
    pub executed: Option<usize>,
}

impl Default for WarmStart {
    fn default() -> Self {
        WarmStart {
            start_time: DEFAULT_WARM_START_TIME,
            executed: None,
        }
    }
}

impl WarmStart {
    /// Refuses a start time outside (0, 1) and a count past the chunk, naming the field.
    pub fn validate(&self, horizon: usize) -> Result<()> {
        let t = self.start_time;
        if !(t.is_finite() && t > 0.0 && t < 1.0) {
            return Err(ModelError::invalid(
                "warm_start_time",
                format!("must lie strictly between 0 and 1, got {t}"),
            ));
        }
        if let Some(e) = self.executed.filter(|&e| e > horizon) {
            return Err(ModelError::invalid(
                "executed",
                format!("{e} exceeds the chunk's {horizon} actions"),
            ));
        }
        Ok(())
    }
}

/// Why a warm-start request got a cold chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, strum::IntoStaticStr, strum::VariantArray)]
#[strum(serialize_all = "snake_case")]
pub enum ColdReason {
    /// The session has returned no chunk yet (or lost it with its cache).
    NoPreviousChunk,
    /// The last chunk was for another instruction: another task's plan.
    PromptChanged,
    /// The drift rule found the scene changed too much for the session's cache this Act
    /// (a camera cut, a reset): the last plan was made for another scene.
    SceneCut,
    /// The robot had executed the whole last chunk: nothing of it is left to continue.
    PreviousChunkExhausted,
}

impl ColdReason {
    pub fn as_str(self) -> &'static str {
        self.into()
    }
}

/// What warm start did for one chunk, for the reply and the metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WarmFacts {
    /// Started from the last chunk (else cold, see `cold_reason`).
    pub warm: bool,
    pub cold_reason: Option<ColdReason>,
    /// The shift applied to the last chunk (0 on a cold chunk).
    pub executed: usize,
    /// τ (1 on a cold chunk, which starts from pure noise).
    pub start_time: f32,
    /// Velocity evaluations the chunk took.
    pub evaluations: usize,
}

impl WarmFacts {
    /// A chunk started from the last one shifted by `executed`, noised to `start_time`,
    /// then `evaluations` Euler steps.
    pub fn started_warm(executed: usize, start_time: f32, evaluations: usize) -> WarmFacts {
        WarmFacts {
            warm: true,
            cold_reason: None,
            executed,
            start_time,
            evaluations,
        }
    }

    /// A chunk that started cold (`why`), sampled two-step from pure noise.
    pub fn started_cold(why: ColdReason) -> WarmFacts {
        WarmFacts {
            warm: false,
            cold_reason: Some(why),
            executed: 0,
            start_time: 1.0,
            evaluations: crate::model::sampling::sampler::Sampler::TwoStep.velocity_evaluations(),
        }
    }
}

/// Where a warm-start request starts: the shifted last chunk, or cold.
#[derive(Debug, Clone, PartialEq)]
pub enum Start {
    /// The last chunk's model actions shifted by `executed`, [H, D] row-major.
    Warm {
        shifted: Vec<f32>,
        executed: usize,
    },
    Cold(ColdReason),
}

/// Decides the start of a warm-start chunk. `executed` is the count resolved from the
/// request (or its RTC plan); `scene_cut` whether the drift rule fired on this Act.
pub fn resolve(
    committed: Option<&Committed>,
    prompt: PromptDigest,
    executed: usize,
    scene_cut: bool,
) -> Start {
    let Some(c) = committed else {
        return Start::Cold(ColdReason::NoPreviousChunk);
    };
    if c.prompt != prompt {
        return Start::Cold(ColdReason::PromptChanged);
    }
    if scene_cut {
        return Start::Cold(ColdReason::SceneCut);
    }
    if executed >= c.horizon {
        return Start::Cold(ColdReason::PreviousChunkExhausted);
    }
    Start::Warm {
        shifted: shift(&c.model, c.horizon, c.model_dim, executed),
        executed,
    }
}

/// `chunk` ([horizon, dim] row-major) advanced by `executed` rows: row i is row
/// `i + executed`, the last row held past the end (the robot stays where the plan ends).
pub fn shift(chunk: &[f32], horizon: usize, dim: usize, executed: usize) -> Vec<f32> {
    (0..horizon)
        .flat_map(|i| {
            let src = (i + executed).min(horizon - 1);
            chunk[src * dim..(src + 1) * dim].iter().copied()
        })
        .collect()
}

/// x_τ = τ · noise + (1 - τ) · start: the shifted chunk noised to the start time as a
/// training sample at τ is.
pub fn noised_start(noise: &Tensor, shifted: &[f32], tau: f32, device: &Device) -> Result<Tensor> {
    let start = Tensor::from_slice(shifted, noise.dims2()?, device)?.to_dtype(noise.dtype())?;
    Ok(((noise * tau as f64)? + (start * (1.0 - tau) as f64)?)?)
}

/// Euler from `tau` to 0 in `steps` steps (dt = -tau / steps), time accumulated in f32.
pub fn euler_from(
    x: &Tensor,
    tau: f32,
    steps: usize,
    v: impl FnMut(&Tensor, f32) -> Result<Tensor>,
) -> Result<Tensor> {
    let mut s = EulerSteps::new(x, tau, steps);
    drive(&mut s, v)?;
    Ok(s.into_sample())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_util::max_abs_diff;
    use std::time::Instant;

    fn committed(model: Vec<f32>, horizon: usize, dim: usize, prompt: &str) -> Committed {
        Committed {
            robot: model.clone(),
            robot_dim: dim,
            model,
            model_dim: dim,
            horizon,
            prompt: PromptDigest::of(prompt),
            sent_at: Instant::now(),
        }
    }

    #[test]
    fn the_shift_drops_the_executed_rows_and_holds_the_last() {
        let chunk: Vec<f32> = (0..8).map(|v| v as f32).collect(); // 4 rows of 2
        assert_eq!(shift(&chunk, 4, 2, 0), chunk);
        assert_eq!(shift(&chunk, 4, 2, 1), [2., 3., 4., 5., 6., 7., 6., 7.]);
        assert_eq!(shift(&chunk, 4, 2, 3), [6., 7., 6., 7., 6., 7., 6., 7.]);
    }

    #[test]
    fn a_chunk_starts_cold_without_a_sound_plan_to_continue() {
        let p = PromptDigest::of("pick up the red cube");
        let c = committed(
            (0..8).map(|v| v as f32).collect(),
            4,
            2,
            "pick up the red cube",
        );
        assert_eq!(
            resolve(None, p, 1, false),
            Start::Cold(ColdReason::NoPreviousChunk)
        );
        let other = PromptDigest::of("pick up the blue cube");
        assert_eq!(
            resolve(Some(&c), other, 1, false),
            Start::Cold(ColdReason::PromptChanged)
        );
        assert_eq!(
            resolve(Some(&c), p, 1, true),
            Start::Cold(ColdReason::SceneCut)
        );
        assert_eq!(
            resolve(Some(&c), p, 4, false),
            Start::Cold(ColdReason::PreviousChunkExhausted)
        );
        match resolve(Some(&c), p, 2, false) {
            Start::Warm { shifted, executed } => {
                assert_eq!(executed, 2);
                assert_eq!(shifted, [4., 5., 6., 7., 6., 7., 6., 7.]);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn settings_outside_their_range_name_the_field() {
        let ok = WarmStart::default();
        assert!(ok.validate(10).is_ok());
        for t in [0.0, 1.0, -0.5, f32::NAN] {
            let e = WarmStart {
                start_time: t,
                ..ok
            }
            .validate(10)
            .unwrap_err()
            .to_string();
            assert!(e.contains("warm_start_time"), "{e}");
        }
        let e = WarmStart {
            executed: Some(11),
            ..ok
        }
        .validate(10)
        .unwrap_err()
        .to_string();
        assert!(e.contains("executed") && e.contains("11"), "{e}");
        // The whole chunk executed is a cold start, not an error.
        assert!(WarmStart {
            executed: Some(10),
            ..ok
        }
        .validate(10)
        .is_ok());
    }

    #[test]
    fn a_straight_flow_from_the_noised_start_lands_on_its_target() {
        // For a target `a` reached along straight paths from each noise, the velocity at
        // (x, t) is (x - a) / t: Euler from any start time lands on `a` exactly, in one
        // step or two, and the start is the training sample at τ.
        let dev = Device::Cpu;
        let noise = Tensor::randn(0f32, 1.0, (4, 3), &dev).unwrap();
        let target: Vec<f32> = (0..12).map(|v| v as f32 * 0.1).collect();
        let a = Tensor::from_slice(&target, (4, 3), &dev).unwrap();
        for (tau, steps) in [(0.5, 1), (0.3, 2), (0.8, 2)] {
            let x = noised_start(&noise, &target, tau, &dev).unwrap();
            let want =
                ((&noise * tau as f64).unwrap() + (&a * (1.0 - tau) as f64).unwrap()).unwrap();
            assert!(max_abs_diff(&x, &want) < 1e-6);
            let mut times = vec![];
            let out = euler_from(&x, tau, steps, |x, t| {
                times.push(t);
                Ok(((x - &a)? / t as f64)?)
            })
            .unwrap();
            assert!(max_abs_diff(&out, &a) < 1e-5, "tau {tau} steps {steps}");
            assert_eq!(times.len(), steps);
            assert_eq!(times[0], tau);
        }
    }
}
