//! The element-wise kernels over f32 rows, each written once over `pulp`'s [`Simd`] and
//! run on AVX-512, AVX2 + FMA or scalar code ([`dispatched!`]): exp, GELU (plain and
//! gated), gated SiLU, softmax, LayerNorm and RMSNorm. The last `len % lanes` values of a row run
//! through the scalar variant of the same code.

use pulp::{Scalar, Simd};
use rayon::prelude::*;

use crate::model::kernels::dispatch::dispatched;
use crate::model::kernels::isa::Isa;

/// sqrt(2 / pi), from the tanh form of GELU.
const GELU_K: f32 = 0.797_884_6;
const GELU_C: f32 = 0.044_715;
/// 1.5 * 2^23: a float this large has a unit step, so adding it rounds to an integer and
/// leaves that integer (plus `SHIFTER_BITS`) in the low bits of the sum.
const SHIFTER: f32 = 12_582_912.0;
const SHIFTER_BITS: u32 = 0x4B40_0000;

/// e^x per lane, relative error below 2e-6 for x in [-87, 88] (inputs are clamped to it).
#[inline(always)]
fn exp_v<S: Simd>(s: S, x: S::f32s) -> S::f32s {
    let x = s.min_f32s(s.max_f32s(x, s.splat_f32s(-87.0)), s.splat_f32s(88.0));
    // x = n ln2 + r, n = round(x log2 e), |r| <= ln2 / 2; ln2 split in two parts keeps r
    // exact.
    let shifted = s.mul_add_e_f32s(
        x,
        s.splat_f32s(std::f32::consts::LOG2_E),
        s.splat_f32s(SHIFTER),
    );
    let n = s.sub_f32s(shifted, s.splat_f32s(SHIFTER));
    let r = s.mul_add_e_f32s(n, s.splat_f32s(-0.693_359_4), x);
    let r = s.mul_add_e_f32s(n, s.splat_f32s(2.121_944_4e-4), r);
    // Degree-6 Taylor polynomial for e^r on the reduced range, by Horner's rule.
    let mut p = s.splat_f32s(0.001_388_889);
    for c in [0.008_333_334, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
        p = s.mul_add_e_f32s(p, r, s.splat_f32s(c));
    }
    // 2^n: n + 127 (in [1, 254] over the clamped range) in the exponent bits.
    let biased = s.sub_u32s(
        s.transmute_u32s_f32s(shifted),
        s.splat_u32s(SHIFTER_BITS - 127),
    );
    let pow2n = s.transmute_f32s_u32s(s.wrapping_dyn_shl_u32s(biased, s.splat_u32s(23)));
    s.mul_f32s(p, pow2n)
}

/// e^x for one value (the scalar variant of the vector kernel).
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    exp_v(Scalar::new(), x)
}

/// Applies `vector` to the whole vectors of `xs` and `one` to the values left over.
#[inline(always)]
fn map_generic<S: Simd>(
    xs: &mut [f32],
    vector: impl Fn(S::f32s) -> S::f32s,
    one: impl Fn(f32) -> f32,
) {
    let (head, tail) = S::as_mut_simd_f32s(xs);
    for v in head {
        *v = vector(*v);
    }
    for v in tail {
        *v = one(*v);
    }
}

#[inline(always)]
fn exp_generic<S: Simd>(s: S, xs: &mut [f32]) {
    map_generic::<S>(xs, |x| exp_v(s, x), fast_exp)
}
dispatched!(
    /// e^x of every value in place.
    pub fn exp_slice = exp_generic(xs: &'a mut [f32])
);

/// gelu (tanh form) = 0.5 x (1 + tanh(u)) = x * sigmoid(2u), u = k (x + c x^3).
#[inline(always)]
fn gelu_v<S: Simd>(s: S, x: S::f32s) -> S::f32s {
    let x3c = s.mul_f32s(s.mul_f32s(x, x), s.splat_f32s(GELU_C));
    let u = s.mul_add_e_f32s(x3c, x, x);
    let e = exp_v(s, s.mul_f32s(u, s.splat_f32s(-2.0 * GELU_K)));
    s.div_f32s(x, s.add_f32s(s.splat_f32s(1.0), e))
}

#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    gelu_v(Scalar::new(), x)
}

#[inline(always)]
fn gelu_generic<S: Simd>(s: S, xs: &mut [f32]) {
    map_generic::<S>(xs, |x| gelu_v(s, x), gelu_one)
}
dispatched!(
    /// GELU (tanh form) of every value in place.
    pub fn gelu_slice = gelu_generic(xs: &'a mut [f32])
);

/// `out = act(gate) * up`: `vector` on the whole vectors, `one` on the values left over.
#[inline(always)]
fn gated_generic<S: Simd>(
    s: S,
    gate: &[f32],
    up: &[f32],
    out: &mut [f32],
    vector: impl Fn(S::f32s) -> S::f32s,
    one: impl Fn(f32) -> f32,
) {
    let n = out.len();
    let (gate, up) = (&gate[..n], &up[..n]);
    let ((gv, gt), (uv, ut)) = (S::as_simd_f32s(gate), S::as_simd_f32s(up));
    let (ov, ot) = S::as_mut_simd_f32s(out);
    for ((o, &g), &u) in ov.iter_mut().zip(gv).zip(uv) {
        *o = s.mul_f32s(vector(g), u);
    }
    for ((o, &g), &u) in ot.iter_mut().zip(gt).zip(ut) {
        *o = one(g) * u;
    }
}

#[inline(always)]
fn gated_gelu_generic<S: Simd>(s: S, gate: &[f32], up: &[f32], out: &mut [f32]) {
    gated_generic(s, gate, up, out, |x| gelu_v(s, x), gelu_one)
}
dispatched!(
    /// `out = gelu(gate) * up`, element by element (all three of `out`'s length).
    pub fn gated_gelu_slice = gated_gelu_generic(
        gate: &'a [f32],
        up: &'a [f32],
        out: &'a mut [f32],
    )
);

/// silu(x) = x * sigmoid(x) = x / (1 + e^-x).
#[inline(always)]
fn silu_v<S: Simd>(s: S, x: S::f32s) -> S::f32s {
    let e = exp_v(s, s.mul_f32s(x, s.splat_f32s(-1.0)));
    s.div_f32s(x, s.add_f32s(s.splat_f32s(1.0), e))
}

#[inline(always)]
fn silu_one(x: f32) -> f32 {
    silu_v(Scalar::new(), x)
}

#[inline(always)]
fn gated_silu_generic<S: Simd>(s: S, gate: &[f32], up: &[f32], out: &mut [f32]) {
    gated_generic(s, gate, up, out, |x| silu_v(s, x), silu_one)
}
dispatched!(
    /// `out = silu(gate) * up` (Llama's SwiGLU), element by element.
    pub fn gated_silu_slice = gated_silu_generic(
        gate: &'a [f32],
        up: &'a [f32],
        out: &'a mut [f32],
    )
);

#[inline(always)]
fn sum_generic<S: Simd>(s: S, xs: &[f32]) -> f32 {
    let (head, tail) = S::as_simd_f32s(xs);
    let acc = head
        .iter()
        .fold(s.splat_f32s(0.0), |a, &v| s.add_f32s(a, v));
    s.reduce_sum_f32s(acc) + tail.iter().sum::<f32>()
}

#[inline(always)]
fn softmax_generic<S: Simd>(s: S, row: &mut [f32]) {
    let (head, tail) = S::as_mut_simd_f32s(row);
    let m = head
        .iter()
        .fold(s.splat_f32s(f32::NEG_INFINITY), |m, &v| s.max_f32s(m, v));
    let max = tail.iter().fold(s.reduce_max_f32s(m), |a, &b| a.max(b));
    let (mx, mut acc) = (s.splat_f32s(max), s.splat_f32s(0.0));
    for v in head.iter_mut() {
        *v = exp_v(s, s.sub_f32s(*v, mx));
        acc = s.add_f32s(acc, *v);
    }
    let mut sum = s.reduce_sum_f32s(acc);
    for v in tail.iter_mut() {
        *v = fast_exp(*v - max);
        sum += *v;
    }
    let inv = 1.0 / sum;
    let vinv = s.splat_f32s(inv);
    for v in head {
        *v = s.mul_f32s(*v, vinv);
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
dispatched!(
    /// Softmax of each `width`-long row of `rows` in place.
    pub fn softmax_rows_with = softmax_rows_generic(rows: &'a mut [f32], width: usize)
);

#[inline(always)]
fn layer_norm_generic<S: Simd>(s: S, x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    let n = x.len();
    let (w, b, out) = (&w[..n], &b[..n], &mut out[..n]);
    let mean = sum_generic(s, x) / n as f32;
    let (xv, xt) = S::as_simd_f32s(x);
    // Two passes: the variance of the centred values, not E[x^2] - mean^2.
    let vm = s.splat_f32s(mean);
    let acc = xv.iter().fold(s.splat_f32s(0.0), |acc, &v| {
        let d = s.sub_f32s(v, vm);
        s.mul_add_e_f32s(d, d, acc)
    });
    let var = xt
        .iter()
        .fold(s.reduce_sum_f32s(acc), |a, &v| a + (v - mean) * (v - mean))
        / n as f32;
    let inv = 1.0 / (var + eps).sqrt();
    let vinv = s.splat_f32s(inv);
    let ((wv, wt), (bv, bt)) = (S::as_simd_f32s(w), S::as_simd_f32s(b));
    let (ov, ot) = S::as_mut_simd_f32s(out);
    for (((o, &x), &w), &b) in ov.iter_mut().zip(xv).zip(wv).zip(bv) {
        let d = s.mul_f32s(s.sub_f32s(x, vm), vinv);
        *o = s.mul_add_e_f32s(d, w, b);
    }
    for (((o, &x), &w), &b) in ot.iter_mut().zip(xt).zip(wt).zip(bt) {
        *o = (x - mean) * inv * w + b;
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
dispatched!(
    /// LayerNorm of each row of `x` (rows of `w.len()` values) into `out`:
    /// `(x - mean) / sqrt(var + eps) * w + b`.
    pub fn layer_norm_rows_with = layer_norm_rows_generic(
        x: &'a [f32],
        w: &'a [f32],
        b: &'a [f32],
        eps: f32,
        out: &'a mut [f32],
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
    let (xv, xt) = S::as_simd_f32s(x);
    let acc = xv
        .iter()
        .fold(s.splat_f32s(0.0), |acc, &v| s.mul_add_e_f32s(v, v, acc));
    let ms = xt.iter().fold(s.reduce_sum_f32s(acc), |a, &v| a + v * v) / n as f32;
    let inv = 1.0 / (ms + eps).sqrt();
    let vinv = s.splat_f32s(inv);
    let (sv, st) = S::as_simd_f32s(scale);
    let (ov, ot) = S::as_mut_simd_f32s(out);
    match shift {
        Some(shift) => {
            let (hv, ht) = S::as_simd_f32s(&shift[..n]);
            for (((o, &x), &c), &h) in ov.iter_mut().zip(xv).zip(sv).zip(hv) {
                *o = s.mul_add_e_f32s(s.mul_f32s(x, vinv), c, h);
            }
            for (((o, &x), &c), &h) in ot.iter_mut().zip(xt).zip(st).zip(ht) {
                *o = x * inv * c + h;
            }
        }
        None => {
            for ((o, &x), &c) in ov.iter_mut().zip(xv).zip(sv) {
                *o = s.mul_f32s(s.mul_f32s(x, vinv), c);
            }
            for ((o, &x), &c) in ot.iter_mut().zip(xt).zip(st) {
                *o = x * inv * c;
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
dispatched!(
    /// RMSNorm of each row of `x` (rows of `scale.len()` values) into `out`:
    /// `x / sqrt(mean(x^2) + eps) * scale (+ shift)`.
    pub fn rms_norm_rows_with = rms_norm_rows_generic(
        x: &'a [f32],
        scale: &'a [f32],
        shift: Option<&'a [f32]>,
        eps: f32,
        out: &'a mut [f32],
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
