//! The error table: plain and fitted two-step, and 4-step Euler, against the 10-step teacher.

use anyhow::{ensure, Context};
use candle_core::Tensor;
use serde::Serialize;

use super::collect::Collected;
use super::fit::Scored;
use crate::model::sampling::adaptor::{Adaptor, TwoStepCoefficients};
use crate::stats::relative_l2;

#[derive(Debug, Clone, Serialize)]
pub struct HeldOutRow {
    pub sampler: String,
    pub velocity_evaluations: usize,
    pub mean: f32,
    pub median: f32,
    /// Mean over the training samples (two-step rows only: Euler-4 runs on held-out samples).
    pub train_mean: Option<f32>,
}

#[derive(Debug, Clone, Serialize)]
pub struct HeldOutTable {
    pub train_samples: usize,
    pub held_out_samples: usize,
    pub rows: Vec<HeldOutRow>,
}

impl HeldOutTable {
    /// The row of `sampler`'s name, if the table has it.
    pub fn row(&self, sampler: &str) -> Option<&HeldOutRow> {
        self.rows.iter().find(|r| r.sampler == sampler)
    }

    /// The held-out mean of the adaptor row `sampler` against plain two-step's.
    pub fn comparison(&self, sampler: &str) -> Option<super::Comparison> {
        Some(super::Comparison {
            adaptor: self.row(sampler)?.mean,
            plain: self.row("two-step (plain)")?.mean,
            measure: "mean relative L2 error",
            train_samples: self.train_samples,
            held_out_samples: self.held_out_samples,
        })
    }
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

pub(super) fn mean(v: &[f32]) -> f32 {
    crate::stats::mean(&f64s(v)) as f32
}

pub(super) fn median(v: &[f32]) -> f32 {
    crate::stats::median(&f64s(v)).unwrap_or(f64::NAN) as f32
}

/// Relative L2 error of `result` to `target` over the `scored` elements (all when None).
pub fn scored_error(
    result: &Tensor,
    target: &Tensor,
    scored: Option<Scored>,
) -> anyhow::Result<f32> {
    Ok(relative_l2(
        &Scored::cut(scored, result)?,
        &Scored::cut(scored, target)?,
    )?)
}

/// Relative L2 error to the teacher of the two-step combination with `coeffs(v0)` per sample.
pub fn two_step_errors(
    samples: &[Collected],
    scored: Option<Scored>,
    coeffs: impl Fn(&Tensor) -> crate::model::Result<TwoStepCoefficients>,
) -> anyhow::Result<Vec<f32>> {
    samples
        .iter()
        .map(|c| {
            let s = &c.sample;
            scored_error(
                &coeffs(&s.v0)?.combine(&s.x_start, &s.v0, &s.v_mid)?,
                &s.target,
                scored,
            )
        })
        .collect()
}

/// The error table: plain two-step, fitted two-step, 4-step Euler, all against the 10-step
/// result over the `scored` elements (all when None).
pub fn evaluate(
    adaptor: &Adaptor,
    train: &[Collected],
    held_out: &[Collected],
    scored: Option<Scored>,
) -> anyhow::Result<HeldOutTable> {
    ensure!(!held_out.is_empty(), "no held-out samples to evaluate");
    let (h, d) = (adaptor.horizon(), adaptor.action_dim());
    let device = held_out[0].sample.x_start.device().clone();
    let plain = |_: &Tensor| TwoStepCoefficients::plain(h, d, adaptor.mid_time(), &device);
    let fitted = |v0: &Tensor| adaptor.coefficients(v0);
    let euler4 = held_out
        .iter()
        .enumerate()
        .map(|(i, c)| {
            scored_error(
                c.euler4
                    .as_ref()
                    .with_context(|| format!("held-out sample {i} has no 4-step result"))?,
                &c.sample.target,
                scored,
            )
        })
        .collect::<anyhow::Result<Vec<f32>>>()?;
    let row = |name: &str, evals, errs: Vec<f32>, train: Option<Vec<f32>>| HeldOutRow {
        sampler: name.into(),
        velocity_evaluations: evals,
        mean: mean(&errs),
        median: median(&errs),
        train_mean: train.filter(|t| !t.is_empty()).map(|t| mean(&t)),
    };
    Ok(HeldOutTable {
        train_samples: train.len(),
        held_out_samples: held_out.len(),
        rows: vec![
            row(
                "two-step (plain)",
                2,
                two_step_errors(held_out, scored, plain)?,
                Some(two_step_errors(train, scored, plain)?),
            ),
            row(
                "two-step (fitted)",
                2,
                two_step_errors(held_out, scored, fitted)?,
                Some(two_step_errors(train, scored, fitted)?),
            ),
            row("euler-4", 4, euler4, None),
        ],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::fit::CalibrationSample;
    use crate::model::sampling::schedule::MidTime;
    use candle_core::{DType, Device};

    const H: usize = 3;
    const D: usize = 2;

    /// A sample whose teacher target is `scale` times plain two-step's result, with a 4-step
    /// result 5% off the target.
    fn sample(i: usize, scale: f64, held_out: bool) -> Collected {
        let dev = Device::Cpu;
        let field = |k: usize| {
            let v: Vec<f32> = (0..H * D)
                .map(|j| ((i * 7 + j * 3 + k) % 5) as f32 - 1.5)
                .collect();
            Tensor::from_vec(v, (H, D), &dev).unwrap()
        };
        let (x_start, v0, v_mid) = (field(0), field(1), field(2));
        let plain = TwoStepCoefficients::plain(H, D, MidTime::PAPER, &dev).unwrap();
        let two_step = plain.combine(&x_start, &v0, &v_mid).unwrap();
        let target = (two_step * scale).unwrap();
        let euler4 = held_out.then(|| (&target * 1.05).unwrap());
        Collected {
            sample: CalibrationSample {
                x_start,
                v0,
                v_mid,
                target,
            },
            euler4,
        }
    }

    #[test]
    fn rows_are_the_relative_errors_of_each_sampler() {
        // Plain two-step is off by |1 - 1/scale| relative to the target: 0.2 for 1.25, 0.5 for 2.
        let train = [sample(0, 1.25, false), sample(1, 1.25, false)];
        let held_out = [
            sample(2, 1.25, true),
            sample(3, 2.0, true),
            sample(4, 2.0, true),
        ];
        let unfitted = Adaptor::new_unfitted(H, D, 4, 0, MidTime::PAPER, &Device::Cpu).unwrap();
        let table = evaluate(&unfitted, &train, &held_out, None).unwrap();
        assert_eq!((table.train_samples, table.held_out_samples), (2, 3));
        let close = |a: f32, b: f32| (a - b).abs() < 1e-5;
        let [plain, fitted, euler4] = &table.rows[..] else {
            panic!("three rows expected, got {:?}", table.rows)
        };
        assert_eq!(plain.sampler, "two-step (plain)");
        assert!(
            close(plain.mean, 0.4) && close(plain.median, 0.5),
            "{plain:?}"
        );
        assert!(close(plain.train_mean.unwrap(), 0.2));
        // An unfitted adaptor is plain two-step.
        assert_eq!(
            (fitted.mean, fitted.train_mean),
            (plain.mean, plain.train_mean)
        );
        assert_eq!(
            (euler4.sampler.as_str(), euler4.velocity_evaluations),
            ("euler-4", 4)
        );
        assert!(close(euler4.mean, 0.05) && euler4.train_mean.is_none());

        // A held-out sample without its 4-step result, or no held-out samples, is an error.
        assert!(evaluate(&unfitted, &train, &train, None).is_err());
        assert!(evaluate(&unfitted, &train, &[], None).is_err());
        let zero = Tensor::zeros((H, D + 1), DType::F32, &Device::Cpu).unwrap();
        assert!(
            two_step_errors(&held_out, None, |_| Ok(TwoStepCoefficients {
                alpha: zero.clone(),
                beta: zero.clone(),
                bias: zero.clone(),
            }))
            .is_err()
        );
    }
}
