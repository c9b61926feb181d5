//! What a stack keeps and computes per token position: the keys and values a layer
//! attends to, and RoPE's tables.

use candle_core::{Device, Tensor};

use crate::model::error::Result;

/// One layer's post-RoPE keys and values, [kv_heads, tokens, head_dim].
#[derive(Debug, Clone)]
pub struct KvCache {
    pub k: Vec<Tensor>,
    pub v: Vec<Tensor>,
}

impl KvCache {
    pub fn len(&self) -> usize {
        self.k.first().map_or(0, |k| k.dim(1).unwrap_or(0))
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Exact bytes of the stored tensors.
    pub fn size_bytes(&self) -> usize {
        self.k
            .iter()
            .chain(&self.v)
            .map(|t| t.elem_count() * t.dtype().size_in_bytes())
            .sum()
    }
    /// The first `tokens` tokens of every layer, as their own tensors.
    pub fn head(&self, tokens: usize) -> Result<KvCache> {
        let cut = |a: &[Tensor]| -> Result<Vec<Tensor>> {
            a.iter()
                .map(|x| Ok(x.narrow(1, 0, tokens)?.contiguous()?))
                .collect()
        };
        Ok(KvCache {
            k: cut(&self.k)?,
            v: cut(&self.v)?,
        })
    }
    /// This cache followed by `other` along the token axis, layer by layer.
    pub fn concat(&self, other: &KvCache) -> Result<KvCache> {
        let cat = |a: &[Tensor], b: &[Tensor]| -> Result<Vec<Tensor>> {
            a.iter()
                .zip(b)
                .map(|(x, y)| Ok(Tensor::cat(&[x, y], 1)?))
                .collect()
        };
        Ok(KvCache {
            k: cat(&self.k, &other.k)?,
            v: cat(&self.v, &other.v)?,
        })
    }
}

/// RoPE tables for the given positions: (cos, sin), each [tokens, head_dim / 2].
pub fn rope_tables(
    positions: &[u32],
    head_dim: usize,
    theta: f64,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    // f32 throughout, as the reference implementations compute the angles.
    let inv_freq: Vec<f32> = (0..half)
        .map(|i| 1.0 / (theta as f32).powf((2 * i) as f32 / head_dim as f32))
        .collect();
    let mut cos = Vec::with_capacity(positions.len() * half);
    let mut sin = Vec::with_capacity(positions.len() * half);
    for &p in positions {
        for f in &inv_freq {
            let a = p as f32 * f;
            cos.push(a.cos());
            sin.push(a.sin());
        }
    }
    let n = positions.len();
    Ok((
        Tensor::from_vec(cos, (n, half), device)?,
        Tensor::from_vec(sin, (n, half), device)?,
    ))
}
