//! A differentiable route through the model's stages, for a backward pass (the
//! vector-Jacobian product of real-time chunking's guidance).
//!
//! The fast kernels of this folder write their outputs into fresh buffers, so candle's
//! autograd cannot see through them, and some of candle's own ops behind the generic
//! path (`candle_nn::ops::rms_norm`, `softmax_last_dim`, `layer_norm`,
//! `rotary_emb::rope`) are custom ops without a backward. A forward run with
//! `Compute::Traced` takes the composed candle ops here instead, so it records a graph
//! `backward()` can walk. The route is an argument like any other: a traced forward on
//! one request changes nothing for another running beside it.
//!
//! Each function computes what the corresponding kernel does, up to summation order, in
//! the same dtypes (norms and softmax in f32).

use candle_core::{DType, Result, Tensor, Var, D};

use crate::model::kernels::path::Compute;

/// A function's output with the graph back to its input, for vector-Jacobian products.
pub struct Traced {
    input: Var,
    output: Tensor,
}

impl Traced {
    /// Runs `f` on a tracked copy of `x`, handing it the traced route to run its stages on.
    pub fn run<E: From<candle_core::Error>>(
        x: &Tensor,
        f: impl FnOnce(Compute, &Tensor) -> std::result::Result<Tensor, E>,
    ) -> std::result::Result<Traced, E> {
        let input = Var::from_tensor(&x.detach())?;
        let output = f(Compute::Traced, input.as_tensor())?;
        Ok(Traced { input, output })
    }

    /// f(x), without its graph.
    pub fn value(&self) -> Tensor {
        self.output.detach()
    }

    /// uᵀ ∂f/∂x for a cotangent `u` shaped as f(x): the gradient of <u, f(x)> (u held
    /// constant) with respect to x; zeros where f does not depend on x.
    pub fn vjp(&self, u: &Tensor) -> Result<Tensor> {
        let grads = (&self.output * u.detach())?.sum_all()?.backward()?;
        match grads.get(self.input.as_tensor()) {
            Some(g) => Ok(g.clone()),
            None => self.input.as_tensor().zeros_like(),
        }
    }
}

/// `x / sqrt(mean(x^2) + eps) * scale (+ shift)` over the last dimension.
/// In f32 whatever x's dtype, as the normal path computes norms.
pub fn rms_norm(x: &Tensor, scale: &Tensor, shift: Option<&Tensor>, eps: f32) -> Result<Tensor> {
    let (dt, x) = (x.dtype(), x.to_dtype(DType::F32)?);
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    let inv = (ms + eps as f64)?.sqrt()?.recip()?;
    let y = x
        .broadcast_mul(&inv)?
        .broadcast_mul(&scale.to_dtype(DType::F32)?)?;
    match shift {
        Some(s) => y.broadcast_add(&s.to_dtype(DType::F32)?)?,
        None => y,
    }
    .to_dtype(dt)
}

/// `(x - mean) / sqrt(var + eps) * w + b` over the last dimension.
/// In f32 whatever x's dtype, as the normal path computes norms.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    let (dt, x) = (x.dtype(), x.to_dtype(DType::F32)?);
    let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    let inv = (var + eps as f64)?.sqrt()?.recip()?;
    centred
        .broadcast_mul(&inv)?
        .broadcast_mul(&w.to_dtype(DType::F32)?)?
        .broadcast_add(&b.to_dtype(DType::F32)?)?
        .to_dtype(dt)
}

/// Softmax over the last dimension. The row maximum is subtracted as a constant
/// (softmax does not depend on it, so its gradient is zero anyway).
/// In f32 whatever x's dtype.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    let (dt, x) = (x.dtype(), x.to_dtype(DType::F32)?);
    let max = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&max)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)?.to_dtype(dt)
}

/// Rotate-half RoPE of `x` [.., t, hd] at `cos`, `sin` [t, hd / 2]: dimension i pairs
/// with i + hd / 2.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let (cos, sin) = (&cos.to_dtype(x.dtype())?, &sin.to_dtype(x.dtype())?);
    let half = x.dim(D::Minus1)? / 2;
    let x1 = x.narrow(D::Minus1, 0, half)?;
    let x2 = x.narrow(D::Minus1, half, half)?;
    let o1 = (x1.broadcast_mul(cos)? - x2.broadcast_mul(sin)?)?;
    let o2 = (x2.broadcast_mul(cos)? + x1.broadcast_mul(sin)?)?;
    Tensor::cat(&[o1, o2], D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernels::elementwise;
    use crate::model::test_util::max_abs_diff;
    use candle_core::Device;

    #[test]
    fn composed_ops_match_the_kernels_and_carry_gradients() {
        let dev = Device::Cpu;
        let x = Var::randn(0f32, 1.0, (6, 40), &dev).unwrap();
        let scale = Tensor::randn(1f32, 0.1, 40, &dev).unwrap();
        let shift = Tensor::randn(0f32, 0.1, 40, &dev).unwrap();
        let (fast, traced) = (Compute::default(), Compute::Traced);
        let want = elementwise::rms_norm(fast, &x, &scale, Some(&shift), 1e-6).unwrap();
        let want_ln = elementwise::layer_norm(fast, &x, &scale, &shift, 1e-6).unwrap();
        let want_sm = elementwise::softmax_last_dim(fast, &x).unwrap();
        let got = elementwise::rms_norm(traced, &x, &scale, Some(&shift), 1e-6).unwrap();
        let got_ln = elementwise::layer_norm(traced, &x, &scale, &shift, 1e-6).unwrap();
        let got_sm = elementwise::softmax_last_dim(traced, &x).unwrap();
        assert!(max_abs_diff(&got, &want) < 1e-5);
        assert!(max_abs_diff(&got_ln, &want_ln) < 1e-5);
        assert!(max_abs_diff(&got_sm, &want_sm) < 1e-6);
        for y in [got, got_ln, got_sm] {
            let loss = (y.sqr().unwrap() * 0.5).unwrap().sum_all().unwrap();
            let g = loss.backward().unwrap();
            let dx = g.get(&x).expect("a gradient reaches the input");
            assert!(
                dx.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 0.0
            );
        }
    }
}
