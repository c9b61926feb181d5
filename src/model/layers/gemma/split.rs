//! Decoder layers over a few tokens (the action expert's horizon, pi0's state token), split
//! over the CPU's threads by attention heads and MLP hidden units.
//!
//! Each matmul of a 50-token layer is a few tens of MFLOP: too small for gemm to split
//! well over threads, and each split is a fork/join whose wake-up can cost as much as the
//! work. Here thread p of P takes heads [p H/P, (p+1) H/P) with their rows of the output
//! projection, and hidden units [p M/P, (p+1) M/P) of the MLP with their gate / up
//! columns and down rows, all as single-threaded gemms; the P partial outputs are summed
//! into the residual (tensor parallelism, inside one CPU). Two fork/joins per layer
//! instead of one per matmul. Same arithmetic as the whole-layer path up to the order of
//! the final sums.

use candle_core::Tensor;
use rayon::prelude::*;

use crate::model::error::Result;
use crate::model::kernels::attention::attend_head;
use crate::model::kernels::isa::Isa;
use crate::model::kernels::linear::{cpu_rows, f32_slice, matmul_into};
use crate::model::layers::gemma::{GemmaLayer, GemmaStack};

/// Tokens up to which a call takes the split path.
pub(super) const MAX_TOKENS: usize = 64;

/// How many parts to split a layer into on `threads` threads: the most that divide both
/// the heads and the MLP width; 1 (no split) on one thread.
pub(super) fn parts(heads: usize, mlp: usize, threads: usize) -> usize {
    (1..=threads.min(heads))
        .rev()
        .find(|&p| heads.is_multiple_of(p) && mlp.is_multiple_of(p))
        .unwrap_or(1)
}

/// `t` as one contiguous row [1, elements], so its values can be borrowed through
/// `cpu_rows` (no copy when `t` is already contiguous).
fn as_row(t: &Tensor) -> Result<Tensor> {
    Ok(t.contiguous()?.flatten_all()?.unsqueeze(0)?)
}

fn sum_parts(
    parts: Vec<Vec<f32>>,
    shape: (usize, usize),
    device: &candle_core::Device,
) -> Result<Tensor> {
    let mut it = parts.into_iter();
    let mut acc = it.next().expect("at least one part");
    for p in it {
        acc.iter_mut().zip(&p).for_each(|(a, b)| *a += b);
    }
    Ok(Tensor::from_vec(acc, shape, device)?)
}

impl GemmaStack {
    /// The attention block's projected output (before the residual) for q [heads, t, hd]
    /// against k, v [kv, tk, hd], split into `parts` by heads, on the fast kernels at
    /// `isa`. None off the CPU path. `causal_after`: as
    /// [`head_major_masked`](crate::model::kernels::attention::head_major_masked).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn attention_split(
        &self,
        isa: Isa,
        layer: &GemmaLayer,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        parts: usize,
        causal_after: Option<usize>,
    ) -> Result<Option<Tensor>> {
        let (heads, t, hd) = q.dims3()?;
        let (kv, tk, _) = k.dims3()?;
        let width = layer.w_o.dim(1)?;
        let (q_row, k_row, v_row) = (as_row(q)?, as_row(k)?, as_row(v)?);
        let (Some((qs, q0, _)), Some((ks, k0, _)), Some((vs, v0, _))) =
            (cpu_rows(&q_row), cpu_rows(&k_row), cpu_rows(&v_row))
        else {
            return Ok(None);
        };
        let qv = &f32_slice(&qs)[q0..q0 + q.elem_count()];
        let kv_k = &f32_slice(&ks)[k0..k0 + k.elem_count()];
        let kv_v = &f32_slice(&vs)[v0..v0 + v.elem_count()];
        let Some((wo, wo0, _)) = cpu_rows(&layer.w_o) else {
            return Ok(None);
        };
        let wo = &f32_slice(&wo)[wo0..];
        let (group, per) = (heads / kv, heads / parts);
        let partials: Vec<Vec<f32>> = (0..parts)
            .into_par_iter()
            .map(|p| {
                let mut attn = vec![0f32; t * per * hd];
                for j in 0..per {
                    let (h, g) = (p * per + j, (p * per + j) / group);
                    attend_head(
                        isa,
                        &qv[h * t * hd..(h + 1) * t * hd],
                        &kv_k[g * tk * hd..(g + 1) * tk * hd],
                        &kv_v[g * tk * hd..(g + 1) * tk * hd],
                        hd,
                        &mut attn[j * hd..],
                        per * hd,
                        causal_after,
                    );
                }
                // These heads' rows of the output projection [heads * hd, width].
                let rows = &wo[p * per * hd * width..(p + 1) * per * hd * width];
                let mut out = vec![0f32; t * width];
                matmul_into(
                    &attn,
                    per * hd,
                    rows,
                    width,
                    (t, per * hd, width),
                    &mut out,
                    width,
                    false,
                );
                out
            })
            .collect();
        Ok(Some(sum_parts(partials, (t, width), q.device())?))
    }

    /// The MLP's output (before the residual) for normed rows `h` [t, width], split into
    /// `parts` by hidden units. None off the CPU path.
    pub(super) fn mlp_split(
        &self,
        isa: Isa,
        layer: &GemmaLayer,
        h: &Tensor,
        parts: usize,
    ) -> Result<Option<Tensor>> {
        let (t, width) = h.dims2()?;
        let mlp = layer.w_down.dim(0)?;
        let h = h.contiguous()?;
        let (Some((hs, h0, _)), Some((gu, gu0, _)), Some((dn, dn0, _))) = (
            cpu_rows(&h),
            cpu_rows(&layer.w_gate_up),
            cpu_rows(&layer.w_down),
        ) else {
            return Ok(None);
        };
        let (hv, gu, dn) = (
            &f32_slice(&hs)[h0..h0 + t * width],
            &f32_slice(&gu)[gu0..gu0 + width * 2 * mlp],
            &f32_slice(&dn)[dn0..dn0 + mlp * width],
        );
        let per = mlp / parts;
        let partials: Vec<Vec<f32>> = (0..parts)
            .into_par_iter()
            .map(|p| {
                // This part's gate and up columns of [width, 2 mlp], side by side.
                let mut gate_up = vec![0f32; t * 2 * per];
                for (half, col) in [(0, p * per), (per, mlp + p * per)] {
                    let dims = (t, width, per);
                    matmul_into(
                        hv,
                        width,
                        &gu[col..],
                        2 * mlp,
                        dims,
                        &mut gate_up[half..],
                        2 * per,
                        false,
                    );
                }
                let mut act = vec![0f32; t * per];
                for (o, s) in act.chunks_mut(per).zip(gate_up.chunks(2 * per)) {
                    self.act.slice(isa, &s[..per], &s[per..], o);
                }
                // This part's rows of the down projection [mlp, width].
                let rows = &dn[p * per * width..(p + 1) * per * width];
                let mut out = vec![0f32; t * width];
                matmul_into(
                    &act,
                    per,
                    rows,
                    width,
                    (t, per, width),
                    &mut out,
                    width,
                    false,
                );
                out
            })
            .collect();
        Ok(Some(sum_parts(partials, (t, width), h.device())?))
    }
}

/// `x + y`, or `x + y * gate` (adaRMS).
pub(super) fn add_residual(x: &Tensor, y: &Tensor, gate: Option<&Tensor>) -> Result<Tensor> {
    Ok(match gate {
        Some(g) => (x + y.broadcast_mul(g)?)?,
        None => (x + y)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_layers_match_the_whole_layer_path() {
        use crate::model::{ModelConfig, Policy, Variant};
        use candle_core::Device;
        let dev = Device::Cpu;
        let pool = |n| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap()
        };
        let (one, two) = (pool(1), pool(2));
        for variant in [Variant::Pi0, Variant::Pi05] {
            let mut cfg = ModelConfig::preset("tiny").unwrap();
            cfg.variant = variant;
            let mut w = crate::model::layers::tensors::seeded_weights(&cfg, &dev).unwrap();
            let p = Policy::from_weights(
                cfg.clone(),
                &mut w,
                crate::model::input::tokenizer::PromptTokenizer::Bytes,
                &dev,
            )
            .unwrap();
            let images = Tensor::randn(0f32, 1.0, (128, cfg.vlm.width), &dev).unwrap();
            let prepared = crate::model::input::preprocess::Prepared {
                patches: Tensor::zeros((1, 1), candle_core::DType::F32, &dev).unwrap(),
                cameras: vec![],
                sizes: vec![],
                state: vec![0.2; cfg.state_dim],
                token_ids: vec![2, 40, 50, 13],
                prompt_truncated: false,
            };
            let x = Tensor::randn(0f32, 1.0, (cfg.action_horizon, cfg.action_dim), &dev).unwrap();
            let run = |pool: &rayon::ThreadPool| {
                pool.install(|| {
                    let ctx = p.action_context(&images, &prepared).unwrap();
                    p.velocity(&ctx, &x, 0.6).unwrap()
                })
            };
            // tiny's expert has 2 heads and 64 hidden units: 2 parts on 2 threads.
            assert_eq!(parts(cfg.expert.num_heads, cfg.expert.mlp_dim, 2), 2);
            let (whole, split) = (run(&one), run(&two));
            let d = crate::model::test_util::max_rel_diff(&split, &whole);
            assert!(d < 1e-5, "{variant:?}: {d}");
            assert!(
                whole
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 0.0
            );
        }
    }

    #[test]
    fn parts_divide_heads_and_mlp() {
        assert_eq!(parts(4, 1024, 2), 2);
        assert_eq!(parts(4, 1024, 1), 1);
        assert_eq!(parts(8, 4096, 16), 8);
        assert_eq!(parts(3, 1024, 2), 1);
        assert_eq!(parts(6, 1024, 4), 2);
    }
}
