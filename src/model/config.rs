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
    /// SmolVLA: SigLIP with a pixel-shuffle connector, a Llama-style prefix whose last
    /// token is the state, and an expert that cross-attends to the prefix (see
    /// [`SmolVlaConfig`]).
    SmolVla,
}

/// How SmolVLA's action expert layers reach the prefix (LeRobot's `attention_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExpertAttention {
    /// Layers attend to the prefix layer's keys and values through their own K/V
    /// projections (queries only from the action tokens), but for every
    /// `self_attn_every_n_layers`-th, which attends jointly over [prefix; actions].
    CrossAttn,
    /// Every layer attends jointly over [prefix; actions].
    SelfAttn,
}

/// What SmolVLA adds to the dimensions the families share.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SmolVlaConfig {
    /// The connector's pixel shuffle: each `scale_factor` x `scale_factor` block of patch
    /// tokens becomes one prefix token of `scale_factor^2` x the vision width.
    pub scale_factor: usize,
    pub attention_mode: ExpertAttention,
    /// With `cross_attn`, the layers 0, n, 2n, ... attend jointly; 0: none does.
    pub self_attn_every_n_layers: usize,
}

impl SmolVlaConfig {
    /// Whether expert layer `i` cross-attends (LeRobot's rule in `SmolVLMWithExpertModel`).
    pub fn cross_layer(&self, i: usize) -> bool {
        let n = self.self_attn_every_n_layers;
        self.attention_mode == ExpertAttention::CrossAttn && !(n > 0 && i.is_multiple_of(n))
    }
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
/// The presets' `init_seed`, and a config file's when it names none.
pub const DEFAULT_SEED: u64 = 0x5eed;

fn default_seed() -> u64 {
    DEFAULT_SEED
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
    /// SmolVLA's connector and expert layout; absent for the pi0 family.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub smolvla: Option<SmolVlaConfig>,
    /// Seed of the deterministic initialisation used when no weights file is given.
    #[serde(default = "default_seed")]
    pub init_seed: u64,
}

/// The largest value each dimension may take: far above pi0 / pi0.5's (widths up to 2048,
/// MLPs up to 16384, a 257152-token vocabulary, 27 layers, 16 heads, 3 cameras of 256 tokens,
/// a 50-action horizon of 32 dimensions, 200 prompt tokens), and low enough that no product
/// the model forms of two of them overflows, so a mistyped `config.json` is refused naming
/// the field before anything is allocated. What the weights would take in memory as a whole
/// is bounded apart from these (`crate::model::load::memory`).
pub mod limits {
    /// A width, an MLP's hidden size, the vocabulary, a head's width and the query
    /// projection's rows (heads x head width).
    pub const FEATURES: usize = 1 << 20;
    /// Layers in a stack.
    pub const DEPTH: usize = 1024;
    /// Attention heads (and K/V heads) of a stack.
    pub const HEADS: usize = 1024;
    /// An image's side and a patch's, in pixels.
    pub const IMAGE_SIZE: usize = 4096;
    pub const CAMERAS: usize = 16;
    pub const ACTION_HORIZON: usize = 1024;
    /// `action_dim` and `state_dim`.
    pub const ROBOT_DIM: usize = 4096;
    pub const PROMPT_TOKENS: usize = 8192;
    /// Every token of one Act (see [`super::ModelConfig::sequence_tokens`]): the attention
    /// scores grow with its square.
    pub const SEQUENCE: usize = 8192;
}

/// Whether the model camera `camera` answers to `name`: its own name, or `X` for a
/// LeRobot camera `observation.images.X`.
pub fn camera_answers_to(camera: &str, name: &str) -> bool {
    camera == name || camera.strip_prefix("observation.images.") == Some(name)
}

impl ModelConfig {
    pub fn from_json_file(path: &Path) -> Result<ModelConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
        let cfg: ModelConfig = serde_json::from_str(&text)
            .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
        cfg.validate().map_err(|e| match e {
            ModelError::Config(m) => ModelError::Config(format!("{}: {m}", path.display())),
            e => e,
        })?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("config serialises")
    }

    /// The prefix tokens one camera gives: its patch tokens, or with SmolVLA's pixel
    /// shuffle a `scale_factor`^2-th of them.
    pub fn image_tokens(&self) -> usize {
        let s = self.smolvla.map_or(1, |m| m.scale_factor.max(1));
        self.vision.tokens_per_image() / (s * s)
    }

    /// Every token one Act's attention spans: the cameras' image tokens, the prompt, the
    /// state token and the action tokens (pi0.5 has no state token; counting it anyway
    /// keeps one bound for both).
    pub fn sequence_tokens(&self) -> usize {
        self.cameras.len() * self.image_tokens() + self.max_prompt_tokens + 1 + self.action_horizon
    }

    /// Checks every dimension against its limit (see [`limits`]), then the relations the
    /// forward pass relies on. The limits come first: nothing multiplies two dimensions
    /// before both are known to be small enough not to overflow.
    pub fn validate(&self) -> Result<()> {
        self.within_limits()?;
        let err = |m: String| Err(ModelError::Config(m));
        let v = &self.vision;
        if !v.image_size.is_multiple_of(v.patch_size) {
            return err(format!(
                "vision.image_size {} is not a multiple of vision.patch_size {}",
                v.image_size, v.patch_size
            ));
        }
        if !v.width.is_multiple_of(v.num_heads) {
            return err(format!(
                "vision.width {} is not a multiple of vision.num_heads {}",
                v.width, v.num_heads
            ));
        }
        for (name, g) in [("vlm", &self.vlm), ("expert", &self.expert)] {
            if !g.num_heads.is_multiple_of(g.num_kv_heads) {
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
            // The query projection's rows.
            let q_rows = g.num_heads * g.head_dim;
            if q_rows > limits::FEATURES {
                return err(format!(
                    "{name}.num_heads {} x {name}.head_dim {} is {q_rows}, over the limit of {}",
                    g.num_heads,
                    g.head_dim,
                    limits::FEATURES
                ));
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
        self.validate_family()?;
        if !self.expert.width.is_multiple_of(2) {
            return err("expert.width must be even (sinusoidal time embedding)".into());
        }
        let tokens = self.sequence_tokens();
        if tokens > limits::SEQUENCE {
            return err(format!(
                "one Act would attend over {tokens} tokens ({} cameras x {} image tokens, \
                 max_prompt_tokens {}, action_horizon {} and the state), over the limit of {}",
                self.cameras.len(),
                self.image_tokens(),
                self.max_prompt_tokens,
                self.action_horizon,
                limits::SEQUENCE
            ));
        }
        Ok(())
    }

    /// The family's own relations: SmolVLA's section present exactly for SmolVLA, its
    /// pixel shuffle dividing the patch grid, and its expert using the VLM's heads (its
    /// attention runs with the VLM's head counts).
    fn validate_family(&self) -> Result<()> {
        let err = |m: String| Err(ModelError::Config(m));
        let Some(m) = self.smolvla else {
            if self.variant == Variant::SmolVla {
                return err("variant smolvla needs its `smolvla` section".into());
            }
            return Ok(());
        };
        if self.variant != Variant::SmolVla {
            return err(format!(
                "a `smolvla` section with variant {:?}",
                self.variant
            ));
        }
        let side = self.vision.image_size / self.vision.patch_size;
        if m.scale_factor == 0 || m.scale_factor > side || !side.is_multiple_of(m.scale_factor) {
            return err(format!(
                "smolvla.scale_factor {} does not divide the {side} patches a side",
                m.scale_factor
            ));
        }
        if self.vlm.num_heads != self.expert.num_heads {
            return err(format!(
                "vlm.num_heads {} and expert.num_heads {} must match for SmolVLA",
                self.vlm.num_heads, self.expert.num_heads
            ));
        }
        if m.self_attn_every_n_layers > limits::DEPTH {
            return err(format!(
                "smolvla.self_attn_every_n_layers {} is over the limit of {}",
                m.self_attn_every_n_layers,
                limits::DEPTH
            ));
        }
        Ok(())
    }

    /// Each dimension positive and at most its limit; the norms' epsilons and RoPE's base
    /// positive and finite.
    fn within_limits(&self) -> Result<()> {
        use limits::*;
        let (v, l, e) = (&self.vision, &self.vlm, &self.expert);
        let dims = [
            ("vision.image_size", v.image_size, IMAGE_SIZE),
            ("vision.patch_size", v.patch_size, IMAGE_SIZE),
            ("vision.width", v.width, FEATURES),
            ("vision.depth", v.depth, DEPTH),
            ("vision.mlp_dim", v.mlp_dim, FEATURES),
            ("vision.num_heads", v.num_heads, HEADS),
            ("vlm.vocab_size", l.vocab_size, FEATURES),
            ("action_horizon", self.action_horizon, ACTION_HORIZON),
            ("action_dim", self.action_dim, ROBOT_DIM),
            ("state_dim", self.state_dim, ROBOT_DIM),
            ("max_prompt_tokens", self.max_prompt_tokens, PROMPT_TOKENS),
        ];
        let stacks = [("vlm", l), ("expert", e)]
            .into_iter()
            .flat_map(|(name, g)| {
                [
                    ("width", g.width, FEATURES),
                    ("depth", g.depth, DEPTH),
                    ("mlp_dim", g.mlp_dim, FEATURES),
                    ("num_heads", g.num_heads, HEADS),
                    ("num_kv_heads", g.num_kv_heads, HEADS),
                    ("head_dim", g.head_dim, FEATURES),
                ]
                .map(|(field, value, max)| (format!("{name}.{field}"), value, max))
            });
        let all = dims
            .into_iter()
            .map(|(field, value, max)| (field.to_string(), value, max))
            .chain(stacks);
        for (field, value, max) in all {
            if value == 0 {
                return Err(ModelError::Config(format!(
                    "{field} is 0: it must be positive"
                )));
            }
            if value > max {
                return Err(ModelError::Config(format!(
                    "{field} {value} is over the limit of {max}"
                )));
            }
        }
        if self.cameras.is_empty() || self.cameras.len() > CAMERAS {
            return Err(ModelError::Config(format!(
                "cameras names {} cameras: it must name 1 to {CAMERAS}",
                self.cameras.len()
            )));
        }
        for (field, value) in [
            ("vision.layer_norm_eps", v.layer_norm_eps),
            ("vlm.rms_norm_eps", l.rms_norm_eps),
            ("expert.rms_norm_eps", e.rms_norm_eps),
            ("vlm.rope_theta", l.rope_theta),
            ("expert.rope_theta", e.rope_theta),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(ModelError::Config(format!(
                    "{field} {value} must be positive and finite"
                )));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::presets::PRESETS;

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

    fn refusal(edit: impl FnOnce(&mut ModelConfig)) -> String {
        let mut cfg = ModelConfig::preset("tiny").unwrap();
        edit(&mut cfg);
        cfg.validate().unwrap_err().to_string()
    }

    /// Each of these once got past validation: the first three aborted or panicked while
    /// the weights were made, the next two on the first Act, the last served.
    #[test]
    fn dimensions_over_their_limit_are_refused_naming_field_and_limit() {
        type Edit = fn(&mut ModelConfig);
        let cases: [(Edit, &str); 6] = [
            (
                |c| c.vlm.width = 1_000_000_000,
                "vlm.width 1000000000 is over the limit of 1048576",
            ),
            (
                |c| (c.vlm.depth, c.expert.depth) = (1_000_000, 1_000_000),
                "vlm.depth 1000000 is over the limit of 1024",
            ),
            (
                |c| c.vision.width = 1 << 62,
                "vision.width 4611686018427387904 is over the limit of 1048576",
            ),
            (
                |c| c.vlm.mlp_dim = 1 << 62,
                "vlm.mlp_dim 4611686018427387904 is over the limit of 1048576",
            ),
            (
                |c| c.action_horizon = 1_000_000_000,
                "action_horizon 1000000000 is over the limit of 1024",
            ),
            (|c| c.vlm.num_heads = 0, "vlm.num_heads is 0"),
        ];
        for (edit, expected) in cases {
            let msg = refusal(edit);
            assert!(msg.contains(expected), "{msg}");
        }
        // Every dimension at usize::MAX at once: refused, nothing overflows on the way.
        let msg = refusal(|c| {
            for g in [&mut c.vlm, &mut c.expert] {
                (g.width, g.mlp_dim, g.num_heads, g.head_dim) =
                    (usize::MAX, usize::MAX, usize::MAX, usize::MAX);
            }
            (c.vision.image_size, c.vision.patch_size) = (usize::MAX, usize::MAX);
        });
        assert!(msg.contains("over the limit"), "{msg}");
    }

    #[test]
    fn dimensions_that_do_not_fit_together_are_refused() {
        let msg = refusal(|c| c.vlm.num_kv_heads = 3);
        assert!(msg.contains("vlm.num_heads 2 is not a multiple of vlm.num_kv_heads 3"));
        let msg = refusal(|c| c.vision.num_heads = 3);
        assert!(msg.contains("vision.width 32 is not a multiple of vision.num_heads 3"));
        let msg = refusal(|c| c.vision.patch_size = 64);
        assert!(
            msg.contains("vision.image_size 32 is not a multiple"),
            "{msg}"
        );
        // Each within its own limit, the query projection's rows over theirs.
        let msg = refusal(|c| {
            c.expert.num_heads = 1024;
            c.expert.head_dim = 2048;
            c.vlm.head_dim = 2048;
        });
        assert!(
            msg.contains("expert.num_heads 1024 x expert.head_dim 2048"),
            "{msg}"
        );
        let msg = refusal(|c| c.cameras.clear());
        assert!(msg.contains("cameras names 0 cameras"), "{msg}");
        let msg = refusal(|c| c.vlm.rms_norm_eps = -1.0);
        assert!(msg.contains("vlm.rms_norm_eps -1"), "{msg}");
    }

    /// 16 cameras of 1024 tokens each are within every per-field limit, but not one Act.
    #[test]
    fn the_tokens_of_one_act_are_bounded() {
        let msg = refusal(|c| {
            c.cameras = (0..16).map(|i| format!("cam{i}")).collect();
            c.vision.patch_size = 1;
        });
        assert!(
            msg.contains("16427 tokens") && msg.contains("limit of 8192"),
            "{msg}"
        );
    }

    /// A file's refusal names the file: the value arrives from JSON as written.
    #[test]
    fn a_config_file_with_a_huge_dimension_is_refused_naming_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("config.json");
        let mut json: serde_json::Value =
            serde_json::from_str(&ModelConfig::preset("tiny").unwrap().to_json()).unwrap();
        json["vlm"]["mlp_dim"] = (1u64 << 62).into();
        std::fs::write(&path, json.to_string()).unwrap();
        let msg = ModelConfig::from_json_file(&path).unwrap_err().to_string();
        assert!(
            msg.contains("config.json: vlm.mlp_dim 4611686018427387904 is over the limit"),
            "{msg}"
        );
    }
}
