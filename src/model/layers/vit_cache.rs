//! What the ViT keeps between chunks for temporal token reuse, and how a reused token
//! inherits from it ([`ReuseMode`]). The policy's reuse state ([`crate::model::reuse`])
//! holds one [`VitCache`] per session.

use candle_core::{DType, Tensor};

/// What a token that is not recomputed inherits from the cache, in every layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReuseMode {
    /// The paper: attention for the updated queries only, the MLP over all tokens.
    Attention,
    /// Updated tokens alone go through attention and MLP; the others inherit their
    /// cached layer output.
    Layer,
}

/// One ViT layer's cached rows, all [cameras * tokens, width].
#[derive(Debug, Clone)]
pub struct LayerCache {
    pub k: Tensor,
    pub v: Tensor,
    /// The attention output (`attention` mode) or the layer output (`layer` mode).
    pub inherited: Tensor,
}

#[derive(Debug, Clone)]
pub struct VitCache {
    pub layers: Vec<LayerCache>,
}

impl VitCache {
    pub fn size_bytes(&self) -> usize {
        self.layers
            .iter()
            .flat_map(|l| [&l.k, &l.v, &l.inherited])
            .map(|t| t.elem_count() * t.dtype().size_in_bytes())
            .sum()
    }
}

/// Cosine similarity of row i of `a` and `b` (both rows × width).
pub fn row_cosines(a: &[f32], b: &[f32], width: usize) -> Vec<f32> {
    a.chunks(width)
        .zip(b.chunks(width))
        .map(|(x, y)| {
            let (mut dot, mut nx, mut ny) = (0f32, 0f32, 0f32);
            for (p, q) in x.iter().zip(y) {
                dot += p * q;
                nx += p * p;
                ny += q * q;
            }
            dot / (nx.sqrt() * ny.sqrt()).max(1e-12)
        })
        .collect()
}

/// [`row_cosines`] of two [rows, width] tensors computed where they live: on a GPU only
/// the `rows` cosines cross to the host, not both key matrices.
pub fn row_cosines_on_device(a: &Tensor, b: &Tensor) -> candle_core::Result<Vec<f32>> {
    // Sums over a row in f32: half-precision caches would round the cosines near 1,
    // exactly where the selection and the drift rule look.
    let (a, b) = (&a.to_dtype(DType::F32)?, &b.to_dtype(DType::F32)?);
    let dot = (a * b)?.sum(1)?;
    let norms = (a.sqr()?.sum(1)?.sqrt()? * b.sqr()?.sum(1)?.sqrt()?)?;
    dot.div(&norms.clamp(1e-12f32, f32::INFINITY)?)?.to_vec1()
}
