//! Analytic floating-point operation counts per stage (a multiply-add counts 2), for
//! the benchmark's GFLOP/s. Element-wise work (norms, softmax, GELU) is not counted.

use crate::model::config::{ModelConfig, Variant, VisionConfig};
use crate::model::reuse::ReuseMode;

/// Floating-point operations of the ViT stage (multiply-add = 2), for GFLOP/s reports.
pub fn vit(
    cfg: &VisionConfig,
    out_width: usize,
    cameras: usize,
    updated_per_image: Option<(usize, ReuseMode)>,
) -> f64 {
    let n = cfg.tokens_per_image() as f64;
    let c = cameras as f64;
    let w = cfg.width as f64;
    let m = cfg.mlp_dim as f64;
    let embed = 2.0 * c * n * cfg.patch_features() as f64 * w;
    let head = 2.0 * c * n * w * out_width as f64;
    let (u, mlp_rows) = match updated_per_image {
        None => (n, n),
        Some((u, ReuseMode::Attention)) => (u as f64, n),
        Some((u, ReuseMode::Layer)) => (u as f64, u as f64),
    };
    let select = if updated_per_image.is_some() {
        2.0 * c * n * w * w
    } else {
        0.0
    };
    // q/k/v and out projections for the updated rows, attention of those queries against
    // all N keys, and the MLP over `mlp_rows`.
    let per_layer =
        c * (2.0 * u * w * 3.0 * w + 2.0 * u * w * w + 4.0 * u * n * w + 4.0 * mlp_rows * w * m);
    embed + select + cfg.depth as f64 * per_layer + head
}

/// One Gemma layer over `t` query tokens attending to `keys` tokens; `kv_only` for the
/// prefix's last layer, whose outputs are never used.
fn gemma_layer(g: &crate::model::config::GemmaConfig, t: f64, keys: f64, kv_only: bool) -> f64 {
    let (w, hd) = (g.width as f64, g.head_dim as f64);
    let (h, kv, m) = (g.num_heads as f64, g.num_kv_heads as f64, g.mlp_dim as f64);
    let kv_proj = 2.0 * t * w * 2.0 * kv * hd;
    if kv_only {
        return kv_proj;
    }
    kv_proj
        + 2.0 * t * w * h * hd
        + 4.0 * t * keys * h * hd
        + 2.0 * t * h * hd * w
        + 6.0 * t * w * m
}

/// The prefix LLM over `tokens` prefix tokens (image + language).
pub fn prefix(cfg: &ModelConfig, tokens: usize) -> f64 {
    prefix_rows(cfg, tokens, tokens)
}

/// The prefix LLM recomputing `rows` of its `tokens` tokens (prefix reuse: the image
/// tokens the ViT recomputed plus the language tokens), attending to all `tokens`.
pub fn prefix_rows(cfg: &ModelConfig, rows: usize, tokens: usize) -> f64 {
    let depth = cfg.vlm.depth;
    (0..depth)
        .map(|i| gemma_layer(&cfg.vlm, rows as f64, tokens as f64, i + 1 == depth))
        .sum()
}

/// One velocity evaluation of the action expert against `context` frozen tokens.
pub fn expert_step(cfg: &ModelConfig, context: usize) -> f64 {
    let s = cfg.action_horizon as f64;
    let (w, d) = (cfg.expert.width as f64, cfg.action_dim as f64);
    let keys = context as f64 + s;
    let g = &cfg.expert;
    let layers: f64 = (0..g.depth)
        .map(|i| match cfg.smolvla {
            // A cross-attending layer: queries, scores against the context alone (its
            // keys and values are projected once a chunk), the output and the MLP.
            Some(m) if m.cross_layer(i) => {
                let (w, hd, h, m) = (
                    g.width as f64,
                    g.head_dim as f64,
                    g.num_heads as f64,
                    g.mlp_dim as f64,
                );
                4.0 * s * w * h * hd + 4.0 * s * context as f64 * h * hd + 6.0 * s * w * m
            }
            _ => gemma_layer(g, s, keys, false),
        })
        .sum();
    let io = 2.0 * s * d * w * 2.0;
    let time = match cfg.variant {
        // Every action token's [2w -> w] and [w -> w] time MLP.
        Variant::Pi0 | Variant::SmolVla => 2.0 * s * 3.0 * w * w,
        // The time MLP's two [w -> w] layers on the one time embedding, and the adaRMS
        // modulation [w -> 3w] of each norm (two per layer and the final one) from it.
        Variant::Pi05 => {
            let norms = 2.0 * cfg.expert.depth as f64 + 1.0;
            2.0 * 2.0 * w * w + norms * 2.0 * w * 3.0 * w
        }
    };
    layers + io + time
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every count of `tiny` by hand, layer by layer (multiply-add = 2): vision width 32,
    /// 2 layers, MLP 64, 8 x 8 patches of 4 x 4 px; VLM width 64, 2 layers, MLP 128, 2 heads
    /// and 1 KV head of 32; expert width 32, 2 layers, MLP 64, 2 heads and 1 KV head of 32;
    /// horizon 10, action dim 8.
    #[test]
    fn tiny_counts_match_a_hand_count() {
        let cfg = ModelConfig::preset("tiny").unwrap();
        // ViT, one camera, 64 tokens: patch embedding 64 x 48 -> 32; per layer q/k/v
        // 64 x 32 -> 96, attention scores and values 2 x 64 x 64 x 32, out 64 x 32 -> 32,
        // MLP 64 x 32 -> 64 -> 32; the projector 64 x 32 -> 64.
        let embed = 2 * 64 * 48 * 32;
        let layer =
            2 * 64 * 32 * 96 + 2 * (2 * 64 * 64 * 32) + 2 * 64 * 32 * 32 + 2 * (2 * 64 * 32 * 64);
        let projector = 2 * 64 * 32 * 64;
        assert_eq!(
            vit(&cfg.vision, 64, 1, None),
            (embed + 2 * layer + projector) as f64
        );
        // Attention-mode reuse of 26 tokens: their q/k/v, out and attention against all
        // 64 keys; the MLP still over all 64; plus the selection's 64 x 32 x 32.
        let reuse_layer =
            2 * 26 * 32 * 96 + 2 * (2 * 26 * 64 * 32) + 2 * 26 * 32 * 32 + 2 * (2 * 64 * 32 * 64);
        let select = 2 * 64 * 32 * 32;
        assert_eq!(
            vit(&cfg.vision, 64, 1, Some((26, ReuseMode::Attention))),
            (embed + select + 2 * reuse_layer + projector) as f64
        );

        // Prefix of 160 tokens: layer 0 in full (q 64 -> 64, k/v 64 -> 32 each, scores and
        // values 2 x 160 x 160 x 64, out 64 -> 64, gate/up 64 -> 256, down 128 -> 64); the
        // last layer only its k/v.
        let t = 160;
        let kv = 2 * t * 64 * 64;
        let full = kv
            + 2 * t * 64 * 64
            + 2 * (2 * t * t * 64)
            + 2 * t * 64 * 64
            + 2 * t * 64 * 256
            + 2 * t * 128 * 64;
        assert_eq!(prefix(&cfg, t), (full + kv) as f64);

        // Expert step against 161 context tokens (the prefix and pi0's state token): 10
        // action tokens, keys 171; per layer q 32 -> 64, k/v 32 -> 64 together, scores and
        // values 2 x 10 x 171 x 64, out 64 -> 32, gate/up 32 -> 128, down 64 -> 32; action
        // in 8 -> 32 and out 32 -> 8; pi0's time MLP per token 64 -> 32 -> 32.
        let s = 10;
        let layer = 2 * s * 32 * 64
            + 2 * s * 32 * 64
            + 2 * (2 * s * 171 * 64)
            + 2 * s * 64 * 32
            + 2 * s * 32 * 128
            + 2 * s * 64 * 32;
        let io = 2 * s * 8 * 32 * 2;
        let time = 2 * s * 64 * 32 + 2 * s * 32 * 32;
        assert_eq!(expert_step(&cfg, 161), (2 * layer + io + time) as f64);
        assert_eq!(expert_step(&cfg, 161), 1_438_720.0);

        // pi0.5's time MLP runs once, 32 -> 32 -> 32, and modulates 5 norms, 32 -> 96 each.
        let pi05 = ModelConfig {
            variant: Variant::Pi05,
            ..cfg.clone()
        };
        let time = 2 * (2 * 32 * 32) + 5 * (2 * 32 * 96);
        assert_eq!(
            expert_step(&pi05, 160),
            (2 * (layer - 2 * (2 * s * 64)) + io + time) as f64
        );
    }

    #[test]
    fn reuse_counts_less_than_full() {
        let cfg = ModelConfig::preset("small").unwrap();
        let full = vit(&cfg.vision, 512, 2, None);
        let att = vit(&cfg.vision, 512, 2, Some((103, ReuseMode::Attention)));
        let only = vit(&cfg.vision, 512, 2, Some((103, ReuseMode::Layer)));
        assert!(only < att && att < full);
        // small, two cameras: 256 tokens each (224 px, patch 14: 588 features), width 384,
        // MLP 1536, depth 9, projected to 512. Per layer and camera: q/k/v 2·256·384·1152
        // + out 2·256·384·384 + attention 4·256·256·384 + MLP 4·256·384·1536
        // = 1,006,632,960; so 9 · 2 · that + embedding 2·2·256·588·384 (231,211,008) +
        // projector 2·2·256·384·512 (201,326,592).
        assert_eq!(full, 18_551_930_880.0, "{}", full / 1e9);
        assert!(prefix(&cfg, 560) > expert_step(&cfg, 561) * 10.0);
        // Prefix reuse at rho 0.4: 2 x 103 image tokens + 48 language tokens of 560.
        let reuse = prefix_rows(&cfg, 254, 560);
        assert!(reuse < 0.5 * prefix(&cfg, 560) && reuse > 0.4 * prefix(&cfg, 560));
        assert_eq!(prefix_rows(&cfg, 560, 560), prefix(&cfg, 560));
    }
}
