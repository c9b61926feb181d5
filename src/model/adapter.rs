//! The two-step flow sampler's coefficient adaptor.
//!
//! The two-step sampler evaluates the velocity field only at `(x_start, 1)` (giving `v0`) and at
//! `(x_start - 0.7 v0, 0.3)` (giving `v_mid`), and then combines
//! `x = x_start + alpha * v0 + beta * v_mid + bias`. With `alpha = -0.7`, `beta = -0.3`, `bias = 0`
//! this is exactly two Euler steps. A small MLP `g_phi(v0)` predicts corrections to those
//! coefficients so that the two-step result tracks the 10-step Euler teacher; it is fitted offline on
//! calibration samples with candle autograd and stored as a small safetensors file.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::optim::{AdamW, Optimizer, ParamsAdamW};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::model::error::{ModelError, Result};

/// Coefficient of `v0` of two plain Euler steps (step at t = 1 of length 0.7).
pub const PLAIN_ALPHA: f32 = -0.7;
/// Coefficient of `v_mid` of two plain Euler steps (step at t = 0.3 of length 0.3).
pub const PLAIN_BETA: f32 = -0.3;

const FC1_WEIGHT: &str = "fc1.weight";
const FC1_BIAS: &str = "fc1.bias";
const FC2_WEIGHT: &str = "fc2.weight";
const FC2_BIAS: &str = "fc2.bias";
const INPUT_SCALE: &str = "input_scale";

/// Coefficients for one request.
#[derive(Debug, Clone)]
pub struct TwoStepCoefficients {
    /// `[D]`, broadcast over the horizon.
    pub alpha: Tensor,
    /// `[D]`, broadcast over the horizon.
    pub beta: Tensor,
    /// `[H, D]`.
    pub bias: Tensor,
}

impl TwoStepCoefficients {
    /// Exactly two Euler steps: alpha = -0.7, beta = -0.3, bias = 0.
    pub fn plain(horizon: usize, action_dim: usize, device: &Device) -> Result<Self> {
        Ok(Self {
            alpha: Tensor::full(PLAIN_ALPHA, action_dim, device)?,
            beta: Tensor::full(PLAIN_BETA, action_dim, device)?,
            bias: Tensor::zeros((horizon, action_dim), DType::F32, device)?,
        })
    }

    /// `x_start + alpha * v0 + beta * v_mid + bias`, all `[H, D]`.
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
        // Same association order as the batched training path, so fitted losses carry over.
        let x = (x_start + v0.broadcast_mul(&self.alpha)?)?;
        let x = (x + v_mid.broadcast_mul(&self.beta)?)?;
        Ok((x + &self.bias)?)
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
    /// `[hidden, H*D]`
    fc1_w: Tensor,
    /// `[hidden]`
    fc1_b: Tensor,
    /// `[2D + H*D, hidden]`
    fc2_w: Tensor,
    /// `[2D + H*D]`
    fc2_b: Tensor,
    /// Multiplies the input so that tanh works in its linear range (about 1 / RMS of v0).
    input_scale: f32,
}

/// Output width of the MLP: delta_alpha, delta_beta, bias.
fn out_dim(horizon: usize, action_dim: usize) -> usize {
    2 * action_dim + horizon * action_dim
}

/// Batched MLP: `x` is `[N, H*D]`, already scaled; returns `[N, 2D + H*D]`.
fn mlp(x: &Tensor, w1: &Tensor, b1: &Tensor, w2: &Tensor, b2: &Tensor) -> Result<Tensor> {
    let h = x.matmul(&w1.t()?)?.broadcast_add(b1)?.tanh()?;
    Ok(h.matmul(&w2.t()?)?.broadcast_add(b2)?)
}

/// Splits the MLP output `[N, 2D + H*D]` into alpha `[N, D]`, beta `[N, D]`, bias `[N, H, D]`.
/// Adding the plain constants to exact zeros keeps them exact for an unfitted adaptor.
fn split_out(out: &Tensor, horizon: usize, action_dim: usize) -> Result<(Tensor, Tensor, Tensor)> {
    let n = out.dim(0)?;
    let alpha = out
        .narrow(1, 0, action_dim)?
        .affine(1.0, PLAIN_ALPHA as f64)?;
    let beta = out
        .narrow(1, action_dim, action_dim)?
        .affine(1.0, PLAIN_BETA as f64)?;
    let bias = out
        .narrow(1, 2 * action_dim, horizon * action_dim)?
        .reshape((n, horizon, action_dim))?;
    Ok((alpha, beta, bias))
}

impl Adaptor {
    /// W1 is seeded N(0, 1/(H*D)) so the pre-activations of a unit-RMS input have about unit
    /// variance; b1, W2, b2 are zero.
    pub fn new_unfitted(
        horizon: usize,
        action_dim: usize,
        hidden: usize,
        seed: u64,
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
            fc1_w: Tensor::from_vec(w1, (hidden, n_in), device)?,
            fc1_b: Tensor::zeros(hidden, DType::F32, device)?,
            fc2_w: Tensor::zeros((m, hidden), DType::F32, device)?,
            fc2_b: Tensor::zeros(m, DType::F32, device)?,
            input_scale: 1.0,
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

    /// Coefficients for one request from its first velocity `v0` (`[H, D]`).
    pub fn coefficients(&self, v0: &Tensor) -> Result<TwoStepCoefficients> {
        let (h, d) = (self.horizon, self.action_dim);
        if v0.dims() != [h, d] {
            return Err(ModelError::Config(format!(
                "adaptor: v0 has shape {:?}, expected [{h}, {d}]",
                v0.dims()
            )));
        }
        let x = v0
            .to_dtype(DType::F32)?
            .reshape((1, h * d))?
            .affine(self.input_scale as f64, 0.0)?;
        let out = mlp(&x, &self.fc1_w, &self.fc1_b, &self.fc2_w, &self.fc2_b)?;
        let (alpha, beta, bias) = split_out(&out, h, d)?;
        Ok(TwoStepCoefficients {
            alpha: alpha.squeeze(0)?,
            beta: beta.squeeze(0)?,
            bias: bias.squeeze(0)?,
        })
    }

    /// Writes the adaptor as safetensors (names `fc1.weight`, `fc1.bias`, `fc2.weight`,
    /// `fc2.bias`, `input_scale`).
    pub fn save(&self, path: &Path) -> Result<()> {
        let device = self.fc1_w.device();
        let tensors: HashMap<&str, Tensor> = HashMap::from([
            (FC1_WEIGHT, self.fc1_w.clone()),
            (FC1_BIAS, self.fc1_b.clone()),
            (FC2_WEIGHT, self.fc2_w.clone()),
            (FC2_BIAS, self.fc2_b.clone()),
            (INPUT_SCALE, Tensor::new(&[self.input_scale], device)?),
        ]);
        candle_core::safetensors::save(&tensors, path).map_err(|e| ModelError::io(path, e))
    }

    /// Loads an adaptor and checks it against the model's horizon and action dim; the hidden width
    /// is taken from `fc1.weight`. Errors name the offending tensor.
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
        let hidden = fc1_w.dims().first().copied().unwrap_or(0);
        if fc1_w.rank() != 2 || fc1_w.dim(1)? != n_in || hidden == 0 {
            return Err(ModelError::TensorShape {
                name: FC1_WEIGHT.into(),
                expected: vec![hidden.max(1), n_in],
                actual: fc1_w.dims().to_vec(),
            });
        }
        let mut take = |name: &str, expected: Vec<usize>| -> Result<Tensor> {
            let t = tensors
                .remove(name)
                .ok_or_else(|| ModelError::MissingTensor {
                    name: name.into(),
                    expected: expected.clone(),
                })?;
            if t.dims() != expected.as_slice() {
                return Err(ModelError::TensorShape {
                    name: name.into(),
                    expected,
                    actual: t.dims().to_vec(),
                });
            }
            Ok(t)
        };
        let fc1_b = take(FC1_BIAS, vec![hidden])?;
        let fc2_w = take(FC2_WEIGHT, vec![m, hidden])?;
        let fc2_b = take(FC2_BIAS, vec![m])?;
        let scale = take(INPUT_SCALE, vec![1])?;

        let fc1_w = finite_f32(path, FC1_WEIGHT, fc1_w)?;
        let fc1_b = finite_f32(path, FC1_BIAS, fc1_b)?;
        let fc2_w = finite_f32(path, FC2_WEIGHT, fc2_w)?;
        let fc2_b = finite_f32(path, FC2_BIAS, fc2_b)?;
        let input_scale = scale.to_dtype(DType::F32)?.to_vec1::<f32>()?[0];
        if !(input_scale.is_finite() && input_scale > 0.0) {
            return Err(ModelError::Config(format!(
                "adaptor {}: `{INPUT_SCALE}` must be positive and finite, got {input_scale}",
                path.display()
            )));
        }
        Ok(Self {
            horizon,
            action_dim,
            hidden,
            fc1_w,
            fc1_b,
            fc2_w,
            fc2_b,
            input_scale,
        })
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

/// One calibration sample; all `[H, D]` f32. `target` is the 10-step teacher's result from the
/// same `x_start` noise.
#[derive(Debug, Clone)]
pub struct CalibrationSample {
    pub x_start: Tensor,
    pub v0: Tensor,
    pub v_mid: Tensor,
    pub target: Tensor,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    pub hidden: usize,
    pub epochs: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    pub seed: u64,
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
        }
    }
}

/// Stacks one field of every sample into `[N, H, D]` f32, checking shapes.
fn stack_field(
    samples: &[CalibrationSample],
    name: &str,
    field: impl Fn(&CalibrationSample) -> &Tensor,
    dims: &[usize],
) -> Result<Tensor> {
    let mut parts = Vec::with_capacity(samples.len());
    for (i, s) in samples.iter().enumerate() {
        let t = field(s);
        if t.dims() != dims {
            return Err(ModelError::Config(format!(
                "calibration sample {i}: {name} has shape {:?}, expected {dims:?}",
                t.dims()
            )));
        }
        parts.push(t.to_dtype(DType::F32)?);
    }
    Ok(Tensor::stack(&parts, 0)?)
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
    let device = first.x_start.device().clone();
    let mut adaptor = Adaptor::new_unfitted(horizon, action_dim, opts.hidden, opts.seed, &device)?;
    let n = samples.len();

    let x_start = stack_field(samples, "x_start", |s| &s.x_start, &dims)?;
    let v0 = stack_field(samples, "v0", |s| &s.v0, &dims)?;
    let v_mid = stack_field(samples, "v_mid", |s| &s.v_mid, &dims)?;
    let target = stack_field(samples, "target", |s| &s.target, &dims)?;

    // Normalise the input to unit RMS so tanh starts in its linear range whatever the velocity
    // scale of the policy; fall back to 1 for degenerate (all-zero or non-finite) data.
    let rms = v0.sqr()?.mean_all()?.to_scalar::<f32>()?.sqrt();
    adaptor.input_scale = if rms.is_finite() && rms > 0.0 {
        1.0 / rms
    } else {
        1.0
    };
    let input = v0
        .reshape((n, horizon * action_dim))?
        .affine(adaptor.input_scale as f64, 0.0)?;

    // Fresh copies so the optimiser's in-place updates never alias the adaptor's tensors.
    let vars = [
        &adaptor.fc1_w,
        &adaptor.fc1_b,
        &adaptor.fc2_w,
        &adaptor.fc2_b,
    ]
    .into_iter()
    .map(|t| Ok(Var::from_tensor(&t.copy()?)?))
    .collect::<Result<Vec<Var>>>()?;
    let params = ParamsAdamW {
        lr: opts.learning_rate,
        weight_decay: opts.weight_decay,
        ..ParamsAdamW::default()
    };
    let mut opt = AdamW::new(vars.clone(), params)?;

    let mut best_loss = f32::INFINITY;
    for epoch in 0..=opts.epochs {
        let out = mlp(
            &input,
            vars[0].as_tensor(),
            vars[1].as_tensor(),
            vars[2].as_tensor(),
            vars[3].as_tensor(),
        )?;
        let (alpha, beta, bias) = split_out(&out, horizon, action_dim)?;
        let pred = (&x_start + v0.broadcast_mul(&alpha.unsqueeze(1)?)?)?;
        let pred = (pred + v_mid.broadcast_mul(&beta.unsqueeze(1)?)?)?;
        let pred = (pred + bias)?;
        let loss = (pred - &target)?.sqr()?.mean_all()?;
        let loss_value = loss.to_scalar::<f32>()?;
        progress(epoch, loss_value);
        if !loss_value.is_finite() {
            break;
        }
        if loss_value < best_loss {
            best_loss = loss_value;
            // `copy` takes the values out of the vars, which the next step overwrites in place.
            adaptor.fc1_w = vars[0].as_tensor().copy()?;
            adaptor.fc1_b = vars[1].as_tensor().copy()?;
            adaptor.fc2_w = vars[2].as_tensor().copy()?;
            adaptor.fc2_b = vars[3].as_tensor().copy()?;
        }
        if epoch < opts.epochs {
            opt.backward_step(&loss)?;
        }
    }
    Ok(adaptor)
}

/// `||a - b|| / ||b||` over all elements, as f32; 0 when both are zero, infinity when only `b` is.
/// Sums are taken in f64 so large actions cannot overflow the squares.
pub fn relative_l2(a: &Tensor, b: &Tensor) -> Result<f32> {
    if a.dims() != b.dims() {
        return Err(ModelError::Config(format!(
            "relative_l2: shapes {:?} and {:?} differ",
            a.dims(),
            b.dims()
        )));
    }
    let a = a.to_dtype(DType::F64)?;
    let b = b.to_dtype(DType::F64)?;
    let num = (&a - &b)?.sqr()?.sum_all()?.to_scalar::<f64>()?.sqrt();
    let den = b.sqr()?.sum_all()?.to_scalar::<f64>()?.sqrt();
    Ok(if den > 0.0 {
        (num / den) as f32
    } else if num == 0.0 {
        0.0
    } else {
        f32::INFINITY
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: usize = 8;
    const D: usize = 4;

    fn randn(rng: &mut ChaCha8Rng, shape: (usize, usize), mean: f32, std: f32) -> Tensor {
        let normal = Normal::new(mean, std).unwrap();
        let v: Vec<f32> = (0..shape.0 * shape.1).map(|_| normal.sample(rng)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn flat(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    #[test]
    fn unfitted_adaptor_gives_plain_coefficients_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let adaptor = Adaptor::new_unfitted(H, D, 16, 7, &Device::Cpu).unwrap();
        let v0 = randn(&mut rng, (H, D), 0.3, 2.0);
        let c = adaptor.coefficients(&v0).unwrap();
        assert_eq!(c.alpha.dims(), [D]);
        assert_eq!(c.bias.dims(), [H, D]);
        assert!(flat(&c.alpha).iter().all(|&a| a == PLAIN_ALPHA));
        assert!(flat(&c.beta).iter().all(|&b| b == PLAIN_BETA));
        assert!(flat(&c.bias).iter().all(|&b| b == 0.0));
    }

    #[test]
    fn plain_combine_is_two_euler_steps() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (x, v0, vm) = (
            randn(&mut rng, (H, D), 0.0, 1.0),
            randn(&mut rng, (H, D), 0.0, 1.0),
            randn(&mut rng, (H, D), 0.0, 1.0),
        );
        let c = TwoStepCoefficients::plain(H, D, &Device::Cpu).unwrap();
        let got = flat(&c.combine(&x, &v0, &vm).unwrap());
        let (xs, v0s, vms) = (flat(&x), flat(&v0), flat(&vm));
        for i in 0..H * D {
            assert_eq!(got[i], xs[i] - 0.7 * v0s[i] - 0.3 * vms[i], "element {i}");
        }
        // A wrong shape is refused rather than broadcast.
        let bad = Tensor::zeros((H, D + 1), DType::F32, &Device::Cpu).unwrap();
        assert!(c.combine(&bad, &v0, &vm).is_err());
    }

    #[test]
    fn save_load_round_trips_bit_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut a = Adaptor::new_unfitted(H, D, 12, 5, &Device::Cpu).unwrap();
        // Non-trivial second layer so the round trip covers every tensor.
        a.fc2_w = randn(&mut rng, (out_dim(H, D), 12), 0.0, 0.1);
        a.fc2_b = randn(&mut rng, (1, out_dim(H, D)), 0.0, 0.1)
            .squeeze(0)
            .unwrap();
        a.fc1_b = randn(&mut rng, (1, 12), 0.0, 0.1).squeeze(0).unwrap();
        a.input_scale = 0.37;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adaptor.safetensors");
        a.save(&path).unwrap();
        let b = Adaptor::load(&path, H, D, &Device::Cpu).unwrap();
        assert_eq!((b.horizon(), b.action_dim(), b.hidden()), (H, D, 12));
        assert_eq!(a.input_scale.to_bits(), b.input_scale.to_bits());
        for (x, y) in [
            (&a.fc1_w, &b.fc1_w),
            (&a.fc1_b, &b.fc1_b),
            (&a.fc2_w, &b.fc2_w),
            (&a.fc2_b, &b.fc2_b),
        ] {
            let bits = |t: &Tensor| flat(t).iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(x), bits(y));
        }
        let v0 = randn(&mut rng, (H, D), 0.0, 1.0);
        let (ca, cb) = (a.coefficients(&v0).unwrap(), b.coefficients(&v0).unwrap());
        assert_eq!(flat(&ca.bias), flat(&cb.bias));
        assert_eq!(flat(&ca.alpha), flat(&cb.alpha));
    }

    fn write_tensors(path: &Path, drop: &str, fc1_in: usize) {
        let dev = Device::Cpu;
        let hidden = 6;
        let m = out_dim(H, D);
        let mut t: HashMap<&str, Tensor> = HashMap::from([
            (
                FC1_WEIGHT,
                Tensor::zeros((hidden, fc1_in), DType::F32, &dev).unwrap(),
            ),
            (FC1_BIAS, Tensor::zeros(hidden, DType::F32, &dev).unwrap()),
            (
                FC2_WEIGHT,
                Tensor::zeros((m, hidden), DType::F32, &dev).unwrap(),
            ),
            (FC2_BIAS, Tensor::zeros(m, DType::F32, &dev).unwrap()),
            (INPUT_SCALE, Tensor::new(&[1f32], &dev).unwrap()),
        ]);
        t.remove(drop);
        candle_core::safetensors::save(&t, path).unwrap();
    }

    #[test]
    fn load_rejects_bad_files_naming_the_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.safetensors");

        // fc1 built for another horizon: H*D of the model is 32, the file says 40.
        write_tensors(&path, "", H * D + D * 2);
        match Adaptor::load(&path, H, D, &Device::Cpu) {
            Err(ModelError::TensorShape {
                name,
                expected,
                actual,
            }) => {
                assert_eq!(name, FC1_WEIGHT);
                assert_eq!(expected, vec![6, H * D]);
                assert_eq!(actual, vec![6, H * D + 2 * D]);
            }
            other => panic!("expected a shape error, got {other:?}"),
        }

        write_tensors(&path, FC2_BIAS, H * D);
        match Adaptor::load(&path, H, D, &Device::Cpu) {
            Err(e @ ModelError::MissingTensor { .. }) => assert!(e.to_string().contains(FC2_BIAS)),
            other => panic!("expected a missing tensor error, got {other:?}"),
        }

        // A well-formed file loads; a missing file is an I/O error naming the path.
        write_tensors(&path, "", H * D);
        assert_eq!(
            Adaptor::load(&path, H, D, &Device::Cpu).unwrap().hidden(),
            6
        );
        let missing = dir.path().join("nope.safetensors");
        assert!(matches!(
            Adaptor::load(&missing, H, D, &Device::Cpu),
            Err(ModelError::Io { .. })
        ));
    }

    /// Target = x_start + a*v0 + c*v_mid + b_true with a depending on mean(v0) and per-dim offsets.
    fn synthetic_samples(rng: &mut ChaCha8Rng, n: usize) -> Vec<CalibrationSample> {
        let dev = Device::Cpu;
        let off_a = Tensor::new(&[0.10f32, -0.05, 0.15, 0.0], &dev).unwrap();
        let off_c = Tensor::new(&[-0.10f32, 0.05, 0.0, 0.12], &dev).unwrap();
        let b_true = {
            let v: Vec<f32> = (0..H * D).map(|i| 0.2 * ((i as f32) * 0.7).sin()).collect();
            Tensor::from_vec(v, (H, D), &dev).unwrap()
        };
        let shift = Normal::new(0.0f32, 1.0).unwrap();
        (0..n)
            .map(|_| {
                let x_start = randn(rng, (H, D), 0.0, 1.0);
                let mean = shift.sample(rng);
                let v0 = randn(rng, (H, D), mean, 1.0);
                let v_mid = (&v0 * 0.8).unwrap() + randn(rng, (H, D), 0.0, 0.5);
                let v_mid = v_mid.unwrap();
                let m = v0.mean_all().unwrap().to_scalar::<f32>().unwrap();
                let a = off_a.affine(1.0, (-0.7 + 0.2 * m) as f64).unwrap();
                let c = off_c.affine(1.0, -0.3).unwrap();
                let target = TwoStepCoefficients {
                    alpha: a,
                    beta: c,
                    bias: b_true.clone(),
                }
                .combine(&x_start, &v0, &v_mid)
                .unwrap();
                CalibrationSample {
                    x_start,
                    v0,
                    v_mid,
                    target,
                }
            })
            .collect()
    }

    fn mean_error(
        samples: &[CalibrationSample],
        coeffs: impl Fn(&Tensor) -> TwoStepCoefficients,
    ) -> f32 {
        let total: f32 = samples
            .iter()
            .map(|s| {
                let x2 = coeffs(&s.v0).combine(&s.x_start, &s.v0, &s.v_mid).unwrap();
                relative_l2(&x2, &s.target).unwrap()
            })
            .sum();
        total / samples.len() as f32
    }

    #[test]
    fn fit_beats_plain_on_held_out_samples() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let train = synthetic_samples(&mut rng, 64);
        let test = synthetic_samples(&mut rng, 32);
        // The defaults themselves, so a change to them that breaks fitting shows up here.
        let opts = FitOptions::default();
        let mut losses = Vec::new();
        let adaptor = fit(&train, &opts, |e, l| losses.push((e, l))).unwrap();
        assert_eq!(losses.len(), opts.epochs + 1);
        assert_eq!(losses[0].0, 0);
        assert!(adaptor.input_scale() > 0.0 && adaptor.input_scale() < 1.0);

        let plain = mean_error(&test, |_| {
            TwoStepCoefficients::plain(H, D, &Device::Cpu).unwrap()
        });
        let fitted = mean_error(&test, |v0| adaptor.coefficients(v0).unwrap());
        eprintln!("held-out relative L2: plain {plain:.4}, fitted {fitted:.4}");
        assert!(fitted < 0.5 * plain, "fitted {fitted} vs plain {plain}");
    }

    #[test]
    fn fit_with_zero_epochs_is_unfitted_and_never_worse() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let train = synthetic_samples(&mut rng, 8);
        let opts = FitOptions {
            hidden: 8,
            epochs: 0,
            ..FitOptions::default()
        };
        let a = fit(&train, &opts, |_, _| {}).unwrap();
        let c = a.coefficients(&train[0].v0).unwrap();
        assert!(flat(&c.bias).iter().all(|&b| b == 0.0));
        // Absurd learning rate: the best-seen rule must still return something no worse than plain.
        let wild = FitOptions {
            hidden: 8,
            epochs: 20,
            learning_rate: 1e3,
            ..FitOptions::default()
        };
        let mut first = None;
        let a = fit(&train, &wild, |e, l| {
            if e == 0 {
                first = Some(l)
            }
        })
        .unwrap();
        let plain = mean_error(&train, |_| {
            TwoStepCoefficients::plain(H, D, &Device::Cpu).unwrap()
        });
        let fitted = mean_error(&train, |v0| a.coefficients(v0).unwrap());
        assert!(first.unwrap().is_finite());
        assert!(fitted <= plain * 1.0001, "fitted {fitted} vs plain {plain}");
        assert!(fit(&[], &opts, |_, _| {}).is_err());
    }

    #[test]
    fn relative_l2_basic_values() {
        let dev = Device::Cpu;
        let b = Tensor::new(&[3f32, 4.0], &dev).unwrap();
        let a = Tensor::new(&[3f32, 4.0 + 0.5], &dev).unwrap();
        assert!((relative_l2(&a, &b).unwrap() - 0.1).abs() < 1e-6);
        assert_eq!(relative_l2(&b, &b).unwrap(), 0.0);
        let z = Tensor::zeros(2, DType::F32, &dev).unwrap();
        assert_eq!(relative_l2(&z, &z).unwrap(), 0.0);
        assert!((relative_l2(&z, &b).unwrap() - 1.0).abs() < 1e-6);
        assert!(relative_l2(&b, &z).unwrap().is_infinite());
        assert!(relative_l2(&b, &Tensor::zeros(3, DType::F32, &dev).unwrap()).is_err());
    }
}
