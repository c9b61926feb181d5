//! The Gemma attention input in one pass: a fused q/k/v projection's rows
//! `[tokens, (heads + 2 kv) * head_dim]` split into head-major q, k and v, with RoPE
//! applied to q and k on the way (the rotate-half convention: dimension i pairs with
//! i + head_dim / 2).
//!
//! candle's path (reshape, transpose, contiguous, then `rope` on each of q and k) makes
//! four passes over the activations; this makes one. Other devices use candle's ops.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

use crate::model::kernels::linear::{cpu_rows, f32_slice};
use crate::model::kernels::path::Compute;

/// Rotates one head row `x` (head_dim values) into `out` at the angles of `cos`/`sin`
/// (head_dim / 2 values each).
#[inline]
fn rotate(x: &[f32], cos: &[f32], sin: &[f32], out: &mut [f32]) {
    let half = cos.len();
    let (x1, x2) = x.split_at(half);
    let (o1, o2) = out.split_at_mut(half);
    for i in 0..half {
        o1[i] = x1[i] * cos[i] - x2[i] * sin[i];
        o2[i] = x2[i] * cos[i] + x1[i] * sin[i];
    }
}

/// q [heads, t, hd] and k [kv, t, hd] rotated, v [kv, t, hd], from `qkv` [t, (heads +
/// 2 kv) * hd] and RoPE tables `cos`, `sin` [t, hd / 2].
pub fn split_heads_rope(
    c: Compute,
    qkv: &Tensor,
    heads: usize,
    kv: usize,
    hd: usize,
    cos: &Tensor,
    sin: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let t = qkv.dim(0)?;
    let all = heads + 2 * kv;
    if qkv.dims() != [t, all * hd] || cos.dims() != [t, hd / 2] || sin.dims() != [t, hd / 2] {
        candle_core::bail!(
            "split_heads_rope: qkv {:?}, cos {:?}, sin {:?} for {heads} + 2 x {kv} heads of {hd}",
            qkv.dims(),
            cos.dims(),
            sin.dims()
        );
    }
    let (cos, sin) = (cos.contiguous()?, sin.contiguous()?);
    if let (Some(_), Some((qs, q0, qst)), Some((cs, c0, _)), Some((ss, s0, _))) =
        (c.fast(), cpu_rows(qkv), cpu_rows(&cos), cpu_rows(&sin))
    {
        let (src, cos, sin) = (
            &f32_slice(&qs)[q0..],
            &f32_slice(&cs)[c0..],
            &f32_slice(&ss)[s0..],
        );
        let half = hd / 2;
        let per_head = t * hd;
        // Three buffers, so keeping k and v (the prefix cache) never keeps q alive.
        let (mut q, mut k, mut v) = (
            vec![0f32; heads * per_head],
            vec![0f32; kv * per_head],
            vec![0f32; kv * per_head],
        );
        // One task per output head: its t rows gathered from the token-major source.
        let head = |(h, dst): (usize, &mut [f32])| {
            for (i, row) in dst.chunks_mut(hd).enumerate() {
                let x = &src[i * qst + h * hd..i * qst + (h + 1) * hd];
                if h < heads + kv {
                    let at = i * half;
                    rotate(x, &cos[at..at + half], &sin[at..at + half], row);
                } else {
                    row.copy_from_slice(x);
                }
            }
        };
        // A small pass (the action expert's 50 tokens) costs less than waking a thread.
        if all * per_head < 1 << 18 {
            q.chunks_mut(per_head)
                .chain(k.chunks_mut(per_head))
                .chain(v.chunks_mut(per_head))
                .enumerate()
                .for_each(head);
        } else {
            q.par_chunks_mut(per_head)
                .chain(k.par_chunks_mut(per_head))
                .chain(v.par_chunks_mut(per_head))
                .enumerate()
                .for_each(head);
        }
        let dev = qkv.device();
        return Ok((
            Tensor::from_vec(q, (heads, t, hd), dev)?,
            Tensor::from_vec(k, (kv, t, hd), dev)?,
            Tensor::from_vec(v, (kv, t, hd), dev)?,
        ));
    }
    let heads_first = qkv.reshape((t, all, hd))?.transpose(0, 1)?.contiguous()?;
    // The tables are f32 (the angles are computed in f32); candle's rope wants them in
    // the activations' dtype. Queries and keys rotate in one call, one kernel on a GPU.
    let (cos, sin) = (cos.to_dtype(qkv.dtype())?, sin.to_dtype(qkv.dtype())?);
    // Traced, the composed rotation, which carries gradients (candle's has no backward).
    let qk = heads_first.narrow(0, 0, heads + kv)?.unsqueeze(0)?;
    let rotated = match c.traced() {
        true => crate::model::kernels::autodiff::rope(&qk, &cos, &sin)?,
        false => candle_nn::rotary_emb::rope(&qk, &cos, &sin)?,
    }
    .squeeze(0)?;
    Ok((
        rotated.narrow(0, 0, heads)?.contiguous()?,
        rotated.narrow(0, heads, kv)?.contiguous()?,
        heads_first.narrow(0, heads + kv, kv)?.contiguous()?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_util::max_abs_diff;
    use candle_core::Device;

    #[test]
    fn matches_candles_transpose_and_rope() {
        let dev = Device::Cpu;
        let (t, heads, kv, hd) = (7, 4, 2, 8);
        let qkv = Tensor::randn(0f32, 1.0, (t, (heads + 2 * kv) * hd), &dev).unwrap();
        let positions: Vec<u32> = (3..3 + t as u32).collect();
        let (cos, sin) =
            crate::model::layers::gemma::rope_tables(&positions, hd, 10_000.0, &dev).unwrap();
        for c in [Compute::default(), Compute::Generic, Compute::Traced] {
            let (q, k, v) = split_heads_rope(c, &qkv, heads, kv, hd, &cos, &sin).unwrap();
            let split = qkv
                .reshape((t, heads + 2 * kv, hd))
                .unwrap()
                .transpose(0, 1)
                .unwrap()
                .contiguous()
                .unwrap();
            let rope = |z: Tensor| {
                candle_nn::rotary_emb::rope(
                    &z.unsqueeze(0).unwrap().contiguous().unwrap(),
                    &cos,
                    &sin,
                )
                .unwrap()
                .squeeze(0)
                .unwrap()
            };
            let want_q = rope(split.narrow(0, 0, heads).unwrap());
            let want_k = rope(split.narrow(0, heads, kv).unwrap());
            let want_v = split.narrow(0, heads + kv, kv).unwrap();
            assert!(max_abs_diff(&q, &want_q) < 1e-6);
            assert!(max_abs_diff(&k, &want_k) < 1e-6);
            assert_eq!(max_abs_diff(&v, &want_v), 0.0);
            assert_eq!(q.dims(), [heads, t, hd]);
            // A row-strided view of a wider matrix is read in place too.
            let wide = Tensor::randn(0f32, 1.0, (t, (heads + 2 * kv) * hd + 5), &dev).unwrap();
            let view = wide.narrow(1, 0, (heads + 2 * kv) * hd).unwrap();
            let (q2, _, _) = split_heads_rope(c, &view, heads, kv, hd, &cos, &sin).unwrap();
            let (q3, _, _) =
                split_heads_rope(c, &view.contiguous().unwrap(), heads, kv, hd, &cos, &sin)
                    .unwrap();
            assert_eq!(max_abs_diff(&q2, &q3), 0.0);
            assert!(split_heads_rope(c, &qkv, heads, kv, hd + 2, &cos, &sin).is_err());
        }
    }
}
