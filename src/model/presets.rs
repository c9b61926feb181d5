//! The built-in presets: seeded weights at fixed dimensions.

use crate::model::config::{
    ExpertAttention, GemmaConfig, ModelConfig, SmolVlaConfig, Variant, VisionConfig,
};

/// The seeded presets: random weights at fixed dimensions, for speed and numerical checks
/// (their actions mean nothing). `pi0-random` / `pi05-random` have the real pi0 / pi0.5
/// dimensions (3.3 B parameters); `smolvla-random` has `lerobot/smolvla_base`'s (SmolVLM2-500M's
/// vision tower and first 16 text layers, an expert 0.75 as wide: 450 M parameters), and
/// `smolvla-tiny` SmolVLA's structure at test size.
pub const PRESETS: [&str; 6] = [
    "tiny",
    "small",
    "pi0-random",
    "pi05-random",
    "smolvla-tiny",
    "smolvla-random",
];

pub(crate) fn gemma(
    width: usize,
    depth: usize,
    mlp_dim: usize,
    heads: usize,
    kv: usize,
    hd: usize,
    vocab: usize,
) -> GemmaConfig {
    GemmaConfig {
        width,
        depth,
        mlp_dim,
        num_heads: heads,
        num_kv_heads: kv,
        head_dim: hd,
        vocab_size: vocab,
        rms_norm_eps: 1e-6,
        rope_theta: 10_000.0,
    }
}

/// A Llama-style (SmolLM2) stack of `g`'s dimensions: SmolVLM2's RMSNorm epsilon; RoPE at
/// LeRobot's base of 10,000, which its SmolVLA uses whatever the text config says.
pub(crate) fn llama(g: GemmaConfig) -> GemmaConfig {
    GemmaConfig {
        rms_norm_eps: 1e-5,
        ..g
    }
}

pub(crate) fn vision(
    image_size: usize,
    patch_size: usize,
    width: usize,
    depth: usize,
    mlp_dim: usize,
    heads: usize,
) -> VisionConfig {
    VisionConfig {
        image_size,
        patch_size,
        width,
        depth,
        mlp_dim,
        num_heads: heads,
        layer_norm_eps: 1e-6,
    }
}

pub(crate) fn cameras(names: &[&str]) -> Vec<String> {
    names.iter().map(|s| s.to_string()).collect()
}

fn default_seed() -> u64 {
    crate::model::config::DEFAULT_SEED
}

impl ModelConfig {
    /// A built-in preset by name.
    pub fn preset(name: &str) -> Option<ModelConfig> {
        let cfg = match name {
            // Test-sized: the whole Act runs in a few milliseconds.
            "tiny" => ModelConfig {
                name: "tiny".into(),
                variant: Variant::Pi0,
                vision: vision(32, 4, 32, 2, 64, 2),
                vlm: gemma(64, 2, 128, 2, 1, 32, 320),
                expert: gemma(32, 2, 64, 2, 1, 32, 0),
                action_horizon: 10,
                action_dim: 8,
                state_dim: 8,
                max_prompt_tokens: 32,
                cameras: cameras(&["base_0_rgb", "left_wrist_0_rgb"]),
                smolvla: None,
                init_seed: default_seed(),
            },
            // pi0's proportions and token counts at a size this CPU runs several times a second.
            "small" => ModelConfig {
                name: "small".into(),
                variant: Variant::Pi0,
                vision: vision(224, 14, 384, 9, 1536, 6),
                vlm: gemma(512, 6, 4096, 4, 1, 128, 1024),
                expert: gemma(256, 6, 1024, 4, 1, 128, 0),
                action_horizon: 50,
                action_dim: 32,
                state_dim: 32,
                max_prompt_tokens: 48,
                cameras: cameras(&["base_0_rgb", "left_wrist_0_rgb"]),
                smolvla: None,
                init_seed: default_seed(),
            },
            "pi0-random" | "pi05-random" => {
                let pi05 = name == "pi05-random";
                ModelConfig {
                    name: name.into(),
                    variant: if pi05 { Variant::Pi05 } else { Variant::Pi0 },
                    vision: vision(224, 14, 1152, 27, 4304, 16),
                    vlm: gemma(2048, 18, 16384, 8, 1, 256, 257_152),
                    expert: gemma(1024, 18, 4096, 8, 1, 256, 0),
                    action_horizon: 50,
                    action_dim: 32,
                    state_dim: 32,
                    max_prompt_tokens: if pi05 { 200 } else { 48 },
                    cameras: cameras(&["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]),
                    smolvla: None,
                    init_seed: default_seed(),
                }
            }
            // SmolVLA's structure at test size: grouped-query attention, a 2 x 2 pixel
            // shuffle, an odd number of layers with every other one cross-attending.
            "smolvla-tiny" => ModelConfig {
                name: name.into(),
                variant: Variant::SmolVla,
                vision: vision(32, 4, 32, 2, 64, 2),
                vlm: llama(gemma(64, 3, 128, 4, 2, 16, 320)),
                expert: llama(gemma(48, 3, 256, 4, 2, 16, 0)),
                action_horizon: 10,
                action_dim: 8,
                state_dim: 8,
                max_prompt_tokens: 32,
                cameras: cameras(&["observation.images.top", "observation.images.wrist"]),
                smolvla: Some(SmolVlaConfig {
                    scale_factor: 2,
                    attention_mode: ExpertAttention::CrossAttn,
                    self_attn_every_n_layers: 2,
                }),
                init_seed: default_seed(),
            },
            // lerobot/smolvla_base: SmolVLM2-500M-Video-Instruct's SigLIP (512 px, 16 px
            // patches) and first 16 of its 32 text layers, the expert 0.75 as wide with
            // LeRobot's MLP size for it, three cameras.
            "smolvla-random" => ModelConfig {
                name: name.into(),
                variant: Variant::SmolVla,
                vision: vision(512, 16, 768, 12, 3072, 12),
                vlm: llama(gemma(960, 16, 2560, 15, 5, 64, 49_280)),
                expert: llama(gemma(720, 16, 2048, 15, 5, 64, 0)),
                action_horizon: 50,
                action_dim: 32,
                state_dim: 32,
                max_prompt_tokens: 48,
                cameras: cameras(&[
                    "observation.images.camera1",
                    "observation.images.camera2",
                    "observation.images.camera3",
                ]),
                smolvla: Some(SmolVlaConfig {
                    scale_factor: 4,
                    attention_mode: ExpertAttention::CrossAttn,
                    self_attn_every_n_layers: 2,
                }),
                init_seed: default_seed(),
            },
            _ => return None,
        };
        Some(cfg)
    }
}
