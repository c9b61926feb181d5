//! Model configuration (`config.json`) and the built-in presets.

use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::model::error::{ModelError, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// pi0: a state token in the suffix, time mixed into the action tokens by an MLP.
    Pi0,
    /// pi0.5: the state is discretised into the prompt, time conditions adaRMS norms.
    Pi05,
}

/// SigLIP vision tower.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
}

impl VisionConfig {
    pub fn tokens_per_image(&self) -> usize {
        let side = self.image_size / self.patch_size;
        side * side
    }
    pub fn head_dim(&self) -> usize {
        self.width / self.num_heads
    }
    pub fn patch_features(&self) -> usize {
        3 * self.patch_size * self.patch_size
    }
}

/// A Gemma decoder stack (the prefix VLM or the action expert).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GemmaConfig {
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
    /// Only the VLM embeds tokens; the expert's value is ignored.
    #[serde(default)]
    pub vocab_size: usize,
    #[serde(default = "default_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "default_rope_theta")]
    pub rope_theta: f64,
}

fn default_eps() -> f64 {
    1e-6
}
fn default_rope_theta() -> f64 {
    10_000.0
}
fn default_seed() -> u64 {
    0x5eed
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub name: String,
    pub variant: Variant,
    pub vision: VisionConfig,
    pub vlm: GemmaConfig,
    pub expert: GemmaConfig,
    pub action_horizon: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    pub max_prompt_tokens: usize,
    pub cameras: Vec<String>,
    /// Seed of the deterministic initialisation used when no weights file is given.
    #[serde(default = "default_seed")]
    pub init_seed: u64,
}

/// The seeded presets: random weights at fixed dimensions, for speed and numerical checks
/// (their actions mean nothing). `pi0-random` / `pi05-random` have the real pi0 / pi0.5
/// dimensions (3.3 B parameters).
pub const PRESETS: [&str; 4] = ["tiny", "small", "pi0-random", "pi05-random"];

fn gemma(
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

fn vision(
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

fn cameras(names: &[&str]) -> Vec<String> {
    names.iter().map(|s| s.to_string()).collect()
}

/// Whether the model camera `camera` answers to `name`: its own name, or `X` for a
/// LeRobot camera `observation.images.X`.
pub fn camera_answers_to(camera: &str, name: &str) -> bool {
    camera == name || camera.strip_prefix("observation.images.") == Some(name)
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
                    init_seed: default_seed(),
                }
            }
            _ => return None,
        };
        Some(cfg)
    }

    pub fn from_json_file(path: &Path) -> Result<ModelConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
        let cfg: ModelConfig = serde_json::from_str(&text)
            .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("config serialises")
    }

    /// Checks the relations the forward pass relies on.
    pub fn validate(&self) -> Result<()> {
        let err = |m: String| Err(ModelError::Config(m));
        let v = &self.vision;
        if v.patch_size == 0 || !v.image_size.is_multiple_of(v.patch_size) {
            return err(format!(
                "vision.image_size {} is not a multiple of vision.patch_size {}",
                v.image_size, v.patch_size
            ));
        }
        if v.num_heads == 0 || !v.width.is_multiple_of(v.num_heads) {
            return err(format!(
                "vision.width {} is not a multiple of vision.num_heads {}",
                v.width, v.num_heads
            ));
        }
        for (name, g) in [("vlm", &self.vlm), ("expert", &self.expert)] {
            if g.num_kv_heads == 0 || g.num_heads % g.num_kv_heads != 0 {
                return err(format!(
                    "{name}.num_heads {} is not a multiple of {name}.num_kv_heads {}",
                    g.num_heads, g.num_kv_heads
                ));
            }
            if g.head_dim % 2 != 0 {
                return err(format!(
                    "{name}.head_dim {} must be even for RoPE",
                    g.head_dim
                ));
            }
            if g.depth == 0 || g.width == 0 {
                return err(format!("{name}: width and depth must be positive"));
            }
        }
        if self.vlm.depth != self.expert.depth {
            return err(format!("vlm.depth {} and expert.depth {} must match: the expert attends to every VLM layer", self.vlm.depth, self.expert.depth));
        }
        if self.vlm.num_kv_heads != self.expert.num_kv_heads
            || self.vlm.head_dim != self.expert.head_dim
        {
            return err(
                "vlm and expert must share num_kv_heads and head_dim (joint attention)".into(),
            );
        }
        if self.vlm.vocab_size == 0 {
            return err("vlm.vocab_size must be positive".into());
        }
        if !self.expert.width.is_multiple_of(2) {
            return err("expert.width must be even (sinusoidal time embedding)".into());
        }
        if self.cameras.is_empty() {
            return err("cameras must name at least one camera".into());
        }
        if self.action_horizon == 0
            || self.action_dim == 0
            || self.state_dim == 0
            || self.max_prompt_tokens == 0
        {
            return err(
                "action_horizon, action_dim, state_dim and max_prompt_tokens must be positive"
                    .into(),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_round_trip_through_json() {
        for name in PRESETS {
            let cfg = ModelConfig::preset(name).unwrap();
            cfg.validate().unwrap();
            let back: ModelConfig = serde_json::from_str(&cfg.to_json()).unwrap();
            assert_eq!(back, cfg);
        }
        assert!(ModelConfig::preset("nope").is_none());
    }

    #[test]
    fn small_has_pi0_token_counts() {
        let cfg = ModelConfig::preset("small").unwrap();
        assert_eq!(cfg.vision.tokens_per_image(), 256);
        assert_eq!(cfg.cameras.len(), 2);
        assert_eq!((cfg.action_horizon, cfg.action_dim), (50, 32));
    }

    #[test]
    fn validation_names_the_bad_field() {
        let mut cfg = ModelConfig::preset("tiny").unwrap();
        cfg.vision.patch_size = 5;
        let msg = cfg.validate().unwrap_err().to_string();
        assert!(msg.contains("vision.patch_size"), "{msg}");
        let mut cfg = ModelConfig::preset("tiny").unwrap();
        cfg.expert.depth = 3;
        assert!(cfg
            .validate()
            .unwrap_err()
            .to_string()
            .contains("expert.depth"));
    }
}
