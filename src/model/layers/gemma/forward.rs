//! The stack's forward pass, over one sequence or several at once (requests of different
//! sessions batched): every projection and MLP runs over all the call's rows, attention
//! within each sequence against its own context.

use candle_core::Tensor;

use super::{rope_tables, split, Attn, Context, GemmaStack, KvCache, Modulation};
use crate::model::error::{ModelError, Result};
use crate::model::kernels::attention::{self, Segment};
use crate::model::kernels::elementwise;
use crate::model::kernels::linear as dense;
use crate::model::kernels::path::Compute;
use crate::model::kernels::rope;

/// One sequence of a batched call: `tokens` consecutive rows of the call's input, and
/// what they attend to besides themselves.
pub struct Sequence<'a> {
    pub tokens: usize,
    pub context: Context<'a>,
}

fn config_error(m: &str) -> ModelError {
    ModelError::Config(m.into())
}

impl GemmaStack {
    /// Runs the stack over `x` [tokens, width] at RoPE `positions`, attending to
    /// `context` and to themselves, without masks. Returns the final-normed output (None
    /// when `need_output` is false: the last layer then only computes its K/V) and the K/V
    /// per layer of the sequence this call defines: its own tokens, or with
    /// `Context::Reuse` the whole prefix (the updated cache followed by the language
    /// tokens).
    pub fn forward(
        &self,
        c: Compute,
        x: &Tensor,
        positions: &[u32],
        context: Context<'_>,
        modulation: Option<&Modulation>,
        need_output: bool,
    ) -> Result<(Option<Tensor>, KvCache)> {
        let mut one = [Sequence {
            tokens: x.dim(0)?,
            context,
        }];
        let (out, mut kv) =
            self.forward_batch(c, x, positions, &mut one, modulation, need_output)?;
        Ok((out, kv.pop().expect("one sequence, one cache")))
    }

    /// [`Self::forward`] over `sequences` laid one after another in `x` (their positions
    /// likewise in `positions`), each attending to its own context and tokens only.
    /// Returns the output rows in the same order and each sequence's K/V. One sequence
    /// of a few tokens takes the split path ([`split`]); a batch runs whole matmuls over
    /// all its rows.
    pub fn forward_batch(
        &self,
        c: Compute,
        x: &Tensor,
        positions: &[u32],
        sequences: &mut [Sequence<'_>],
        modulation: Option<&Modulation>,
        need_output: bool,
    ) -> Result<(Option<Tensor>, Vec<KvCache>)> {
        let cfg = &self.cfg;
        let (heads, kv, hd) = (cfg.num_heads, cfg.num_kv_heads, cfg.head_dim);
        let t = x.dim(0)?;
        if sequences.is_empty()
            || positions.len() != t
            || sequences.iter().map(|s| s.tokens).sum::<usize>() != t
        {
            return Err(config_error(
                "a batched stack call's sequences do not add up to its rows",
            ));
        }
        for s in sequences.iter() {
            if let Context::Reuse { cache, rows } = &s.context {
                let cached = cache.len();
                if cache.k.len() != self.layers.len()
                    || rows.len() > s.tokens
                    || rows.iter().any(|&r| r as usize >= cached)
                {
                    return Err(config_error("prefix reuse cache does not match the prefix"));
                }
            }
        }
        let (cos, sin) = rope_tables(positions, hd, cfg.rope_theta, x.device())?;
        // A cross-attending layer's queries count their positions from their sequence's
        // first (LeRobot's SmolVLA: the keys are the prefix's, already rotated).
        let cross_rope = match self
            .layers
            .iter()
            .any(|l| matches!(l.attn, Attn::Cross { .. }))
        {
            true => {
                let mut relative = Vec::with_capacity(t);
                let mut at = 0;
                for s in sequences.iter() {
                    let own = &positions[at..at + s.tokens];
                    let first = own.iter().copied().min().unwrap_or(0);
                    relative.extend(own.iter().map(|p| p - first));
                    at += s.tokens;
                }
                Some(rope_tables(&relative, hd, cfg.rope_theta, x.device())?)
            }
            false => None,
        };
        // A few tokens of one sequence (the action expert) on the fast kernels: each
        // layer split over the threads instead.
        let split = match (c.fast(), sequences.len() == 1 && t <= split::MAX_TOKENS) {
            (Some(isa), true) => {
                match split::parts(heads, cfg.mlp_dim, rayon::current_num_threads()) {
                    1 => None,
                    parts => Some((isa, parts)),
                }
            }
            _ => None,
        };
        let mut own: Vec<KvCache> = sequences
            .iter()
            .map(|_| KvCache {
                k: Vec::with_capacity(cfg.depth),
                v: Vec::with_capacity(cfg.depth),
            })
            .collect();
        let mut x = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            let (h, gate) = self.norm(c, &layer.input_norm, &x, modulation)?;
            let cross = matches!(layer.attn, Attn::Cross { .. });
            let (q, fresh) = match &layer.attn {
                Attn::Joint(w_qkv) => {
                    let qkv = dense::linear(c, &h, w_qkv, None, None)?;
                    let (q, k, v) = rope::split_heads_rope(c, &qkv, heads, kv, hd, &cos, &sin)?;
                    (q, Some((k, v)))
                }
                Attn::Cross { w_q, .. } => {
                    let (rc, rs) = cross_rope.as_ref().expect("made for cross layers");
                    let q = dense::linear(c, &h, w_q, None, None)?;
                    (rope::split_heads_rope(c, &q, heads, 0, hd, rc, rs)?.0, None)
                }
            };
            // Each sequence's keys and values, what it keeps, and its mask.
            let mut keys = Vec::with_capacity(sequences.len());
            let mut segments = Vec::with_capacity(sequences.len());
            let mut at = 0;
            for (s, kept) in sequences.iter_mut().zip(own.iter_mut()) {
                let n = s.tokens;
                let mine = |t: &Tensor| t.narrow(1, at, n);
                let (k_all, v_all) = match (&mut s.context, &fresh) {
                    (Context::Frozen(ctx), None) => (ctx.k[i].clone(), ctx.v[i].clone()),
                    (_, None) => {
                        return Err(config_error(
                            "a cross-attending layer needs the prefix as its context",
                        ))
                    }
                    (Context::None, Some((k, v))) => (mine(k)?, mine(v)?),
                    (Context::Frozen(ctx), Some((k, v))) => (
                        Tensor::cat(&[&ctx.k[i], &mine(k)?], 1)?,
                        Tensor::cat(&[&ctx.v[i], &mine(v)?], 1)?,
                    ),
                    (Context::Reuse { cache, rows }, Some((k, v))) => {
                        let r = rows.len();
                        let merge = |cached: &mut Tensor, fresh: &Tensor| -> Result<Tensor> {
                            let fresh = fresh.narrow(1, at, n)?;
                            *cached = elementwise::scatter_tokens(
                                c,
                                cached,
                                rows,
                                &fresh.narrow(1, 0, r)?,
                            )?;
                            Ok(Tensor::cat(&[&*cached, &fresh.narrow(1, r, n - r)?], 1)?)
                        };
                        (merge(&mut cache.k[i], k)?, merge(&mut cache.v[i], v)?)
                    }
                };
                match (&s.context, &fresh) {
                    (Context::Frozen(_), Some((k, v))) => {
                        kept.k.push(mine(k)?);
                        kept.v.push(mine(v)?);
                    }
                    _ => {
                        kept.k.push(k_all.clone());
                        kept.v.push(v_all.clone());
                    }
                }
                // Causal among the sequence's own tokens, after whatever context comes first.
                let causal_after = match (&s.context, self.causal && !cross) {
                    (Context::Frozen(ctx), true) => Some(ctx.len()),
                    (Context::None, true) => Some(0),
                    _ => None,
                };
                segments.push(Segment {
                    queries: n,
                    keys: k_all.dim(1)?,
                    causal_after,
                });
                keys.push((k_all, v_all));
                at += n;
            }
            if !need_output && i + 1 == self.layers.len() {
                return Ok((None, own));
            }
            x = match (split, keys.as_slice()) {
                (Some((isa, parts)), [(k, v)]) => {
                    let causal_after = segments[0].causal_after;
                    match self.attention_split(isa, layer, &q, k, v, parts, causal_after)? {
                        Some(a) => split::add_residual(&x, &a, gate.as_ref())?,
                        None => {
                            let a = attention::head_major_masked(c, &q, k, v, causal_after)?;
                            Self::residual(c, &x, &a, &layer.w_o, gate)?
                        }
                    }
                }
                (_, [(k, v)]) => {
                    let a = attention::head_major_masked(c, &q, k, v, segments[0].causal_after)?;
                    Self::residual(c, &x, &a, &layer.w_o, gate)?
                }
                _ => {
                    let k: Vec<&Tensor> = keys.iter().map(|(k, _)| k).collect();
                    let v: Vec<&Tensor> = keys.iter().map(|(_, v)| v).collect();
                    let (k, v) = (Tensor::cat(&k, 1)?, Tensor::cat(&v, 1)?);
                    let a = attention::head_major_segments(c, &q, &k, &v, &segments)?;
                    Self::residual(c, &x, &a, &layer.w_o, gate)?
                }
            };
            let (h, gate) = self.norm(c, &layer.post_norm, &x, modulation)?;
            let mlp = match split {
                Some((isa, parts)) => self.mlp_split(isa, layer, &h, parts)?,
                None => None,
            };
            x = match mlp {
                Some(m) => split::add_residual(&x, &m, gate.as_ref())?,
                None => {
                    let gate_up = dense::linear(c, &h, &layer.w_gate_up, None, None)?;
                    let act = elementwise::gated(c, &gate_up, self.act)?;
                    Self::residual(c, &x, &act, &layer.w_down, gate)?
                }
            };
        }
        let (out, _) = self.norm(c, &self.final_norm, &x, modulation)?;
        Ok((Some(out), own))
    }
}
