//! Fused element-wise kernels for the CPU hot path.
//!
//! candle's own `gelu` and `softmax` run one scalar `tanh`/`exp` per element on one
//! thread; at the `small` preset that costs more than the ViT's matmuls. These kernels
//! use a vectorisable exp (`fast_exp`), split rows over rayon, and are compiled for
//! AVX2+FMA when the CPU has it (runtime detection, so the binary stays portable). On
//! other devices (CUDA) every function falls back to candle's ops.

use candle_core::{DType, Result, Storage, Tensor, D};
use rayon::prelude::*;

/// sqrt(2 / pi), from the tanh form of GELU.
const GELU_K: f32 = 0.797_884_6;
const GELU_C: f32 = 0.044_715;

/// e^x, relative error below 1e-6 for x in [-87, 88] (inputs are clamped to it); branch-free so the loops vectorise.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // x = n ln2 + r, |r| <= ln2 / 2; ln2 split in two parts keeps r exact.
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    // Degree-6 Taylor/minimax polynomial for e^r on the reduced range.
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67
                    + r * (0.041_666_668 + r * (0.008_333_334 + r * 0.001_388_889)))));
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    p * scale
}

/// gelu (tanh form) = 0.5 x (1 + tanh(u)) = x * sigmoid(2u), u = k (x + c x^3).
#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    let u = GELU_K * (x + GELU_C * x * x * x);
    x / (1.0 + fast_exp(-2.0 * u))
}

macro_rules! with_avx2 {
    ($name:ident, $generic:ident, ($($arg:ident: $ty:ty),*)) => {
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { $generic($($arg),*) }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports the enabled features (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            $generic($($arg),*)
        }
    };
}

#[inline(always)]
fn gelu_row_generic(row: &mut [f32]) {
    for v in row.iter_mut() {
        *v = gelu_one(*v);
    }
}
with_avx2!(gelu_row_dispatch, gelu_row_generic, (row: &mut [f32]));

/// GELU (tanh form) of a slice of rows in place, split over rayon.
pub fn gelu_in_place(values: &mut [f32], width: usize) {
    values
        .par_chunks_mut(width * rows_per_task(width))
        .for_each(gelu_row_dispatch);
}

#[inline(always)]
fn gated_gelu_row_generic(src: &[f32], out: &mut [f32]) {
    let (gate, up) = src.split_at(out.len());
    for ((o, g), u) in out.iter_mut().zip(gate).zip(up) {
        *o = gelu_one(*g) * *u;
    }
}
with_avx2!(gated_gelu_row, gated_gelu_row_generic, (src: &[f32], out: &mut [f32]));

#[inline(always)]
fn softmax_row_generic(row: &mut [f32]) {
    // Eight independent lanes for the max and the sum: a single running accumulator is a
    // serial dependency that keeps the compiler from vectorising (no reassociation of f32).
    let mut lanes = [f32::NEG_INFINITY; 8];
    let mut chunks = row.chunks_exact(8);
    for c in &mut chunks {
        for (l, v) in lanes.iter_mut().zip(c) {
            *l = l.max(*v);
        }
    }
    let max = chunks.remainder().iter().fold(
        lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        |m, v| m.max(*v),
    );
    for v in row.iter_mut() {
        *v = fast_exp(*v - max);
    }
    let mut sums = [0f32; 8];
    let mut chunks = row.chunks_exact(8);
    for c in &mut chunks {
        for (s, v) in sums.iter_mut().zip(c) {
            *s += *v;
        }
    }
    let sum: f32 = sums.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>();
    let inv = 1.0 / sum;
    for v in row.iter_mut() {
        *v *= inv;
    }
}
with_avx2!(softmax_row_dispatch, softmax_row_generic, (row: &mut [f32]));

/// Softmax of one row in place.
pub fn softmax_row(row: &mut [f32]) {
    softmax_row_dispatch(row)
}

/// Rows per rayon task: enough work per task to amortise the scheduling.
fn rows_per_task(row_len: usize) -> usize {
    (16_384 / row_len.max(1)).max(1)
}

/// Runs `f` on the f32 values of a contiguous CPU tensor, or None where candle's ops
/// must be used.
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

/// Gemma's gated MLP activation: input rows are `[gate | up]`, output `gelu(gate) * up`.
pub fn gated_gelu(gate_up: &Tensor) -> Result<Tensor> {
    let gate_up = &gate_up.contiguous()?;
    let two = gate_up.dim(D::Minus1)?;
    let half = two / 2;
    let mut dims = gate_up.dims().to_vec();
    *dims.last_mut().unwrap() = half;
    let out = with_cpu_slice(gate_up, |v| {
        let rows = v.len() / two;
        let mut out = vec![0f32; rows * half];
        let per = rows_per_task(two);
        out.par_chunks_mut(half * per)
            .zip(v.par_chunks(two * per))
            .for_each(|(o, s)| {
                o.chunks_mut(half)
                    .zip(s.chunks(two))
                    .for_each(|(o, s)| gated_gelu_row(s, o))
            });
        out
    });
    if let Some(out) = out {
        return Tensor::from_vec(out, dims, gate_up.device());
    }
    let gate = gate_up.narrow(D::Minus1, 0, half)?;
    let up = gate_up.narrow(D::Minus1, half, half)?;
    gate.gelu()?.mul(&up)
}

/// Softmax over the last dimension.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    let x = &x.contiguous()?;
    let width = x.dim(D::Minus1)?;
    if let Some(mut v) = cpu_values(x) {
        v.par_chunks_mut(width * rows_per_task(width))
            .for_each(|rows| rows.chunks_mut(width).for_each(softmax_row_dispatch));
        return Tensor::from_vec(v, x.shape(), x.device());
    }
    candle_nn::ops::softmax_last_dim(x)
}

/// `dst` with the rows `rows` (u32 indices into dim 0 of a 2-D tensor) replaced by `src`.
pub fn scatter_rows(dst: &Tensor, rows: &Tensor, src: &Tensor) -> Result<Tensor> {
    let (dst, src) = (&dst.contiguous()?, &src.contiguous()?);
    let width = dst.dim(1)?;
    if let Some(mut d) = cpu_values(dst) {
        let idx: Vec<u32> = rows.to_vec1()?;
        let written = with_cpu_slice(src, |s| {
            for (r, chunk) in idx.iter().zip(s.chunks(width)) {
                let r = *r as usize;
                d[r * width..(r + 1) * width].copy_from_slice(chunk);
            }
        });
        if written.is_some() {
            return Tensor::from_vec(d, dst.shape(), dst.device());
        }
    }
    let index = rows.unsqueeze(1)?.broadcast_as(src.shape())?.contiguous()?;
    dst.scatter(&index, src, 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn gelu_ref(x: f32) -> f32 {
        0.5 * x * (1.0 + (GELU_K * (x + GELU_C * x * x * x)).tanh())
    }

    #[test]
    fn fast_exp_matches_std_across_range() {
        let mut x = -80.0f32;
        while x < 80.0 {
            let (a, b) = (fast_exp(x), x.exp());
            assert!(((a - b) / b).abs() < 2e-6, "exp({x}) = {a} vs {b}");
            x += 0.173;
        }
        assert!(fast_exp(-1000.0) < 1e-37);
        assert!(fast_exp(1000.0).is_finite());
    }

    #[test]
    fn gelu_matches_closed_form() {
        let mut xs: Vec<f32> = (0..600).map(|i| (i as f32 - 300.0) * 0.037).collect();
        let want: Vec<f32> = xs.iter().map(|&x| gelu_ref(x)).collect();
        gelu_in_place(&mut xs, 6);
        for (y, w) in xs.iter().zip(&want) {
            assert!((w - y).abs() < 1e-5 * (1.0 + w.abs()), "{y} vs {w}");
        }
        // Large negative inputs give 0, not NaN.
        let mut big = vec![-1e4f32, 1e4];
        gelu_in_place(&mut big, 2);
        assert!(big[0].abs() < 1e-30 && big[1] == 1e4);
    }

    #[test]
    fn gated_gelu_and_softmax_match_candle() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 2.0, (7, 3, 10), &dev).unwrap();
        let ours = gated_gelu(&x).unwrap();
        let gate = x.narrow(2, 0, 5).unwrap();
        let up = x.narrow(2, 5, 5).unwrap();
        let want = gate.gelu().unwrap().mul(&up).unwrap();
        let diff = (ours - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-5, "{diff}");

        let s = Tensor::randn(0f32, 5.0, (4, 9, 33), &dev).unwrap();
        let diff = (softmax_last_dim(&s).unwrap() - candle_nn::ops::softmax_last_dim(&s).unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-6, "{diff}");
    }

    #[test]
    fn scatter_rows_replaces_only_the_given_rows() {
        let dev = Device::Cpu;
        let dst = Tensor::zeros((4, 2), DType::F32, &dev).unwrap();
        let src = Tensor::new(&[[1f32, 2.], [3., 4.]], &dev).unwrap();
        let rows = Tensor::new(&[3u32, 1], &dev).unwrap();
        let out: Vec<Vec<f32>> = scatter_rows(&dst, &rows, &src).unwrap().to_vec2().unwrap();
        assert_eq!(
            out,
            vec![vec![0., 0.], vec![3., 4.], vec![0., 0.], vec![1., 2.]]
        );
    }

    #[test]
    fn strided_inputs_are_made_contiguous() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (6, 4), &dev).unwrap().t().unwrap();
        let want = candle_nn::ops::softmax_last_dim(&x.contiguous().unwrap()).unwrap();
        let got = softmax_last_dim(&x).unwrap();
        let diff = (got - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-6);
    }
}
