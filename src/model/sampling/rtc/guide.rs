//! The guidance itself: the soft mask over the chunk, the weight w(t), the guided
//! velocity (constant form or VJP), and the boundary jump a reply reports.

use candle_core::{Device, Tensor};

use crate::model::error::Result;
use crate::model::kernels::autodiff::Traced;
use crate::model::kernels::path::Compute;
use crate::model::sampling::rtc::options::{Committed, GuidanceMode, Plan};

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

    /// The guided velocity at `x`, `t` for a step spanning `step`, where `field(c, x)` is
    /// the model's velocity at t with its stages on route `c`: called once, on `served`
    /// (the policy's route), or traced on a tracked copy of x for the VJP.
    pub fn guided(
        &self,
        x: &Tensor,
        t: f32,
        step: f32,
        served: Compute,
        field: impl FnOnce(Compute, &Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        match self.mode {
            GuidanceMode::Constant => self.velocity(x, t, field(served, x)?, step),
            GuidanceMode::Vjp => self.velocity_vjp(x, t, step, served, field),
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
    /// Jacobian by a backward pass: `field` runs on a tracked copy of `x` on the traced
    /// route (`kernels::autodiff`), and (∂v/∂x)ᵀ e is the gradient of <e, v> (e held
    /// constant) with respect to x. Without guidance at t it runs once on `served`.
    pub fn velocity_vjp(
        &self,
        x: &Tensor,
        t: f32,
        step: f32,
        served: Compute,
        field: impl FnOnce(Compute, &Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let w = guidance_weight(t, self.max_guidance, step);
        if w == 0.0 {
            return field(served, x);
        }
        let traced = Traced::run(x, field)?;
        let v = traced.value();
        let err = self.weighted_error(x, t, &v)?;
        let g = (&err - (traced.vjp(&err)? * t as f64)?)?;
        Ok((v - (g * w as f64)?)?)
    }
}
