//! Flow-matching samplers over a velocity field v(x, t): Euler (pi0's convention,
//! t = 1 -> 0, dt = -1/N) and the two-step sampler with the fitted adaptor.

use candle_core::Tensor;

use crate::model::error::Result;
use crate::model::sampling::adaptor::Adaptor;
use crate::model::sampling::schedule::MidTime;
pub use crate::model::sampling::steps::{combine, TwoStepTrace};
use crate::model::sampling::steps::{drive, EulerSteps, TwoStepSteps};

/// Most Euler steps a request may ask for: each is a full action-expert pass, so an
/// unbounded count would let one client hold the model.
pub const MAX_EULER_STEPS: usize = 100;

/// How a chunk is sampled (named on the wire by `crate::transport::wire::sampler_name`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampler {
    Euler {
        steps: usize,
    },
    TwoStep,
    /// `steps` Euler steps from the session's last chunk, shifted and noised to the warm
    /// start time (`sampling::warm`); a chunk with no sound start is sampled as `TwoStep`.
    Warm {
        steps: usize,
    },
}

impl Sampler {
    pub fn velocity_evaluations(&self) -> usize {
        match self {
            Sampler::Euler { steps } => *steps,
            Sampler::TwoStep => 2,
            Sampler::Warm { steps } => *steps,
        }
    }
}

/// Euler from t = 1 to 0 in `steps` steps: x <- x + dt * v(x, t), dt = -1/steps. Time is
/// accumulated in f32 as the reference implementation does.
pub fn euler(
    x: &Tensor,
    steps: usize,
    v: impl FnMut(&Tensor, f32) -> Result<Tensor>,
) -> Result<Tensor> {
    let mut s = EulerSteps::new(x, 1.0, steps);
    drive(&mut s, v)?;
    Ok(s.into_sample())
}

/// Two velocity evaluations combined by [`combine`]: by the adaptor's coefficients (plain
/// two-step Euler without one), its correction faded out over a guided chunk's `prefix`.
pub fn two_step(
    x_start: &Tensor,
    mid: MidTime,
    adaptor: Option<&Adaptor>,
    prefix: Option<&Tensor>,
    v: impl FnMut(&Tensor, f32) -> Result<Tensor>,
) -> Result<TwoStepTrace> {
    let mut s = TwoStepSteps::new(x_start, mid, adaptor, prefix);
    drive(&mut s, v)?;
    s.into_trace()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_util::max_abs_diff as max_diff;
    use candle_core::{DType, Device};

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
    fn plain_two_step_is_two_euler_steps_split_at_the_mid_time() {
        let dev = Device::Cpu;
        let x0 = Tensor::randn(0f32, 1.0, (4, 2), &dev).unwrap();
        // A field that depends on x and t, so the evaluation points matter.
        let field = |x: &Tensor, t: f32| -> Result<Tensor> {
            Ok(((x * (t as f64 * 1.5))? + (t as f64 - 0.2))?.sin()?)
        };
        for t_mid in [0.3, 0.5] {
            let mut calls = Vec::new();
            let mid = MidTime::new(t_mid).unwrap();
            let two = two_step(&x0, mid, None, None, |x, t| {
                calls.push(t);
                field(x, t)
            })
            .unwrap();
            assert_eq!(calls, vec![1.0, t_mid]);
            let first = -(1.0 - t_mid) as f64;
            let step1 = (&x0 + (field(&x0, 1.0).unwrap() * first).unwrap()).unwrap();
            let last = (field(&step1, t_mid).unwrap() * -t_mid as f64).unwrap();
            let step2 = (&step1 + last).unwrap();
            assert!(max_diff(&two.x, &step2) < 1e-6, "mid time {t_mid}");
        }
        // The paper's split is the default.
        let x = |mid| two_step(&x0, mid, None, None, field).unwrap().x;
        assert_eq!(max_diff(&x(MidTime::default()), &x(MidTime::PAPER)), 0.0);
    }

    #[test]
    fn a_prefix_fades_the_adaptors_correction_and_is_exact_at_both_ends() {
        use crate::model::sampling::adaptor::AdaptorWeights;
        let dev = Device::Cpu;
        let (h, d, hidden) = (4, 3, 2);
        let m = 2 * d + h * d;
        // An adaptor whose correction is a bias of 1 + i on action i (alpha, beta plain).
        let bias: Vec<f32> = (0..m)
            .map(|k| {
                if k < 2 * d {
                    0.0
                } else {
                    1.0 + ((k - 2 * d) / d) as f32
                }
            })
            .collect();
        let weights = AdaptorWeights {
            fc1_weight: Tensor::ones((hidden, h * d), DType::F32, &dev).unwrap(),
            fc1_bias: Tensor::zeros(hidden, DType::F32, &dev).unwrap(),
            fc2_weight: Tensor::zeros((m, hidden), DType::F32, &dev).unwrap(),
            fc2_bias: Tensor::from_vec(bias, m, &dev).unwrap(),
        };
        let mid = MidTime::PAPER;
        let a = Adaptor::from_weights(h, d, weights, 1.0, mid).unwrap();
        let x0 = Tensor::randn(0f32, 1.0, (h, d), &dev).unwrap();
        let v0 = Tensor::randn(0f32, 1.0, (h, d), &dev).unwrap();
        let vm = Tensor::randn(0f32, 1.0, (h, d), &dev).unwrap();
        let rows = |t: &Tensor| t.to_vec2::<f32>().unwrap();
        let plain = rows(&combine(&x0, &v0, &vm, mid, None, None).unwrap());
        let adapted = combine(&x0, &v0, &vm, mid, Some(&a), None).unwrap();
        // No prefix: the coefficients' combination, bit for bit.
        let direct = a.coefficients(&v0).unwrap().combine(&x0, &v0, &vm).unwrap();
        assert_eq!(rows(&adapted), rows(&direct));
        let adapted = rows(&adapted);
        let w = [1.0f32, 0.5, 0.25, 0.0];
        let mask = Tensor::from_vec(w.to_vec(), (h, 1), &dev).unwrap();
        let faded = rows(&combine(&x0, &v0, &vm, mid, Some(&a), Some(&mask)).unwrap());
        assert_eq!(faded[0], plain[0], "W = 1: plain two-step exactly");
        assert_eq!(faded[3], adapted[3], "W = 0: the adaptor's output exactly");
        for i in 1..3 {
            for j in 0..d {
                let want = plain[i][j] + (1.0 - w[i]) * (1.0 + i as f32);
                assert!((faded[i][j] - want).abs() < 1e-5, "{i} {j}");
            }
        }
        // Without an adaptor a prefix changes nothing; a mask of the wrong shape is refused.
        let none = rows(&combine(&x0, &v0, &vm, mid, None, Some(&mask)).unwrap());
        assert_eq!(none, plain);
        let bad = Tensor::ones((h, d), DType::F32, &dev).unwrap();
        assert!(combine(&x0, &v0, &vm, mid, Some(&a), Some(&bad)).is_err());
        // An adaptor fitted at another mid time is refused, not combined.
        let other = MidTime::new(0.5).unwrap();
        let e = combine(&x0, &v0, &vm, other, Some(&a), None).unwrap_err();
        assert!(e.to_string().contains("mid time 0.3"), "{e}");
    }
}
