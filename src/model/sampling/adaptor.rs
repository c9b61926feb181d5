//! The two-step flow sampler's coefficient adaptor.
//!
//! The two-step sampler evaluates the velocity field only at `(x_start, 1)` (giving `v0`) and at
//! `(x_start - (1 - t_mid) v0, t_mid)` (giving `v_mid`; [`MidTime`], the paper's 0.3), and then
//! combines `x = x_start + alpha * v0 + beta * v_mid + bias`. With `alpha = -(1 - t_mid)`,
//! `beta = -t_mid`, `bias = 0` this is exactly two Euler steps. A small MLP `g_phi(v0)` predicts
//! corrections to those coefficients so that the two-step result tracks the 10-step Euler
//! teacher. It is fitted offline at one mid time (`vla-serve calibrate`, see
//! [`crate::calibrate::fit`]) and stored, with that mid time, as a small safetensors file.
//! Serving and fitting share [`Adaptor::batch_coefficients`] and [`TwoStepCoefficients::combine`],
//! so what the fit minimises is exactly what a request gets.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::model::error::{ModelError, Result};
use crate::model::sampling::schedule::MidTime;

const FC1_WEIGHT: &str = "fc1.weight";
const FC1_BIAS: &str = "fc1.bias";
const FC2_WEIGHT: &str = "fc2.weight";
const FC2_BIAS: &str = "fc2.bias";
const INPUT_SCALE: &str = "input_scale";
/// The mid time the adaptor was fitted at; files without it were fitted at the paper's.
const MID_TIME: &str = "mid_time";

/// Coefficients for one request (`alpha`, `beta` `[D]`, `bias` `[H, D]`) or for a batch of `N`
/// (`alpha`, `beta` `[N, 1, D]`, `bias` `[N, H, D]`); `alpha` and `beta` broadcast over the
/// horizon.
#[derive(Debug, Clone)]
pub struct TwoStepCoefficients {
    pub alpha: Tensor,
    pub beta: Tensor,
    pub bias: Tensor,
}

impl TwoStepCoefficients {
    /// Exactly two Euler steps split at `mid` for one request: alpha = -(1 - t_mid),
    /// beta = -t_mid, bias = 0.
    pub fn plain(horizon: usize, action_dim: usize, mid: MidTime, device: &Device) -> Result<Self> {
        Ok(Self {
            alpha: Tensor::full(mid.plain_alpha(), action_dim, device)?,
            beta: Tensor::full(mid.plain_beta(), action_dim, device)?,
            bias: Tensor::zeros((horizon, action_dim), DType::F32, device)?,
        })
    }

    /// `x_start + alpha * v0 + beta * v_mid + bias`; the inputs have the shape of `bias`. This is
    /// the only place the formula is written: the sampler, the fit's loss and the evaluation all
    /// call it.
    pub fn combine(&self, x_start: &Tensor, v0: &Tensor, v_mid: &Tensor) -> Result<Tensor> {
        let expected = self.bias.dims().to_vec();
        for (name, t) in [("x_start", x_start), ("v0", v0), ("v_mid", v_mid)] {
            if t.dims() != expected.as_slice() {
                return Err(ModelError::Config(format!(
                    "two-step combine: {name} has shape {:?}, expected {expected:?}",
                    t.dims()
                )));
            }
        }
        let x = (x_start + v0.broadcast_mul(&self.alpha)?)?;
        let x = (x + v_mid.broadcast_mul(&self.beta)?)?;
        Ok((x + &self.bias)?)
    }
}

/// The MLP's tensors, all f32: `fc1_weight` `[hidden, H*D]`, `fc1_bias` `[hidden]`,
/// `fc2_weight` `[2D + H*D, hidden]`, `fc2_bias` `[2D + H*D]`.
#[derive(Debug, Clone)]
pub struct AdaptorWeights {
    pub fc1_weight: Tensor,
    pub fc1_bias: Tensor,
    pub fc2_weight: Tensor,
    pub fc2_bias: Tensor,
}

impl AdaptorWeights {
    /// In file order: fc1.weight, fc1.bias, fc2.weight, fc2.bias.
    pub fn tensors(&self) -> [&Tensor; 4] {
        [
            &self.fc1_weight,
            &self.fc1_bias,
            &self.fc2_weight,
            &self.fc2_bias,
        ]
    }

    /// Applies `f` to each tensor (e.g. to copy them, or to wrap them as optimiser variables).
    pub fn try_map(&self, mut f: impl FnMut(&Tensor) -> Result<Tensor>) -> Result<Self> {
        Ok(Self {
            fc1_weight: f(&self.fc1_weight)?,
            fc1_bias: f(&self.fc1_bias)?,
            fc2_weight: f(&self.fc2_weight)?,
            fc2_bias: f(&self.fc2_bias)?,
        })
    }
}

/// `g_phi`: a one-hidden-layer MLP from `v0` (flattened, times `input_scale`) to
/// `(delta_alpha [D], delta_beta [D], bias [H*D])`, with `hidden = tanh(W1 x + b1)` and
/// `out = W2 hidden + b2`. W2 and b2 start at zero, so an unfitted adaptor reproduces the plain
/// coefficients exactly.
#[derive(Debug, Clone)]
pub struct Adaptor {
    horizon: usize,
    action_dim: usize,
    hidden: usize,
    weights: AdaptorWeights,
    /// Multiplies the input so that tanh works in its linear range (about 1 / RMS of v0).
    input_scale: f32,
    /// Where its `v_mid` is taken: the corrections are relative to plain two-step at this time.
    mid: MidTime,
}

/// Output width of the MLP: delta_alpha, delta_beta, bias.
fn out_dim(horizon: usize, action_dim: usize) -> usize {
    2 * action_dim + horizon * action_dim
}

/// Checks `fc1.weight` against the model's `H*D` inputs; returns the hidden width it fixes.
fn hidden_width(fc1_weight: &Tensor, n_in: usize) -> Result<usize> {
    let hidden = fc1_weight.dims().first().copied().unwrap_or(0);
    if fc1_weight.rank() != 2 || fc1_weight.dim(1)? != n_in || hidden == 0 {
        return Err(ModelError::TensorShape {
            name: FC1_WEIGHT.into(),
            expected: vec![hidden.max(1), n_in],
            actual: fc1_weight.dims().to_vec(),
        });
    }
    Ok(hidden)
}

fn check_shape(name: &str, t: &Tensor, expected: &[usize]) -> Result<()> {
    if t.dims() != expected {
        return Err(ModelError::TensorShape {
            name: name.into(),
            expected: expected.to_vec(),
            actual: t.dims().to_vec(),
        });
    }
    Ok(())
}

fn input_scale_ok(scale: f32) -> bool {
    scale.is_finite() && scale > 0.0
}

impl Adaptor {
    /// W1 is seeded N(0, 1/(H*D)) so the pre-activations of a unit-RMS input have about unit
    /// variance; b1, W2, b2 are zero.
    pub fn new_unfitted(
        horizon: usize,
        action_dim: usize,
        hidden: usize,
        seed: u64,
        mid: MidTime,
        device: &Device,
    ) -> Result<Self> {
        if horizon == 0 || action_dim == 0 || hidden == 0 {
            return Err(ModelError::Config(format!(
                "adaptor needs non-zero sizes, got horizon {horizon}, action dim {action_dim}, hidden {hidden}"
            )));
        }
        let n_in = horizon * action_dim;
        let m = out_dim(horizon, action_dim);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let normal = Normal::new(0.0f32, 1.0 / (n_in as f32).sqrt())
            .map_err(|e| ModelError::Config(format!("adaptor init: {e}")))?;
        let w1: Vec<f32> = (0..hidden * n_in)
            .map(|_| normal.sample(&mut rng))
            .collect();
        Ok(Self {
            horizon,
            action_dim,
            hidden,
            weights: AdaptorWeights {
                fc1_weight: Tensor::from_vec(w1, (hidden, n_in), device)?,
                fc1_bias: Tensor::zeros(hidden, DType::F32, device)?,
                fc2_weight: Tensor::zeros((m, hidden), DType::F32, device)?,
                fc2_bias: Tensor::zeros(m, DType::F32, device)?,
            },
            input_scale: 1.0,
            mid,
        })
    }

    /// An adaptor over `weights` as they are: the tensors are shared, not copied, so one built
    /// over an optimiser's variables follows every step (see [`Adaptor::snapshot`]). Shapes are
    /// checked against the horizon and action dim; the hidden width is `fc1_weight`'s.
    pub fn from_weights(
        horizon: usize,
        action_dim: usize,
        weights: AdaptorWeights,
        input_scale: f32,
        mid: MidTime,
    ) -> Result<Self> {
        let m = out_dim(horizon, action_dim);
        let hidden = hidden_width(&weights.fc1_weight, horizon * action_dim)?;
        check_shape(FC1_BIAS, &weights.fc1_bias, &[hidden])?;
        check_shape(FC2_WEIGHT, &weights.fc2_weight, &[m, hidden])?;
        check_shape(FC2_BIAS, &weights.fc2_bias, &[m])?;
        if let Some(t) = weights
            .tensors()
            .into_iter()
            .find(|t| t.dtype() != DType::F32)
        {
            return Err(ModelError::Config(format!(
                "adaptor weights must be f32, got {:?}",
                t.dtype()
            )));
        }
        if !input_scale_ok(input_scale) {
            return Err(ModelError::Config(format!(
                "adaptor: `{INPUT_SCALE}` must be positive and finite, got {input_scale}"
            )));
        }
        Ok(Self {
            horizon,
            action_dim,
            hidden,
            weights,
            input_scale,
            mid,
        })
    }

    /// The same adaptor over copies of its tensors, which later in-place updates of the
    /// originals (optimiser steps) leave alone.
    pub fn snapshot(&self) -> Result<Self> {
        Ok(Self {
            weights: self.weights.try_map(|t| Ok(t.copy()?))?,
            ..self.clone()
        })
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    pub fn hidden(&self) -> usize {
        self.hidden
    }

    pub fn input_scale(&self) -> f32 {
        self.input_scale
    }

    /// The mid time it was fitted at, which the two-step sampler must use with it.
    pub fn mid_time(&self) -> MidTime {
        self.mid
    }

    pub fn weights(&self) -> &AdaptorWeights {
        &self.weights
    }

    /// Coefficients for one request from its first velocity `v0` (`[H, D]`).
    pub fn coefficients(&self, v0: &Tensor) -> Result<TwoStepCoefficients> {
        let (h, d) = (self.horizon, self.action_dim);
        if v0.dims() != [h, d] {
            return Err(ModelError::Config(format!(
                "adaptor: v0 has shape {:?}, expected [{h}, {d}]",
                v0.dims()
            )));
        }
        let batch = self.batch_coefficients(&v0.unsqueeze(0)?)?;
        Ok(TwoStepCoefficients {
            alpha: batch.alpha.reshape(d)?,
            beta: batch.beta.reshape(d)?,
            bias: batch.bias.squeeze(0)?,
        })
    }

    /// Coefficients for `N` requests at once from their `v0` (`[N, H, D]`): alpha and beta
    /// `[N, 1, D]`, bias `[N, H, D]`. Differentiable in the weights, which is how the fit uses it.
    pub fn batch_coefficients(&self, v0: &Tensor) -> Result<TwoStepCoefficients> {
        let (h, d) = (self.horizon, self.action_dim);
        let n = match v0.dims() {
            &[n, vh, vd] if (vh, vd) == (h, d) => n,
            dims => {
                return Err(ModelError::Config(format!(
                    "adaptor: batched v0 has shape {dims:?}, expected [N, {h}, {d}]"
                )))
            }
        };
        let x = v0
            .to_dtype(DType::F32)?
            .reshape((n, h * d))?
            .affine(self.input_scale as f64, 0.0)?;
        let w = &self.weights;
        let hidden = x
            .matmul(&w.fc1_weight.t()?)?
            .broadcast_add(&w.fc1_bias)?
            .tanh()?;
        let out = hidden
            .matmul(&w.fc2_weight.t()?)?
            .broadcast_add(&w.fc2_bias)?;
        // Adding the plain constants to exact zeros keeps them exact for an unfitted adaptor.
        let alpha = out
            .narrow(1, 0, d)?
            .affine(1.0, self.mid.plain_alpha() as f64)?;
        let beta = out
            .narrow(1, d, d)?
            .affine(1.0, self.mid.plain_beta() as f64)?;
        let bias = out.narrow(1, 2 * d, h * d)?.reshape((n, h, d))?;
        Ok(TwoStepCoefficients {
            alpha: alpha.reshape((n, 1, d))?,
            beta: beta.reshape((n, 1, d))?,
            bias,
        })
    }

    /// Writes the adaptor as safetensors (names `fc1.weight`, `fc1.bias`, `fc2.weight`,
    /// `fc2.bias`, `input_scale`, `mid_time`).
    pub fn save(&self, path: &Path) -> Result<()> {
        let w = &self.weights;
        let device = w.fc1_weight.device();
        let scale = Tensor::new(&[self.input_scale], device)?;
        let mid = Tensor::new(&[self.mid.time()], device)?;
        let tensors = [
            (FC1_WEIGHT, &w.fc1_weight),
            (FC1_BIAS, &w.fc1_bias),
            (FC2_WEIGHT, &w.fc2_weight),
            (FC2_BIAS, &w.fc2_bias),
            (INPUT_SCALE, &scale),
            (MID_TIME, &mid),
        ];
        // Readable by other users (a server in a container), see `safetensors_write`.
        crate::model::weights::safetensors_write::save(tensors, None, path)
    }

    /// Loads an adaptor and checks it against the model's horizon and action dim; the hidden width
    /// is taken from `fc1.weight`, the mid time from `mid_time` (the paper's 0.3 where a file
    /// written before it was recorded lacks it). Errors name the offending tensor.
    pub fn load(path: &Path, horizon: usize, action_dim: usize, device: &Device) -> Result<Self> {
        let mut tensors =
            candle_core::safetensors::load(path, device).map_err(|e| ModelError::io(path, e))?;
        let n_in = horizon * action_dim;
        let m = out_dim(horizon, action_dim);

        // fc1.weight fixes the hidden width; its input size must be the model's H*D.
        let fc1_w = tensors
            .remove(FC1_WEIGHT)
            .ok_or_else(|| ModelError::MissingTensor {
                name: FC1_WEIGHT.into(),
                expected: vec![0, n_in],
            })?;
        let hidden = hidden_width(&fc1_w, n_in)?;
        let has_mid = tensors.contains_key(MID_TIME);
        let mut take = |name: &str, expected: Vec<usize>| -> Result<Tensor> {
            let t = tensors
                .remove(name)
                .ok_or_else(|| ModelError::MissingTensor {
                    name: name.into(),
                    expected: expected.clone(),
                })?;
            check_shape(name, &t, &expected)?;
            Ok(t)
        };
        let fc1_b = take(FC1_BIAS, vec![hidden])?;
        let fc2_w = take(FC2_WEIGHT, vec![m, hidden])?;
        let fc2_b = take(FC2_BIAS, vec![m])?;
        let scale = take(INPUT_SCALE, vec![1])?;
        let mid = match has_mid {
            true => {
                let t = take(MID_TIME, vec![1])?
                    .to_dtype(DType::F32)?
                    .to_vec1::<f32>()?[0];
                MidTime::new(t).map_err(|e| {
                    ModelError::Config(format!("adaptor {}: `{MID_TIME}`: {e}", path.display()))
                })?
            }
            false => MidTime::PAPER,
        };

        let weights = AdaptorWeights {
            fc1_weight: finite_f32(path, FC1_WEIGHT, fc1_w)?,
            fc1_bias: finite_f32(path, FC1_BIAS, fc1_b)?,
            fc2_weight: finite_f32(path, FC2_WEIGHT, fc2_w)?,
            fc2_bias: finite_f32(path, FC2_BIAS, fc2_b)?,
        };
        let input_scale = scale.to_dtype(DType::F32)?.to_vec1::<f32>()?[0];
        if !input_scale_ok(input_scale) {
            return Err(ModelError::Config(format!(
                "adaptor {}: `{INPUT_SCALE}` must be positive and finite, got {input_scale}",
                path.display()
            )));
        }
        Self::from_weights(horizon, action_dim, weights, input_scale, mid)
    }
}

/// Converts a loaded weight to f32 and refuses non-finite values: a NaN weight would silently
/// poison every action, so a corrupt file must fail at load time.
fn finite_f32(path: &Path, name: &str, t: Tensor) -> Result<Tensor> {
    let t = t.to_dtype(DType::F32)?;
    let sum = t.abs()?.sum_all()?.to_scalar::<f32>()?;
    if !sum.is_finite() {
        return Err(ModelError::Config(format!(
            "adaptor {}: tensor `{name}` has non-finite values",
            path.display()
        )));
    }
    Ok(t)
}

#[cfg(test)]
#[path = "adaptor_tests.rs"]
mod tests;
