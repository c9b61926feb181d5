//! Fused element-wise kernels for the CPU hot path: exp, softmax, GELU, gated SiLU,
//! LayerNorm and RMSNorm.
//!
//! candle's own `gelu` runs one scalar `tanh` per element on one thread, and its softmax
//! one scalar `exp` per element (rows split over rayon); at the `small` preset that cost
//! more than the ViT's matmuls. Each kernel here
//! is written once over `pulp`'s `Simd` trait and runs on AVX-512, AVX2 + FMA or scalar
//! code (`rows.rs`); the public functions run the variant their `Compute` names and split
//! rows over rayon. Every kernel handles any length: the
//! last `len % lanes` values run through the scalar variant of the same code. On other
//! devices (CUDA) every function falls back to candle's ops.

use candle_core::{DType, Result, Storage, Tensor, D};
use rayon::prelude::*;

use crate::model::kernels::autodiff;
use crate::model::kernels::path::Compute;
use crate::model::kernels::rows::{
    gated_gelu_slice, gated_silu_slice, layer_norm_rows_with, rms_norm_rows_with, rows_per_task,
    softmax_rows_with, Work,
};

/// Runs `f` on the f32 values of a contiguous CPU tensor, or None where the tensor is not
/// f32 on the CPU. The callers run it only under `Compute::Fast`.
fn with_cpu_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    if t.dtype() != DType::F32 {
        return None;
    }
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        return None;
    };
    let (start, end) = layout.contiguous_offsets()?;
    cpu.as_slice::<f32>().ok().map(|s| f(&s[start..end]))
}

/// A CPU f32 copy of a contiguous tensor, to be written in place as the output.
fn cpu_values(t: &Tensor) -> Option<Vec<f32>> {
    with_cpu_slice(t, <[f32]>::to_vec)
}

/// A gated MLP's activation of the gate: Gemma's tanh GELU or Llama's SiLU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GateAct {
    Gelu,
    Silu,
}

impl GateAct {
    /// `out = act(gate) * up` over f32 rows, on the fast kernels at `isa`.
    pub fn slice(
        self,
        isa: crate::model::kernels::isa::Isa,
        gate: &[f32],
        up: &[f32],
        out: &mut [f32],
    ) {
        match self {
            GateAct::Gelu => gated_gelu_slice(isa, gate, up, out),
            GateAct::Silu => gated_silu_slice(isa, gate, up, out),
        }
    }
}

/// Gemma's gated MLP activation: input rows are `[gate | up]`, output `gelu(gate) * up`.
pub fn gated_gelu(c: Compute, gate_up: &Tensor) -> Result<Tensor> {
    gated(c, gate_up, GateAct::Gelu)
}

/// A gated MLP's activation: input rows are `[gate | up]`, output `act(gate) * up`.
pub fn gated(c: Compute, gate_up: &Tensor, act: GateAct) -> Result<Tensor> {
    let gate_up = &gate_up.contiguous()?;
    let two = gate_up.dim(D::Minus1)?;
    let half = two / 2;
    let mut dims = gate_up.dims().to_vec();
    *dims.last_mut().unwrap() = half;
    let out = c.fast().and_then(|isa| {
        with_cpu_slice(gate_up, |v| {
            let rows = v.len() / two;
            let mut out = vec![0f32; rows * half];
            let per = rows_per_task(rows * half, two, Work::Exp);
            out.par_chunks_mut(half * per)
                .zip(v.par_chunks(two * per))
                .for_each(|(o, s)| {
                    o.chunks_mut(half).zip(s.chunks(two)).for_each(|(o, s)| {
                        let (gate, up) = s.split_at(half);
                        act.slice(isa, gate, up, o)
                    })
                });
            out
        })
    });
    if let Some(out) = out {
        return Tensor::from_vec(out, dims, gate_up.device());
    }
    let gate = gate_up.narrow(D::Minus1, 0, half)?;
    let up = gate_up.narrow(D::Minus1, half, half)?;
    match act {
        GateAct::Gelu => gate.gelu()?.mul(&up),
        GateAct::Silu => gate.silu()?.mul(&up),
    }
}

/// Softmax over the last dimension.
pub fn softmax_last_dim(c: Compute, x: &Tensor) -> Result<Tensor> {
    if c.traced() {
        return autodiff::softmax_last_dim(x);
    }
    let x = &x.contiguous()?;
    let width = x.dim(D::Minus1)?;
    if let (Some(isa), Some(mut v)) = (c.fast(), cpu_values(x)) {
        let per = rows_per_task(v.len(), width, Work::Exp);
        v.par_chunks_mut(width * per)
            .for_each(|rows| softmax_rows_with(isa, rows, width));
        return Tensor::from_vec(v, x.shape(), x.device());
    }
    // In f32 whatever the compute dtype: half-precision exponentials and sums over long
    // rows lose the small probabilities.
    candle_nn::ops::softmax_last_dim(&x.to_dtype(DType::F32)?)?.to_dtype(x.dtype())
}

/// Applies a row kernel `f(input rows, output rows)` over rayon, for a contiguous CPU
/// f32 `x` whose last dimension is `width`; None off that path.
fn map_rows(
    x: &Tensor,
    width: usize,
    f: impl Fn(&[f32], &mut [f32]) + Sync,
) -> Option<Result<Tensor>> {
    if x.dim(D::Minus1).ok()? != width {
        return None;
    }
    with_cpu_slice(x, |v| {
        let mut out = vec![0f32; v.len()];
        let per = width * rows_per_task(v.len(), width, Work::Memory);
        out.par_chunks_mut(per)
            .zip(v.par_chunks(per))
            .for_each(|(o, i)| f(i, o));
        Tensor::from_vec(out, x.shape(), x.device())
    })
}

/// LayerNorm over the last dimension with weight `w` and bias `b`.
pub fn layer_norm(c: Compute, x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    if c.traced() {
        return autodiff::layer_norm(x, w, b, eps);
    }
    let x = &x.contiguous()?;
    let width = w.elem_count();
    if let (Some(isa), Some(wv), Some(bv)) = (c.fast(), cpu_values(w), cpu_values(b)) {
        if let Some(r) = map_rows(x, width, |i, o| {
            layer_norm_rows_with(isa, i, &wv, &bv, eps, o)
        }) {
            return r;
        }
    }
    // Statistics and affine in f32 (the weights are kept f32), the result in x's dtype.
    let f = |t: &Tensor| t.to_dtype(DType::F32);
    candle_nn::ops::layer_norm(&f(x)?, &f(w)?, &f(b)?, eps)?.to_dtype(x.dtype())
}

/// RMSNorm over the last dimension, `x / rms(x) * scale`, plus `shift` when given (the
/// adaRMS form; `scale` is the full multiplier, e.g. Gemma's `1 + w`).
pub fn rms_norm(
    c: Compute,
    x: &Tensor,
    scale: &Tensor,
    shift: Option<&Tensor>,
    eps: f32,
) -> Result<Tensor> {
    if c.traced() {
        return autodiff::rms_norm(x, scale, shift, eps);
    }
    let x = &x.contiguous()?;
    let width = scale.elem_count();
    // Some(None): no shift; None: a shift that is not on the CPU fast path.
    let shift_v = match shift {
        None => Some(None),
        Some(s) => cpu_values(s).map(Some),
    };
    if let (Some(isa), Some(sv), Some(shv)) = (c.fast(), cpu_values(scale), shift_v) {
        let sh = shv.as_deref();
        if let Some(r) = map_rows(x, width, |i, o| rms_norm_rows_with(isa, i, &sv, sh, eps, o)) {
            return r;
        }
    }
    // In f32 as layer_norm, with adaRMS's modulation (computed in the compute dtype)
    // converted to f32 too.
    let f = |t: &Tensor| t.to_dtype(DType::F32);
    let y = candle_nn::ops::rms_norm(&f(x)?, &f(scale)?, eps)?;
    let y = match shift {
        Some(s) => y.broadcast_add(&f(s)?)?,
        None => y,
    };
    y.to_dtype(x.dtype())
}

/// `dst` with the rows `rows` (indices into dim 0 of a 2-D tensor) replaced by `src`.
pub fn scatter_rows(c: Compute, dst: &Tensor, rows: &[u32], src: &Tensor) -> Result<Tensor> {
    scatter_tokens(c, &dst.unsqueeze(0)?, rows, &src.unsqueeze(0)?)?.squeeze(0)
}

/// `dst` [heads, tokens, d] with the tokens `rows` of every head replaced by `src`
/// [heads, rows.len(), d] (the head-major K/V layout of the Gemma stacks).
pub fn scatter_tokens(c: Compute, dst: &Tensor, rows: &[u32], src: &Tensor) -> Result<Tensor> {
    let (heads, tokens, d) = dst.dims3()?;
    if src.dims3()? != (heads, rows.len(), d) {
        candle_core::bail!(
            "scatter_tokens: source {:?} for {} rows of {:?}",
            src.dims(),
            rows.len(),
            dst.dims()
        );
    }
    if let Some(&r) = rows.iter().find(|&&r| r as usize >= tokens) {
        candle_core::bail!("scatter_tokens: row {r} of {tokens}");
    }
    let (dst, src) = (&dst.contiguous()?, &src.contiguous()?);
    if let Some(mut out) = c.fast().and_then(|_| cpu_values(dst)) {
        let written = with_cpu_slice(src, |s| {
            for h in 0..heads {
                for (j, &r) in rows.iter().enumerate() {
                    let at = (h * tokens + r as usize) * d;
                    let from = (h * rows.len() + j) * d;
                    out[at..at + d].copy_from_slice(&s[from..from + d]);
                }
            }
        });
        if written.is_some() {
            return Tensor::from_vec(out, (heads, tokens, d), dst.device());
        }
    }
    let index = Tensor::new(rows, dst.device())?
        .reshape((1, rows.len(), 1))?
        .broadcast_as((heads, rows.len(), d))?
        .contiguous()?;
    dst.scatter(&index, src, 1)
}

#[cfg(test)]
#[path = "elementwise_tests.rs"]
mod tests;
