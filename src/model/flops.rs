//! Analytic floating-point operation counts per stage (a multiply-add counts 2), for
//! the benchmark's GFLOP/s. Element-wise work (norms, softmax, GELU) is not counted.

use super::config::{ModelConfig, VisionConfig};
use super::reuse::ReuseMode;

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
        Some((u, ReuseMode::Full)) => (u as f64, u as f64),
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
fn gemma_layer(g: &super::config::GemmaConfig, t: f64, keys: f64, kv_only: bool) -> f64 {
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
    let layers = cfg.expert.depth as f64 * gemma_layer(&cfg.expert, s, keys, false);
    // action in/out projections and the time MLP (pi0's, the larger of the two variants).
    layers + 2.0 * s * d * w * 2.0 + 2.0 * s * 3.0 * w * w
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reuse_counts_less_than_full() {
        let cfg = ModelConfig::preset("small").unwrap();
        let full = vit(&cfg.vision, 512, 2, None);
        let att = vit(&cfg.vision, 512, 2, Some((103, ReuseMode::Attention)));
        let only = vit(&cfg.vision, 512, 2, Some((103, ReuseMode::Full)));
        assert!(only < att && att < full);
        // small: about 18 GFLOP for two cameras.
        assert!((full / 1e9 - 18.4).abs() < 1.0, "{}", full / 1e9);
        assert!(prefix(&cfg, 560) > expert_step(&cfg, 561) * 10.0);
        // Prefix reuse at rho 0.4: 2 x 103 image tokens + 48 language tokens of 560.
        let reuse = prefix_rows(&cfg, 254, 560);
        assert!(reuse < 0.5 * prefix(&cfg, 560) && reuse > 0.4 * prefix(&cfg, 560));
        assert_eq!(prefix_rows(&cfg, 560, 560), prefix(&cfg, 560));
    }
}
