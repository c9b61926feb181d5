//! The element-wise kernels over f32 rows, each written once over [`Simd`] and compiled
//! for AVX-512, AVX2 + FMA and scalar code (`multiversion!`): exp, GELU (plain and
//! gated), softmax, LayerNorm and RMSNorm. The last `len % lanes` values of a row run
//! through the scalar variant of the same code.

use rayon::prelude::*;

use crate::model::kernels::isa::Isa;
use crate::model::kernels::simd::{multiversion, Scalar, Simd};

/// sqrt(2 / pi), from the tanh form of GELU.
const GELU_K: f32 = 0.797_884_6;
const GELU_C: f32 = 0.044_715;

/// e^x per lane, relative error below 2e-6 for x in [-87, 88] (inputs are clamped to it).
#[inline(always)]
fn exp_v<S: Simd>(s: S, x: S::V) -> S::V {
    let x = s.min(s.max(x, s.splat(-87.0)), s.splat(88.0));
    // x = n ln2 + r, |r| <= ln2 / 2; ln2 split in two parts keeps r exact.
    let n = s.floor(s.mul_add(x, s.splat(std::f32::consts::LOG2_E), s.splat(0.5)));
    let r = s.mul_add(n, s.splat(-0.693_359_4), x);
    let r = s.mul_add(n, s.splat(2.121_944_4e-4), r);
    // Degree-6 Taylor polynomial for e^r on the reduced range, by Horner's rule.
    let mut p = s.splat(0.001_388_889);
    for c in [0.008_333_334, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
        p = s.mul_add(p, r, s.splat(c));
    }
    s.mul(p, s.pow2i(n))
}

/// e^x for one value (the scalar variant of the vector kernel).
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    exp_v(Scalar, x)
}

/// Applies `vector` to the whole vectors of `xs` and `one` to the values left over.
#[inline(always)]
fn map_generic<S: Simd>(
    s: S,
    xs: &mut [f32],
    vector: impl Fn(S::V) -> S::V,
    one: impl Fn(f32) -> f32,
) {
    let (head, tail) = xs.split_at_mut(vector_part::<S>(xs.len()));
    for c in head.chunks_exact_mut(S::LANES) {
        s.store(c, vector(s.load(c)));
    }
    for v in tail {
        *v = one(*v);
    }
}

#[inline(always)]
fn exp_generic<S: Simd>(s: S, xs: &mut [f32]) {
    map_generic(s, xs, |x| exp_v(s, x), fast_exp)
}
multiversion!(
    /// e^x of every value in place.
    pub fn exp_slice = exp_generic(xs: &mut [f32])
);

/// gelu (tanh form) = 0.5 x (1 + tanh(u)) = x * sigmoid(2u), u = k (x + c x^3).
#[inline(always)]
fn gelu_v<S: Simd>(s: S, x: S::V) -> S::V {
    let x3c = s.mul(s.mul(x, x), s.splat(GELU_C));
    let u = s.mul_add(x3c, x, x);
    let e = exp_v(s, s.mul(u, s.splat(-2.0 * GELU_K)));
    s.div(x, s.add(s.splat(1.0), e))
}

/// The length of the part of a `len`-long slice that whole vectors of `S` cover.
#[inline(always)]
fn vector_part<S: Simd>(len: usize) -> usize {
    len - len % S::LANES
}

#[inline(always)]
fn gelu_generic<S: Simd>(s: S, xs: &mut [f32]) {
    map_generic(s, xs, |x| gelu_v(s, x), |x| gelu_v(Scalar, x))
}
multiversion!(
    /// GELU (tanh form) of every value in place.
    pub fn gelu_slice = gelu_generic(xs: &mut [f32])
);

#[inline(always)]
fn gated_gelu_generic<S: Simd>(s: S, gate: &[f32], up: &[f32], out: &mut [f32]) {
    let n = out.len();
    let (gate, up) = (&gate[..n], &up[..n]);
    let main = vector_part::<S>(n);
    for i in (0..main).step_by(S::LANES) {
        let g = gelu_v(s, s.load(&gate[i..]));
        s.store(&mut out[i..], s.mul(g, s.load(&up[i..])));
    }
    for i in main..n {
        out[i] = gelu_v(Scalar, gate[i]) * up[i];
    }
}
multiversion!(
    /// `out = gelu(gate) * up`, element by element (all three of `out`'s length).
    pub fn gated_gelu_slice = gated_gelu_generic(gate: &[f32], up: &[f32], out: &mut [f32])
);

#[inline(always)]
fn sum_generic<S: Simd>(s: S, xs: &[f32]) -> f32 {
    let (head, tail) = xs.split_at(vector_part::<S>(xs.len()));
    let mut acc = s.splat(0.0);
    for c in head.chunks_exact(S::LANES) {
        acc = s.add(acc, s.load(c));
    }
    s.reduce_add(acc) + tail.iter().sum::<f32>()
}

#[inline(always)]
fn softmax_generic<S: Simd>(s: S, row: &mut [f32]) {
    let main = vector_part::<S>(row.len());
    let mut m = s.splat(f32::NEG_INFINITY);
    for c in row[..main].chunks_exact(S::LANES) {
        m = s.max(m, s.load(c));
    }
    let max = row[main..].iter().fold(s.reduce_max(m), |a, &b| a.max(b));
    let (mx, mut acc) = (s.splat(max), s.splat(0.0));
    let (head, tail) = row.split_at_mut(main);
    for c in head.chunks_exact_mut(S::LANES) {
        let e = exp_v(s, s.sub(s.load(c), mx));
        s.store(c, e);
        acc = s.add(acc, e);
    }
    let mut sum = s.reduce_add(acc);
    for v in tail.iter_mut() {
        *v = fast_exp(*v - max);
        sum += *v;
    }
    let inv = 1.0 / sum;
    let vinv = s.splat(inv);
    for c in head.chunks_exact_mut(S::LANES) {
        s.store(c, s.mul(s.load(c), vinv));
    }
    for v in tail {
        *v *= inv;
    }
}

#[inline(always)]
fn softmax_rows_generic<S: Simd>(s: S, rows: &mut [f32], width: usize) {
    for row in rows.chunks_mut(width) {
        softmax_generic(s, row);
    }
}
multiversion!(
    /// Softmax of each `width`-long row of `rows` in place.
    pub fn softmax_rows_with = softmax_rows_generic(rows: &mut [f32], width: usize)
);

#[inline(always)]
fn layer_norm_generic<S: Simd>(s: S, x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    let n = x.len();
    let (w, b, out) = (&w[..n], &b[..n], &mut out[..n]);
    let main = vector_part::<S>(n);
    let mean = sum_generic(s, x) / n as f32;
    // Two passes: the variance of the centred values, not E[x^2] - mean^2.
    let vm = s.splat(mean);
    let mut acc = s.splat(0.0);
    for c in x[..main].chunks_exact(S::LANES) {
        let d = s.sub(s.load(c), vm);
        acc = s.mul_add(d, d, acc);
    }
    let var = x[main..]
        .iter()
        .fold(s.reduce_add(acc), |a, &v| a + (v - mean) * (v - mean))
        / n as f32;
    let inv = 1.0 / (var + eps).sqrt();
    let vinv = s.splat(inv);
    for i in (0..main).step_by(S::LANES) {
        let d = s.mul(s.sub(s.load(&x[i..]), vm), vinv);
        s.store(
            &mut out[i..],
            s.mul_add(d, s.load(&w[i..]), s.load(&b[i..])),
        );
    }
    for i in main..n {
        out[i] = (x[i] - mean) * inv * w[i] + b[i];
    }
}

#[inline(always)]
fn layer_norm_rows_generic<S: Simd>(
    s: S,
    x: &[f32],
    w: &[f32],
    b: &[f32],
    eps: f32,
    out: &mut [f32],
) {
    let width = w.len();
    for (x, o) in x.chunks(width).zip(out.chunks_mut(width)) {
        layer_norm_generic(s, x, w, b, eps, o);
    }
}
multiversion!(
    /// LayerNorm of each row of `x` (rows of `w.len()` values) into `out`:
    /// `(x - mean) / sqrt(var + eps) * w + b`.
    pub fn layer_norm_rows_with = layer_norm_rows_generic(
        x: &[f32],
        w: &[f32],
        b: &[f32],
        eps: f32,
        out: &mut [f32],
    )
);

#[inline(always)]
fn rms_norm_generic<S: Simd>(
    s: S,
    x: &[f32],
    scale: &[f32],
    shift: Option<&[f32]>,
    eps: f32,
    out: &mut [f32],
) {
    let n = x.len();
    let (scale, out) = (&scale[..n], &mut out[..n]);
    let main = vector_part::<S>(n);
    let mut acc = s.splat(0.0);
    for c in x[..main].chunks_exact(S::LANES) {
        let v = s.load(c);
        acc = s.mul_add(v, v, acc);
    }
    let ms = x[main..].iter().fold(s.reduce_add(acc), |a, &v| a + v * v) / n as f32;
    let inv = 1.0 / (ms + eps).sqrt();
    let vinv = s.splat(inv);
    match shift {
        Some(shift) => {
            let shift = &shift[..n];
            for i in (0..main).step_by(S::LANES) {
                let y = s.mul(s.load(&x[i..]), vinv);
                s.store(
                    &mut out[i..],
                    s.mul_add(y, s.load(&scale[i..]), s.load(&shift[i..])),
                );
            }
            for i in main..n {
                out[i] = x[i] * inv * scale[i] + shift[i];
            }
        }
        None => {
            for i in (0..main).step_by(S::LANES) {
                let y = s.mul(s.load(&x[i..]), vinv);
                s.store(&mut out[i..], s.mul(y, s.load(&scale[i..])));
            }
            for i in main..n {
                out[i] = x[i] * inv * scale[i];
            }
        }
    }
}

#[inline(always)]
fn rms_norm_rows_generic<S: Simd>(
    s: S,
    x: &[f32],
    scale: &[f32],
    shift: Option<&[f32]>,
    eps: f32,
    out: &mut [f32],
) {
    let width = scale.len();
    for (x, o) in x.chunks(width).zip(out.chunks_mut(width)) {
        rms_norm_generic(s, x, scale, shift, eps, o);
    }
}
multiversion!(
    /// RMSNorm of each row of `x` (rows of `scale.len()` values) into `out`:
    /// `x / sqrt(mean(x^2) + eps) * scale (+ shift)`.
    pub fn rms_norm_rows_with = rms_norm_rows_generic(
        x: &[f32],
        scale: &[f32],
        shift: Option<&[f32]>,
        eps: f32,
        out: &mut [f32],
    )
);

/// GELU (tanh form) of a slice of rows in place, split over rayon.
pub fn gelu_in_place(isa: Isa, values: &mut [f32], width: usize) {
    values
        .par_chunks_mut(width * rows_per_task(values.len(), width, Work::Exp))
        .for_each(|c| gelu_slice(isa, c));
}

/// What an element costs, which decides when splitting a pass over threads pays.
#[derive(Clone, Copy)]
pub(super) enum Work {
    /// A few arithmetic operations per element (norms, scaling): memory bound.
    Memory,
    /// An exp per element (GELU, softmax).
    Exp,
}

/// Rows per rayon task for a pass over `len` values in rows of `row_len`: enough work per
/// task to amortise the scheduling, and a single task (no other thread woken) for passes
/// so small that a wake-up costs more than the pass (e.g. the action expert's 50 rows).
pub(super) fn rows_per_task(len: usize, row_len: usize, work: Work) -> usize {
    let rows = len / row_len.max(1);
    let serial_below = match work {
        Work::Memory => 1 << 18,
        Work::Exp => 1 << 15,
    };
    if len < serial_below {
        return rows.max(1);
    }
    (16_384 / row_len.max(1)).max(1)
}
