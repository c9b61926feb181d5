//! The decoder blocks of the prefix VLM and the action expert, for both families:
//! RMSNorm (Gemma's (1 + w) scale, pi0.5's adaRMS, or Llama's plain scale),
//! grouped-query attention with RoPE at explicit positions, and the gated MLP (Gemma's
//! tanh GELU or Llama's SiLU). SmolVLA's expert adds layers that cross-attend to the
//! prefix through their own K/V projections, and causal attention among its own tokens.

mod forward;
mod kv;
mod split;

pub use forward::Sequence;
pub use kv::{rope_tables, KvCache};

use candle_core::{DType, Tensor};

use crate::model::config::GemmaConfig;
use crate::model::error::Result;
use crate::model::kernels::elementwise;
use crate::model::kernels::elementwise::GateAct;
use crate::model::kernels::linear as dense;
use crate::model::kernels::linear::transposed;
use crate::model::kernels::path::Compute;
use crate::model::layers::tensors::{GemmaTensors, NormTensors, StackLayout};

enum Norm {
    /// The stored Gemma weight plus one.
    Scale(Tensor),
    /// adaRMS: position of this norm's modulation in the stacked dense output.
    Ada(usize),
}

/// Where a layer's keys and values come from.
enum Attn {
    /// Its own tokens: q, k and v in one fused projection [width, (heads + 2 kv) hd].
    Joint(Tensor),
    /// SmolVLA's cross-attention: queries from its tokens [width, heads hd]; keys and
    /// values are the prefix's (post-RoPE) through `w_k` / `w_v` [prefix kv width, kv hd],
    /// projected once a chunk by [`GemmaStack::cross_context`].
    Cross {
        w_q: Tensor,
        w_k: Tensor,
        w_v: Tensor,
    },
}

pub(super) struct GemmaLayer {
    input_norm: Norm,
    post_norm: Norm,
    attn: Attn,
    /// [heads * head_dim, width]
    pub(super) w_o: Tensor,
    /// [width, 2 * mlp]: gate columns, then up columns.
    pub(super) w_gate_up: Tensor,
    /// [mlp, width]
    pub(super) w_down: Tensor,
}

/// What a stack's tokens attend to besides themselves.
pub enum Context<'a> {
    /// Only this call's tokens (the prefix).
    None,
    /// Earlier tokens' K/V first (the frozen prefix, for the action expert).
    Frozen(&'a KvCache),
    /// Prefix reuse: `cache` holds every image token's K/V from the last chunk; this
    /// call's first `rows.len()` tokens are the image tokens at `rows` (recomputed), the
    /// rest are the language tokens that follow the image tokens. Each layer writes the
    /// fresh rows into `cache` and attends to the cache followed by the language tokens,
    /// so the other image tokens keep their cached K/V (and so their layer outputs).
    Reuse {
        cache: &'a mut KvCache,
        rows: &'a [u32],
    },
}

/// Per-call adaRMS modulations: (1 + scale, shift, gate) for every norm of the stack.
pub struct Modulation {
    mods: Vec<(Tensor, Tensor, Tensor)>,
}

pub struct GemmaStack {
    cfg: GemmaConfig,
    layers: Vec<GemmaLayer>,
    final_norm: Norm,
    act: GateAct,
    /// Own tokens attend causally (SmolVLA's action tokens).
    causal: bool,
    /// adaRMS only: every norm's `dense` layer stacked into one [cond, norms * 3W] matmul.
    ada: Option<(Tensor, Tensor)>,
}

impl GemmaStack {
    /// Builds the stack from its declared tensors (see [`GemmaTensors`]): q/k/v and
    /// gate/up fused and transposed, the query part scaled by 1/sqrt(head_dim) in f32 and
    /// then cast to `dt`, the (1 + w) scales in f32, and adaRMS's `dense` layers (in norm
    /// order: each layer's input and post-attention norm, then the final one) stacked
    /// into one matmul. `layout` gives the family's norms and activation, and SmolVLA's
    /// cross-attending layers.
    pub fn build(
        t: GemmaTensors<Tensor>,
        cfg: &GemmaConfig,
        layout: &StackLayout,
        dt: DType,
    ) -> Result<GemmaStack> {
        let mut dense_w = Vec::new();
        let mut dense_b = Vec::new();
        let mut norm = |n: NormTensors<Tensor>| -> Result<Norm> {
            match n {
                NormTensors::Scale(w) if layout.llama => Ok(Norm::Scale(w)),
                NormTensors::Scale(w) => Ok(Norm::Scale((w + 1.0)?)),
                NormTensors::Ada(dense) => {
                    dense_w.push(dense.weight);
                    dense_b.push(dense.bias);
                    Ok(Norm::Ada(dense_w.len() - 1))
                }
            }
        };
        let scale = 1.0 / (cfg.head_dim as f64).sqrt();
        let mut layers = Vec::with_capacity(cfg.depth);
        for (i, l) in t.layers.into_iter().enumerate() {
            let q = (l.q * scale)?.to_dtype(dt)?;
            let attn = match layout.cross_layer(i) {
                true => Attn::Cross {
                    w_q: transposed(&q)?,
                    w_k: transposed(&l.k)?,
                    w_v: transposed(&l.v)?,
                },
                false => Attn::Joint(transposed(&Tensor::cat(&[q, l.k, l.v], 0)?)?),
            };
            layers.push(GemmaLayer {
                input_norm: norm(l.input_norm)?,
                post_norm: norm(l.post_norm)?,
                attn,
                w_o: transposed(&l.o)?,
                w_gate_up: transposed(&Tensor::cat(&[l.gate, l.up], 0)?)?,
                w_down: transposed(&l.down)?,
            });
        }
        let final_norm = norm(t.final_norm)?;
        let ada = if dense_w.is_empty() {
            None
        } else {
            Some((
                transposed(&Tensor::cat(&dense_w, 0)?)?,
                Tensor::cat(&dense_b, 0)?,
            ))
        };
        Ok(GemmaStack {
            cfg: cfg.clone(),
            layers,
            final_norm,
            act: if layout.llama {
                GateAct::Silu
            } else {
                GateAct::Gelu
            },
            causal: layout.causal,
            ada,
        })
    }

    /// The context the stack's tokens attend to, from the prefix's K/V per layer: as it
    /// is for the joint layers, through each cross-attending layer's own K/V projections
    /// for the others (once a chunk: the prefix does not change between sampler steps).
    pub fn cross_context(&self, c: Compute, prefix: &KvCache) -> Result<KvCache> {
        let (kv, hd) = (self.cfg.num_kv_heads, self.cfg.head_dim);
        let project = |t: &Tensor, w: &Tensor| -> Result<Tensor> {
            let (heads, tokens, d) = t.dims3()?;
            let rows = t
                .transpose(0, 1)?
                .contiguous()?
                .reshape((tokens, heads * d))?;
            let out = dense::linear(c, &rows, w, None, None)?;
            Ok(out
                .reshape((tokens, kv, hd))?
                .transpose(0, 1)?
                .contiguous()?)
        };
        let mut out = KvCache {
            k: Vec::with_capacity(self.layers.len()),
            v: Vec::with_capacity(self.layers.len()),
        };
        for (i, layer) in self.layers.iter().enumerate() {
            let (k, v) = (&prefix.k[i], &prefix.v[i]);
            match &layer.attn {
                Attn::Joint(_) => {
                    out.k.push(k.clone());
                    out.v.push(v.clone());
                }
                Attn::Cross { w_k, w_v, .. } => {
                    out.k.push(project(k, w_k)?);
                    out.v.push(project(v, w_v)?);
                }
            }
        }
        Ok(out)
    }

    pub fn config(&self) -> &GemmaConfig {
        &self.cfg
    }

    /// adaRMS modulations for a conditioning vector `cond` [cond width]; None without adaRMS.
    pub fn modulation(&self, cond: &Tensor) -> Result<Option<Modulation>> {
        let Some((w, b)) = &self.ada else {
            return Ok(None);
        };
        let d = self.cfg.width;
        let all = cond.unsqueeze(0)?.matmul(w)?.squeeze(0)?.add(b)?;
        let norms = all.dim(0)? / (3 * d);
        let mut mods = Vec::with_capacity(norms);
        for i in 0..norms {
            let base = i * 3 * d;
            let scale = (all.narrow(0, base, d)? + 1.0)?;
            mods.push((
                scale,
                all.narrow(0, base + d, d)?,
                all.narrow(0, base + 2 * d, d)?,
            ));
        }
        Ok(Some(Modulation { mods }))
    }

    /// Normalised x and the residual gate (None: plain residual).
    fn norm(
        &self,
        c: Compute,
        norm: &Norm,
        x: &Tensor,
        m: Option<&Modulation>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let eps = self.cfg.rms_norm_eps as f32;
        match norm {
            Norm::Scale(s) => Ok((elementwise::rms_norm(c, x, s, None, eps)?, None)),
            Norm::Ada(i) => {
                let (scale, shift, gate) = &m.expect("adaRMS stack needs a modulation").mods[*i];
                let y = elementwise::rms_norm(c, x, scale, Some(shift), eps)?;
                Ok((y, Some(gate.clone())))
            }
        }
    }

    /// x + (input @ w) * gate, or x + input @ w in one accumulating gemm without a gate.
    fn residual(
        c: Compute,
        x: &Tensor,
        input: &Tensor,
        w: &Tensor,
        gate: Option<Tensor>,
    ) -> Result<Tensor> {
        Ok(match gate {
            Some(g) => (x + dense::linear(c, input, w, None, None)?.broadcast_mul(&g)?)?,
            None => dense::linear(c, input, w, None, Some(x))?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn rope_tables_follow_positions() {
        let dev = Device::Cpu;
        let (cos, sin) = rope_tables(&[0, 3, 7], 4, 10_000.0, &dev).unwrap();
        let cos: Vec<Vec<f32>> = cos.to_vec2().unwrap();
        let sin: Vec<Vec<f32>> = sin.to_vec2().unwrap();
        // inv_freq = [1, 1/100] for head_dim 4.
        assert_eq!(cos[0], vec![1.0, 1.0]);
        assert!((cos[1][0] - 3f32.cos()).abs() < 1e-6 && (sin[1][0] - 3f32.sin()).abs() < 1e-6);
        assert!((sin[2][1] - (0.07f32).sin()).abs() < 1e-6);
    }

    #[test]
    fn rope_rotates_pairs_half_apart() {
        // rotate-half convention: pairs (i, i + hd/2) rotate by the angle of frequency i.
        let dev = Device::Cpu;
        let (cos, sin) = rope_tables(&[2], 4, 10_000.0, &dev).unwrap();
        let x = Tensor::new(&[[[[1f32, 0.0, 0.0, 0.0]]]], &dev).unwrap();
        let y: Vec<f32> = candle_nn::rotary_emb::rope(&x, &cos, &sin)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(
            (y[0] - 2f32.cos()).abs() < 1e-6 && (y[2] - 2f32.sin()).abs() < 1e-6,
            "{y:?}"
        );
    }
}
