//! Fits the adaptor's MLP to calibration samples by full-batch AdamW with candle autograd.
//!
//! The loss is computed with the serving code itself ([`Adaptor::batch_coefficients`] and
//! [`combine`](crate::model::sampling::adaptor::TwoStepCoefficients::combine)) over an adaptor whose
//! tensors are the optimiser's variables, so the fit scores the adaptor exactly as a request
//! will use it.

use candle_core::{DType, Tensor, Var};
use candle_nn::optim::{AdamW, Optimizer, ParamsAdamW};

use crate::model::error::{ModelError, Result};
use crate::model::sampling::adaptor::Adaptor;
use crate::model::sampling::schedule::MidTime;

/// One calibration sample; all `[H, D]` f32. `target` is the 10-step teacher's result from the
/// same `x_start` noise.
#[derive(Debug, Clone)]
pub struct CalibrationSample {
    pub x_start: Tensor,
    pub v0: Tensor,
    pub v_mid: Tensor,
    pub target: Tensor,
}

/// The part of each `[H, D]` chunk the fit and the error tables score: its first `actions`
/// actions and, of each, the first `dims` values. A robot gets the first `D_robot` values of an
/// action (the rest is the model's padding, dropped before the reply) and executes the first
/// few actions of a chunk before it asks again; an error anywhere else reaches no robot, and a
/// fit that scores it spends the adaptor there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Scored {
    pub actions: usize,
    pub dims: usize,
}

impl Scored {
    /// `t` (`[.., H, D]`) cut to the scored actions and values.
    pub fn narrow(&self, t: &Tensor) -> Result<Tensor> {
        let rank = t.rank();
        if self.actions == 0
            || self.dims == 0
            || rank < 2
            || t.dim(rank - 2)? < self.actions
            || t.dim(rank - 1)? < self.dims
        {
            return Err(ModelError::Config(format!(
                "scoring the first {} actions of {} values, but the chunk has shape {:?}",
                self.actions,
                self.dims,
                t.dims()
            )));
        }
        Ok(t.narrow(rank - 2, 0, self.actions)?
            .narrow(rank - 1, 0, self.dims)?)
    }

    /// `t` cut to the `scored` elements, or whole when None (every element scored).
    pub fn cut(scored: Option<Scored>, t: &Tensor) -> Result<Tensor> {
        match scored {
            Some(s) => s.narrow(t),
            None => Ok(t.clone()),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    pub hidden: usize,
    pub epochs: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    pub seed: u64,
    /// The mid time the samples' `v_mid` were taken at, which the adaptor records.
    pub mid: MidTime,
    /// What the loss counts; the whole chunk when None.
    pub scored: Option<Scored>,
}

impl Default for FitOptions {
    fn default() -> Self {
        // Full-batch AdamW on a tiny MLP: a few hundred steps at 1e-2 converge on calibration sets
        // of a few hundred samples; light weight decay pulls unused outputs back to "plain".
        Self {
            hidden: 64,
            epochs: 300,
            learning_rate: 1e-2,
            weight_decay: 1e-4,
            seed: 0,
            mid: MidTime::PAPER,
            scored: None,
        }
    }
}

/// The samples stacked field by field into `[N, H, D]` f32.
struct Batch {
    x_start: Tensor,
    v0: Tensor,
    v_mid: Tensor,
    target: Tensor,
}

impl Batch {
    fn stack(samples: &[CalibrationSample], dims: &[usize]) -> Result<Self> {
        let field = |name: &str, get: fn(&CalibrationSample) -> &Tensor| -> Result<Tensor> {
            let mut parts = Vec::with_capacity(samples.len());
            for (i, s) in samples.iter().enumerate() {
                let t = get(s);
                if t.dims() != dims {
                    return Err(ModelError::Config(format!(
                        "calibration sample {i}: {name} has shape {:?}, expected {dims:?}",
                        t.dims()
                    )));
                }
                parts.push(t.to_dtype(DType::F32)?);
            }
            Ok(Tensor::stack(&parts, 0)?)
        };
        Ok(Self {
            x_start: field("x_start", |s| &s.x_start)?,
            v0: field("v0", |s| &s.v0)?,
            v_mid: field("v_mid", |s| &s.v_mid)?,
            target: field("target", |s| &s.target)?,
        })
    }

    /// Mean squared error of `adaptor`'s two-step result to the targets, over the `scored`
    /// elements (every one when None).
    fn loss(&self, adaptor: &Adaptor, scored: Option<Scored>) -> Result<Tensor> {
        let coefficients = adaptor.batch_coefficients(&self.v0)?;
        let error = (coefficients.combine(&self.x_start, &self.v0, &self.v_mid)? - &self.target)?;
        Ok(Scored::cut(scored, &error)?.sqr()?.mean_all()?)
    }
}

/// `1 / RMS(v0)`, so tanh starts in its linear range whatever the velocity scale of the policy;
/// 1 for degenerate (all-zero or non-finite) data.
fn unit_rms_scale(v0: &Tensor) -> Result<f32> {
    let rms = v0.sqr()?.mean_all()?.to_scalar::<f32>()?.sqrt();
    Ok(if rms.is_finite() && rms > 0.0 {
        1.0 / rms
    } else {
        1.0
    })
}

/// Fits an adaptor by full-batch AdamW, minimising the mean squared error between the two-step
/// combination and the teacher's target over all samples and elements.
///
/// `progress(epoch, loss)` is called `opts.epochs + 1` times: epoch 0 reports the unfitted loss,
/// epoch k the loss after k optimiser steps. The parameters with the lowest loss seen are returned,
/// so the result is never worse than unfitted on the training set; a non-finite loss stops the fit.
pub fn fit(
    samples: &[CalibrationSample],
    opts: &FitOptions,
    mut progress: impl FnMut(usize, f32),
) -> Result<Adaptor> {
    let first = samples
        .first()
        .ok_or_else(|| ModelError::Config("adaptor fit: no calibration samples".into()))?;
    let dims = first.x_start.dims().to_vec();
    let [horizon, action_dim] = dims[..] else {
        return Err(ModelError::Config(format!(
            "adaptor fit: x_start must be [H, D], got {dims:?}"
        )));
    };
    let lr_ok = opts.learning_rate.is_finite() && opts.learning_rate > 0.0;
    let wd_ok = opts.weight_decay.is_finite() && opts.weight_decay >= 0.0;
    if !(lr_ok && wd_ok) {
        return Err(ModelError::Config(format!(
            "adaptor fit: bad learning rate {} or weight decay {}",
            opts.learning_rate, opts.weight_decay
        )));
    }
    let device = first.x_start.device();
    let batch = Batch::stack(samples, &dims)?;
    let input_scale = unit_rms_scale(&batch.v0)?;
    let init = Adaptor::new_unfitted(
        horizon,
        action_dim,
        opts.hidden,
        opts.seed,
        opts.mid,
        device,
    )?;

    // `Var::from_tensor` copies, so the optimiser's in-place updates leave `init` alone; the
    // trainable adaptor shares the variables' storage and so follows every step.
    let vars = init
        .weights()
        .try_map(|t| Ok(Var::from_tensor(t)?.into_inner()))?;
    let trainable =
        Adaptor::from_weights(horizon, action_dim, vars.clone(), input_scale, opts.mid)?;
    let params = ParamsAdamW {
        lr: opts.learning_rate,
        weight_decay: opts.weight_decay,
        ..ParamsAdamW::default()
    };
    let vars = vars
        .tensors()
        .into_iter()
        .map(Var::from_tensor)
        .collect::<candle_core::Result<Vec<Var>>>()?;
    let mut opt = AdamW::new(vars, params)?;

    let mut best = Adaptor::from_weights(
        horizon,
        action_dim,
        init.weights().clone(),
        input_scale,
        opts.mid,
    )?;
    let mut best_loss = f32::INFINITY;
    for epoch in 0..=opts.epochs {
        let loss = batch.loss(&trainable, opts.scored)?;
        let loss_value = loss.to_scalar::<f32>()?;
        progress(epoch, loss_value);
        if !loss_value.is_finite() {
            break;
        }
        if loss_value < best_loss {
            best_loss = loss_value;
            // A copy: the next step overwrites the variables in place.
            best = trainable.snapshot()?;
        }
        if epoch < opts.epochs {
            opt.backward_step(&loss)?;
        }
    }
    Ok(best)
}

#[cfg(test)]
#[path = "fit_tests.rs"]
mod tests;
