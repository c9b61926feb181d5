//! Flow-matching samplers over a velocity field v(x, t): Euler (pi0's convention,
//! t = 1 -> 0, dt = -1/N) and the two-step sampler with the fitted adaptor.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::adapter::{Adaptor, TwoStepCoefficients};
use super::error::Result;

/// Time of the second evaluation of the two-step sampler: where the 10-step solver is
/// after 7 steps.
pub const TWO_STEP_MID_TIME: f32 = 0.3;

/// Most Euler steps a request may ask for: each is a full action-expert pass, so an
/// unbounded count would let one client hold the model.
pub const MAX_EULER_STEPS: usize = 100;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Sampler {
    Euler { steps: usize },
    TwoStep,
}

impl Sampler {
    pub fn velocity_evaluations(&self) -> usize {
        match self {
            Sampler::Euler { steps } => *steps,
            Sampler::TwoStep => 2,
        }
    }
}

/// The name `FromStr` reads back: `two-step` or `euler-N`.
impl std::fmt::Display for Sampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Sampler::Euler { steps } => write!(f, "euler-{steps}"),
            Sampler::TwoStep => f.write_str("two-step"),
        }
    }
}

impl std::str::FromStr for Sampler {
    type Err = String;
    /// `two-step`, `euler` (10 steps) or `euler-N`.
    fn from_str(s: &str) -> Result<Self, String> {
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
}

/// Euler from t = 1 to 0 in `steps` steps: x <- x + dt * v(x, t), dt = -1/steps. Time is
/// accumulated in f32 as the reference implementation does.
pub fn euler(
    x: &Tensor,
    steps: usize,
    mut v: impl FnMut(&Tensor, f32) -> Result<Tensor>,
) -> Result<Tensor> {
    let dt = -1.0f32 / steps as f32;
    let mut t = 1.0f32;
    let mut x = x.clone();
    for _ in 0..steps {
        x = (&x + (v(&x, t)? * dt as f64)?)?;
        t += dt;
    }
    Ok(x)
}

/// The intermediate results of a two-step sample, also what calibration records.
pub struct TwoStepTrace {
    pub v0: Tensor,
    pub v_mid: Tensor,
    pub x: Tensor,
}

/// Two velocity evaluations combined by the adaptor's coefficients (plain two-step Euler
/// without one).
pub fn two_step(
    x_start: &Tensor,
    adaptor: Option<&Adaptor>,
    mut v: impl FnMut(&Tensor, f32) -> Result<Tensor>,
) -> Result<TwoStepTrace> {
    let v0 = v(x_start, 1.0)?;
    let x_mid = (x_start + (&v0 * (TWO_STEP_MID_TIME - 1.0) as f64)?)?;
    let v_mid = v(&x_mid, TWO_STEP_MID_TIME)?;
    let (h, d) = x_start.dims2()?;
    let coefficients = match adaptor {
        Some(a) => a.coefficients(&v0)?,
        None => TwoStepCoefficients::plain(h, d, x_start.device())?,
    };
    let x = coefficients.combine(x_start, &v0, &v_mid)?;
    Ok(TwoStepTrace { v0, v_mid, x })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_util::max_abs_diff as max_diff;
    use candle_core::Device;

    #[test]
    fn euler_is_exact_for_a_constant_field() {
        let dev = Device::Cpu;
        let noise = Tensor::randn(0f32, 1.0, (5, 3), &dev).unwrap();
        let action = Tensor::randn(0f32, 1.0, (5, 3), &dev).unwrap();
        // pi0's target velocity for a straight path: noise - action, constant in t.
        let vel = (&noise - &action).unwrap();
        let mut times = Vec::new();
        let x = euler(&noise, 10, |_, t| {
            times.push(t);
            Ok(vel.clone())
        })
        .unwrap();
        assert!(max_diff(&x, &action) < 1e-5);
        assert_eq!(times.len(), 10);
        assert_eq!(times[0], 1.0);
        assert!((times[9] - 0.1).abs() < 1e-6);
    }

    #[test]
    fn plain_two_step_equals_euler_at_one_and_point_three() {
        let dev = Device::Cpu;
        let x0 = Tensor::randn(0f32, 1.0, (4, 2), &dev).unwrap();
        // A field that depends on x and t, so the evaluation points matter.
        let field = |x: &Tensor, t: f32| -> Result<Tensor> {
            Ok(((x * (t as f64 * 1.5))? + (t as f64 - 0.2))?.sin()?)
        };
        let mut calls = Vec::new();
        let two = two_step(&x0, None, |x, t| {
            calls.push(t);
            field(x, t)
        })
        .unwrap();
        assert_eq!(calls, vec![1.0, 0.3]);
        let step1 = (&x0 + (field(&x0, 1.0).unwrap() * -0.7).unwrap()).unwrap();
        let step2 = (&step1 + (field(&step1, 0.3).unwrap() * -0.3).unwrap()).unwrap();
        assert!(max_diff(&two.x, &step2) < 1e-6);
    }

    #[test]
    fn sampler_names_parse() {
        assert_eq!("two-step".parse::<Sampler>().unwrap(), Sampler::TwoStep);
        assert_eq!(
            "euler".parse::<Sampler>().unwrap(),
            Sampler::Euler { steps: 10 }
        );
        assert_eq!(
            "euler-4".parse::<Sampler>().unwrap(),
            Sampler::Euler { steps: 4 }
        );
        assert!("euler-0".parse::<Sampler>().is_err());
        assert!("rk4".parse::<Sampler>().is_err());
        for s in [Sampler::TwoStep, Sampler::Euler { steps: 7 }] {
            assert_eq!(s.to_string().parse::<Sampler>().unwrap(), s);
        }
    }
}
