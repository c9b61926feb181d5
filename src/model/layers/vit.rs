//! SigLIP vision tower with temporal token reuse, plus the projection into the prefix:
//! pi0's multi-modal projector, or SmolVLA's connector (a pixel shuffle, then a projection
//! without bias).
//!
//! All activations are kept as rows: [cameras * tokens, width]. Linear weights are stored
//! transposed ([in, out], contiguous) and q/k/v are fused into one matmul; the query part
//! is pre-scaled by 1/sqrt(head_dim) so attention needs no separate scaling pass.

use candle_core::{DType, Tensor, D};

use crate::model::config::VisionConfig;
use crate::model::error::{ModelError, Result};
use crate::model::kernels::attention;
use crate::model::kernels::elementwise;
use crate::model::kernels::linear as dense;
use crate::model::kernels::linear::transposed;
use crate::model::kernels::path::Compute;
use crate::model::layers::tensors::VitTensors;
use crate::model::layers::vit_cache::{
    row_cosines, row_cosines_on_device, LayerCache, ReuseMode, VitCache,
};

struct VitLayer {
    ln1: (Tensor, Tensor),
    ln2: (Tensor, Tensor),
    w_qkv: Tensor,
    b_qkv: Tensor,
    /// Unscaled key projection, for the first layer's similarity test over all tokens.
    w_k: Tensor,
    b_k: Tensor,
    w_o: Tensor,
    b_o: Tensor,
    w_fc1: Tensor,
    b_fc1: Tensor,
    w_fc2: Tensor,
    b_fc2: Tensor,
}

/// Per-layer results of a full pass that a reuse chunk needs later.
struct LayerOut {
    out: Tensor,
    k: Tensor,
    v: Tensor,
    /// The attention block's projected output, kept for `attention`-mode reuse.
    attn: Option<Tensor>,
}

pub struct Vit {
    cfg: VisionConfig,
    patch_w: Tensor,
    patch_b: Tensor,
    pos: Tensor,
    layers: Vec<VitLayer>,
    post_ln: (Tensor, Tensor),
    proj_w: Tensor,
    proj_b: Option<Tensor>,
    /// SmolVLA's pixel-shuffle scale factor; 1: none (pi0).
    shuffle: usize,
}

impl Vit {
    /// Builds the tower from its declared tensors (see [`VitTensors`]): linear weights
    /// transposed, q/k/v fused, the query part scaled by 1/sqrt(head_dim) in f32 and then
    /// cast to `dt`. `connector`: SmolVLA's pixel-shuffle factor and the scale its prefix
    /// multiplies image tokens by (sqrt of the VLM width), folded into the projection.
    pub fn build(
        t: VitTensors<Tensor>,
        cfg: &VisionConfig,
        connector: Option<(usize, f64)>,
        dt: DType,
    ) -> Result<Vit> {
        let d = cfg.width;
        let scale = 1.0 / (cfg.head_dim() as f64).sqrt();
        let mut layers = Vec::with_capacity(cfg.depth);
        for l in t.layers {
            let (qw, qb) = (
                (l.q.weight * scale)?.to_dtype(dt)?,
                (l.q.bias * scale)?.to_dtype(dt)?,
            );
            let (k, v, o) = (l.k, l.v, l.o);
            layers.push(VitLayer {
                ln1: l.ln1,
                ln2: l.ln2,
                w_qkv: transposed(&Tensor::cat(&[&qw, &k.weight, &v.weight], 0)?)?,
                b_qkv: Tensor::cat(&[&qb, &k.bias, &v.bias], 0)?,
                w_k: transposed(&k.weight)?,
                b_k: k.bias,
                w_o: transposed(&o.weight)?,
                b_o: o.bias,
                w_fc1: transposed(&l.fc1.weight)?,
                b_fc1: l.fc1.bias,
                w_fc2: transposed(&l.fc2.weight)?,
                b_fc2: l.fc2.bias,
            });
        }
        let p = cfg.patch_size;
        Ok(Vit {
            cfg: cfg.clone(),
            patch_w: transposed(&t.patch_w.reshape((d, 3 * p * p))?)?,
            patch_b: t.patch_b,
            pos: t.pos,
            layers,
            post_ln: t.post_ln,
            proj_w: match connector {
                Some((_, scale)) => transposed(&(t.projector * scale)?)?,
                None => transposed(&t.projector)?,
            },
            proj_b: t.projector_bias,
            shuffle: connector.map_or(1, |(f, _)| f),
        })
    }

    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }

    fn layer_norm(&self, c: Compute, x: &Tensor, (w, b): &(Tensor, Tensor)) -> Result<Tensor> {
        Ok(elementwise::layer_norm(
            c,
            x,
            w,
            b,
            self.cfg.layer_norm_eps as f32,
        )?)
    }

    /// Patch embedding plus position embedding: patches [C*N, 3*p*p] -> [C*N, width].
    fn embed(&self, c: Compute, patches: &Tensor, cameras: usize) -> Result<Tensor> {
        let x = dense::linear(c, patches, &self.patch_w, Some(&self.patch_b), None)?;
        let n = self.cfg.tokens_per_image();
        let x = x
            .reshape((cameras, n, self.cfg.width))?
            .broadcast_add(&self.pos)?;
        Ok(x.reshape((cameras * n, self.cfg.width))?)
    }

    fn attention(
        &self,
        c: Compute,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        cameras: usize,
    ) -> Result<Tensor> {
        Ok(attention::token_major(
            c,
            q,
            k,
            v,
            cameras,
            self.cfg.num_heads,
        )?)
    }

    fn mlp(&self, c: Compute, layer: &VitLayer, h: &Tensor) -> Result<Tensor> {
        let n = self.layer_norm(c, h, &layer.ln2)?;
        let a = dense::linear_gelu(c, &n, &layer.w_fc1, &layer.b_fc1)?;
        Ok(dense::linear(
            c,
            &a,
            &layer.w_fc2,
            Some(&layer.b_fc2),
            Some(h),
        )?)
    }

    fn split_qkv(&self, qkv: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let d = self.cfg.width;
        Ok((
            qkv.narrow(D::Minus1, 0, d)?,
            qkv.narrow(D::Minus1, d, d)?,
            qkv.narrow(D::Minus1, 2 * d, d)?,
        ))
    }

    /// The attention block's output projection plus the residual `x`, and the projection
    /// alone when `keep` (what `attention`-mode reuse inherits); without it the residual
    /// is accumulated in the same gemm.
    fn attention_out(
        &self,
        c: Compute,
        layer: &VitLayer,
        attended: &Tensor,
        x: &Tensor,
        keep: bool,
    ) -> Result<(Tensor, Option<Tensor>)> {
        if keep {
            let attn = dense::linear(c, attended, &layer.w_o, Some(&layer.b_o), None)?;
            return Ok(((x + &attn)?, Some(attn)));
        }
        let h = dense::linear(c, attended, &layer.w_o, Some(&layer.b_o), Some(x))?;
        Ok((h, None))
    }

    /// `k` and `v` come back as column views of the fused qkv matrix; a caller that keeps
    /// them makes them contiguous. `attn` is kept with `keep_attn`.
    fn layer_full(
        &self,
        c: Compute,
        layer: &VitLayer,
        x: &Tensor,
        cameras: usize,
        keep_attn: bool,
    ) -> Result<LayerOut> {
        let h = self.layer_norm(c, x, &layer.ln1)?;
        let qkv = dense::linear(c, &h, &layer.w_qkv, Some(&layer.b_qkv), None)?;
        let (q, k, v) = self.split_qkv(&qkv)?;
        let attended = self.attention(c, &q, &k, &v, cameras)?;
        let (h, attn) = self.attention_out(c, layer, &attended, x, keep_attn)?;
        let out = self.mlp(c, layer, &h)?;
        Ok(LayerOut { out, k, v, attn })
    }

    /// SmolVLA's pixel shuffle over [C * N, width] rows: each camera's s x s blocks of
    /// patches become one token, its features the block's patches row by row (Idefics3's
    /// connector): token (I, J) = [x(I s + b, J s + a) for b in 0..s for a in 0..s].
    fn pixel_shuffle(&self, x: &Tensor) -> Result<Tensor> {
        let s = self.shuffle;
        let side = self.cfg.image_size / self.cfg.patch_size;
        let (rows, d) = x.dims2()?;
        // [C, I, b, J, a, d] as [C * I, b, J, (a, d)], then b and J swapped.
        let x = x.reshape((rows / side / s, s, side / s, s * d))?;
        Ok(x.transpose(1, 2)?
            .contiguous()?
            .reshape((rows / (s * s), s * s * d))?)
    }

    fn head(&self, c: Compute, x: &Tensor) -> Result<Tensor> {
        let x = self.layer_norm(c, x, &self.post_ln)?;
        let x = match self.shuffle {
            1 => x,
            _ => self.pixel_shuffle(&x)?,
        };
        Ok(dense::linear(
            c,
            &x,
            &self.proj_w,
            self.proj_b.as_ref(),
            None,
        )?)
    }

    /// Every token through every layer. With `mode`, also returns the reference a later
    /// reuse chunk needs.
    pub fn forward_full(
        &self,
        c: Compute,
        patches: &Tensor,
        cameras: usize,
        mode: Option<ReuseMode>,
    ) -> Result<(Tensor, Option<VitCache>)> {
        let mut x = self.embed(c, patches, cameras)?;
        let mut cache = mode.map(|_| VitCache {
            layers: Vec::with_capacity(self.layers.len()),
        });
        for layer in &self.layers {
            let keep_attn = mode == Some(ReuseMode::Attention);
            let o = self.layer_full(c, layer, &x, cameras, keep_attn)?;
            if let (Some(reference), Some(m)) = (cache.as_mut(), mode) {
                let inherited = match m {
                    ReuseMode::Attention => o.attn.expect("kept in attention mode"),
                    ReuseMode::Layer => o.out.clone(),
                };
                reference.layers.push(LayerCache {
                    k: o.k.contiguous()?,
                    v: o.v.contiguous()?,
                    inherited,
                });
            }
            x = o.out;
        }
        Ok((self.head(c, &x)?, cache))
    }

    /// The first step of a planned reuse chunk: the embedded patches and the cosine of
    /// every token's fresh first-layer key to the cache's reference, [C*N].
    pub fn key_similarities(
        &self,
        c: Compute,
        patches: &Tensor,
        cameras: usize,
        cache: &VitCache,
    ) -> Result<(Tensor, Vec<f32>)> {
        let n = self.cfg.tokens_per_image();
        if cache.layers.len() != self.layers.len() || cache.layers[0].k.dim(0)? != cameras * n {
            return Err(ModelError::Config(
                "reuse cache does not match the ViT".into(),
            ));
        }
        let x0 = self.embed(c, patches, cameras)?;
        let layer = &self.layers[0];
        let k1 = dense::linear(
            c,
            &self.layer_norm(c, &x0, &layer.ln1)?,
            &layer.w_k,
            Some(&layer.b_k),
            None,
        )?;
        let old = &cache.layers[0].k;
        let sims = if k1.device().is_cpu() && k1.dtype() == DType::F32 && c.fast().is_some() {
            let fresh: Vec<f32> = k1.flatten_all()?.to_vec1()?;
            row_cosines(&fresh, &old.flatten_all()?.to_vec1()?, self.cfg.width)
        } else {
            row_cosines_on_device(&k1, old)?
        };
        Ok((x0, sims))
    }

    /// A reuse chunk: recomputes the tokens `rows` (into the [C*N] rows; the same number
    /// per camera, camera by camera, as `reuse::select_rows` gives) in every layer against
    /// the cached K/V, updating `cache` in place with the recomputed rows. `x0` is the
    /// embedding `key_similarities` returned.
    pub fn forward_reuse(
        &self,
        c: Compute,
        x0: Tensor,
        rows: &[u32],
        cameras: usize,
        mode: ReuseMode,
        cache: &mut VitCache,
    ) -> Result<Tensor> {
        let n = self.cfg.tokens_per_image();
        let per_camera = rows.len() / cameras.max(1);
        let grouped = rows.len() == per_camera * cameras
            && rows
                .iter()
                .enumerate()
                .all(|(j, &r)| r as usize / n == j / per_camera.max(1));
        if cache.layers.len() != self.layers.len() || x0.dim(0)? != cameras * n || !grouped {
            return Err(ModelError::Config(
                "reuse cache does not match the ViT".into(),
            ));
        }
        let index = Tensor::new(rows, x0.device())?;
        // attention mode carries every token's hidden state; layer mode only the updated rows.
        let mut x = match mode {
            ReuseMode::Attention => x0,
            ReuseMode::Layer => x0.index_select(&index, 0)?,
        };
        for (layer, lc) in self.layers.iter().zip(cache.layers.iter_mut()) {
            let xu = match mode {
                ReuseMode::Attention => x.index_select(&index, 0)?,
                ReuseMode::Layer => x.clone(),
            };
            let qkv = dense::linear(
                c,
                &self.layer_norm(c, &xu, &layer.ln1)?,
                &layer.w_qkv,
                Some(&layer.b_qkv),
                None,
            )?;
            let (q, k, v) = self.split_qkv(&qkv)?;
            lc.k = elementwise::scatter_rows(c, &lc.k, rows, &k.contiguous()?)?;
            lc.v = elementwise::scatter_rows(c, &lc.v, rows, &v.contiguous()?)?;
            let attended = self.attention(c, &q, &lc.k, &lc.v, cameras)?;
            x = match mode {
                ReuseMode::Attention => {
                    let attn_u = dense::linear(c, &attended, &layer.w_o, Some(&layer.b_o), None)?;
                    lc.inherited = elementwise::scatter_rows(c, &lc.inherited, rows, &attn_u)?;
                    self.mlp(c, layer, &(&x + &lc.inherited)?)?
                }
                ReuseMode::Layer => {
                    let (h, _) = self.attention_out(c, layer, &attended, &xu, false)?;
                    let out_u = self.mlp(c, layer, &h)?;
                    lc.inherited = elementwise::scatter_rows(c, &lc.inherited, rows, &out_u)?;
                    out_u
                }
            };
        }
        let last = match mode {
            ReuseMode::Attention => x,
            ReuseMode::Layer => cache.layers.last().expect("depth > 0").inherited.clone(),
        };
        self.head(c, &last)
    }
}
