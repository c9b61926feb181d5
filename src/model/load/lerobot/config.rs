//! LeRobot's `config.json` for its `pi0` and `pi05` policies, and the model dimensions,
//! read off the checkpoint's tensor shapes.

use serde::de::{Deserializer, MapAccess, Visitor};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt;

use crate::model::config::{GemmaConfig, ModelConfig, Variant, VisionConfig};
use crate::model::error::{ModelError, Result};
use crate::model::layers::expert::{TIME_MAX_PERIOD, TIME_MIN_PERIOD};
use crate::model::weights::{EMBED_TOKENS, EXPERT, LANGUAGE, LM_HEAD, VISION};

/// A feature of `input_features` / `output_features`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Feature {
    #[serde(rename = "type")]
    pub kind: String,
    pub shape: Vec<usize>,
}

/// The fields of LeRobot 0.6.1's `PI0Config` / `PI05Config` that inference reads.
#[derive(Debug, Clone, Deserialize)]
pub struct LeRobotConfig {
    #[serde(rename = "type")]
    pub policy_type: String,
    #[serde(default = "one")]
    pub n_obs_steps: usize,
    /// In file order: the cameras' order is the prefix's order.
    #[serde(deserialize_with = "ordered")]
    pub input_features: Vec<(String, Feature)>,
    #[serde(deserialize_with = "ordered")]
    pub output_features: Vec<(String, Feature)>,
    pub paligemma_variant: String,
    pub action_expert_variant: String,
    #[serde(default = "float32")]
    pub dtype: String,
    pub chunk_size: usize,
    pub n_action_steps: usize,
    pub max_state_dim: usize,
    pub max_action_dim: usize,
    #[serde(default = "ten")]
    pub num_inference_steps: usize,
    #[serde(default = "min_period")]
    pub min_period: f64,
    #[serde(default = "max_period")]
    pub max_period: f64,
    #[serde(default)]
    pub use_relative_actions: bool,
    #[serde(default)]
    pub rtc_config: Option<serde_json::Value>,
    pub image_resolution: (usize, usize),
    #[serde(default)]
    pub empty_cameras: usize,
    #[serde(default)]
    pub normalization_mapping: BTreeMap<String, String>,
    pub tokenizer_max_length: usize,
}

fn one() -> usize {
    1
}
fn ten() -> usize {
    10
}
fn float32() -> String {
    "float32".into()
}
fn min_period() -> f64 {
    TIME_MIN_PERIOD
}
fn max_period() -> f64 {
    TIME_MAX_PERIOD
}

/// The keys this loader reads, and those LeRobot writes for training, hub upload or
/// devices that inference has no use for. Anything else is reported.
const READ_KEYS: &[&str] = &[
    "type",
    "n_obs_steps",
    "input_features",
    "output_features",
    "paligemma_variant",
    "action_expert_variant",
    "dtype",
    "chunk_size",
    "n_action_steps",
    "max_state_dim",
    "max_action_dim",
    "num_inference_steps",
    "min_period",
    "max_period",
    "use_relative_actions",
    "rtc_config",
    "image_resolution",
    "empty_cameras",
    "normalization_mapping",
    "tokenizer_max_length",
];
const TRAINING_KEYS: &[&str] = &[
    "device",
    "use_amp",
    "use_peft",
    "push_to_hub",
    "repo_id",
    "private",
    "tags",
    "license",
    "pretrained_path",
    "pretrained_revision",
    "time_sampling_beta_alpha",
    "time_sampling_beta_beta",
    "time_sampling_scale",
    "time_sampling_offset",
    "relative_exclude_joints",
    "action_feature_names",
    "gradient_checkpointing",
    "compile_model",
    "compile_mode",
    "freeze_vision_encoder",
    "train_expert_only",
    "optimizer_lr",
    "optimizer_betas",
    "optimizer_eps",
    "optimizer_weight_decay",
    "optimizer_grad_clip_norm",
    "scheduler_warmup_steps",
    "scheduler_decay_steps",
    "scheduler_decay_lr",
];

/// Whether a parsed `config.json` is LeRobot's (it names its policy by `type`).
pub fn is_lerobot(json: &serde_json::Value) -> bool {
    matches!(
        json.get("type").and_then(|t| t.as_str()),
        Some("pi0" | "pi05")
    )
}

impl LeRobotConfig {
    /// Parses the file's text (not a `serde_json::Value`, whose maps forget the order of
    /// the features); returns the config and the keys it did not recognise.
    pub fn from_json(text: &str, json: &serde_json::Value) -> Result<(LeRobotConfig, Vec<String>)> {
        let cfg: LeRobotConfig = serde_json::from_str(text)
            .map_err(|e| ModelError::Config(format!("LeRobot config.json: {e}")))?;
        let unknown = json
            .as_object()
            .map(|o| {
                o.keys()
                    .filter(|k| {
                        !READ_KEYS.contains(&k.as_str()) && !TRAINING_KEYS.contains(&k.as_str())
                    })
                    .cloned()
                    .collect()
            })
            .unwrap_or_default();
        Ok((cfg, unknown))
    }

    pub fn variant(&self) -> Result<Variant> {
        match self.policy_type.as_str() {
            "pi0" => Ok(Variant::Pi0),
            "pi05" => Ok(Variant::Pi05),
            t => Err(ModelError::Config(format!(
                "config.json: policy type `{t}` is not pi0 or pi05"
            ))),
        }
    }

    /// The camera features in file order, then LeRobot's `empty_camera_{i}` placeholders
    /// that the file does not already list.
    pub fn cameras(&self) -> Vec<String> {
        let mut cams: Vec<String> = self
            .input_features
            .iter()
            .filter(|(_, f)| f.kind == "VISUAL")
            .map(|(k, _)| k.clone())
            .collect();
        for i in 0..self.empty_cameras {
            let key = format!("observation.images.empty_camera_{i}");
            if !cams.contains(&key) {
                cams.push(key);
            }
        }
        cams
    }

    fn feature(&self, features: &[(String, Feature)], key: &str, default: usize) -> Result<usize> {
        match features.iter().find(|(k, _)| k == key) {
            None => Ok(default),
            Some((_, f)) if f.shape.len() == 1 => Ok(f.shape[0]),
            Some((_, f)) => Err(ModelError::Config(format!(
                "config.json: feature `{key}` has shape {:?}, expected one dimension",
                f.shape
            ))),
        }
    }

    /// `observation.state`'s length (LeRobot pads a missing one to `max_state_dim`).
    pub fn state_dim(&self) -> Result<usize> {
        self.feature(
            &self.input_features,
            "observation.state",
            self.max_state_dim,
        )
    }

    pub fn action_dim(&self) -> Result<usize> {
        self.feature(&self.output_features, "action", self.max_action_dim)
    }

    /// What inference cannot honour is an error; what it can ignore is a note.
    pub fn check(&self, notes: &mut Vec<String>) -> Result<()> {
        let err = |m: String| Err(ModelError::Config(format!("config.json: {m}")));
        if self.n_obs_steps != 1 {
            return err(format!(
                "n_obs_steps {} (only 1 is supported, as in LeRobot's pi0)",
                self.n_obs_steps
            ));
        }
        if self.use_relative_actions {
            return err("use_relative_actions is true: relative actions are not supported".into());
        }
        if (self.min_period, self.max_period) != (TIME_MIN_PERIOD, TIME_MAX_PERIOD) {
            return err(format!(
                "time embedding periods {}..{} (the model uses {TIME_MIN_PERIOD}..{TIME_MAX_PERIOD})",
                self.min_period, self.max_period
            ));
        }
        let (h, w) = self.image_resolution;
        if h != w {
            return err(format!("image_resolution {h}x{w} is not square"));
        }
        if self.n_action_steps == 0 || self.n_action_steps > self.chunk_size {
            return err(format!(
                "n_action_steps {} must be in 1..={}",
                self.n_action_steps, self.chunk_size
            ));
        }
        if self.state_dim()? > self.max_state_dim || self.action_dim()? > self.max_action_dim {
            return err(format!(
                "observation.state ({}) and action ({}) must fit max_state_dim {} and max_action_dim {}",
                self.state_dim()?,
                self.action_dim()?,
                self.max_state_dim,
                self.max_action_dim
            ));
        }
        if self.cameras().is_empty() {
            return err("input_features has no VISUAL feature".into());
        }
        if self.dtype != "float32" {
            notes.push(format!(
                "config.json: dtype {} is computed in float32",
                self.dtype
            ));
        }
        if self.rtc_config.as_ref().is_some_and(|v| !v.is_null()) {
            notes
                .push("config.json: rtc_config is ignored (each Act samples a fresh chunk)".into());
        }
        Ok(())
    }
}

fn ordered<'de, D: Deserializer<'de>>(
    d: D,
) -> std::result::Result<Vec<(String, Feature)>, D::Error> {
    struct Ordered;
    impl<'de> Visitor<'de> for Ordered {
        type Value = Vec<(String, Feature)>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a map of features")
        }
        fn visit_map<A: MapAccess<'de>>(
            self,
            mut map: A,
        ) -> std::result::Result<Self::Value, A::Error> {
            let mut out = Vec::new();
            while let Some(entry) = map.next_entry()? {
                out.push(entry);
            }
            Ok(out)
        }
    }
    d.deserialize_map(Ordered)
}

/// SigLIP So400m's head width: LeRobot builds every pi0 vision tower with it.
pub const SIGLIP_HEAD_DIM: usize = 72;

/// The named Gemma variants LeRobot knows (openpi's `gemma.py`).
pub fn named_gemma(variant: &str) -> Option<(usize, usize, usize, usize, usize, usize)> {
    // (width, depth, mlp, heads, kv heads, head dim)
    match variant {
        "gemma_2b" => Some((2048, 18, 16_384, 8, 1, 256)),
        "gemma_300m" => Some((1024, 18, 4096, 8, 1, 256)),
        _ => None,
    }
}

pub use crate::model::load::checkpoint::Shapes;

/// `name`'s shape, which must have `rank` dimensions: the dimensions are read off it by
/// index.
fn shape<'a>(shapes: &'a Shapes, name: &str, rank: usize) -> Result<&'a [usize]> {
    match shapes.get(name).map(Vec::as_slice) {
        None => Err(ModelError::Config(format!(
            "model.safetensors has no `{name}`"
        ))),
        Some(s) if s.len() != rank => Err(ModelError::Config(format!(
            "model.safetensors: `{name}` has shape {s:?}, expected {rank} dimensions"
        ))),
        Some(s) => Ok(s),
    }
}

fn depth(shapes: &Shapes, layers: &str) -> usize {
    (0..)
        .take_while(|i| {
            shapes
                .keys()
                .any(|k| k.starts_with(&format!("{layers}{i}.")))
        })
        .count()
}

/// A Gemma stack's dimensions from its tensors. Both LeRobot variants use one K/V head
/// (multi-query attention), so K's rows are the head width.
fn gemma_dims(shapes: &Shapes, prefix: &str, vocab: usize) -> Result<GemmaConfig> {
    let attn = format!("{prefix}layers.0.self_attn.");
    let q = shape(shapes, &format!("{attn}q_proj.weight"), 2)?;
    let k = shape(shapes, &format!("{attn}k_proj.weight"), 2)?;
    let gate = shape(shapes, &format!("{prefix}layers.0.mlp.gate_proj.weight"), 2)?;
    let head_dim = k[0];
    Ok(GemmaConfig {
        width: q[1],
        depth: depth(shapes, &format!("{prefix}layers.")),
        mlp_dim: gate[0],
        num_heads: q[0] / head_dim.max(1),
        num_kv_heads: 1,
        head_dim,
        vocab_size: vocab,
        rms_norm_eps: 1e-6,
        rope_theta: 10_000.0,
    })
}

/// What loading has to say: `notes` are warnings (something may be wrong), `info` is
/// logged as information (what was done, nothing to fix).
#[derive(Debug, Default)]
pub struct Remarks {
    pub notes: Vec<String>,
    pub info: Vec<String>,
}

/// A stack's dimensions as the tuple [`named_gemma`] gives.
fn dims(g: &GemmaConfig) -> (usize, usize, usize, usize, usize, usize) {
    (
        g.width,
        g.depth,
        g.mlp_dim,
        g.num_heads,
        g.num_kv_heads,
        g.head_dim,
    )
}

/// Compares a stack read off the weights with the variant `config.json` names. LeRobot's
/// config can name only `gemma_2b` or `gemma_300m`, so a model built at its own size (the
/// demo, the test fixtures: LeRobot's variants replaced before training) still says one
/// of them: at another width that is information. At the named variant's own width, a
/// difference elsewhere (a layer missing, another MLP) or the other variant's exact
/// dimensions point to a damaged or mislabelled checkpoint: a warning.
fn variant_remark(
    field: &str,
    variant: &str,
    g: &GemmaConfig,
    remarks: &mut Remarks,
) -> Result<()> {
    let Some(named) = named_gemma(variant) else {
        return Err(ModelError::Config(format!(
            "config.json: {field} `{variant}` is not gemma_2b or gemma_300m"
        )));
    };
    let got = dims(g);
    if got == named {
        return Ok(());
    }
    let other = ["gemma_2b", "gemma_300m"]
        .into_iter()
        .find(|o| *o != variant && named_gemma(o) == Some(got));
    let text = format!(
        "{field} is {variant}, but the weights have width {}, depth {}, mlp {}, {} heads of {}: using the weights' dimensions",
        g.width, g.depth, g.mlp_dim, g.num_heads, g.head_dim
    );
    match other {
        Some(o) => remarks.notes.push(format!("{text} (they are {o}'s)")),
        None if g.width == named.0 => remarks.notes.push(text),
        None => remarks.info.push(text),
    }
    Ok(())
}

fn vision_dims(shapes: &Shapes) -> Result<VisionConfig> {
    let patch = shape(
        shapes,
        &format!("{VISION}embeddings.patch_embedding.weight"),
        4,
    )?;
    let pos = shape(
        shapes,
        &format!("{VISION}embeddings.position_embedding.weight"),
        2,
    )?;
    let fc1 = shape(
        shapes,
        &format!("{VISION}encoder.layers.0.mlp.fc1.weight"),
        2,
    )?;
    let (width, patch_size) = (patch[0], patch[3]);
    let side = (pos[0] as f64).sqrt().round() as usize;
    if side.checked_mul(side) != Some(pos[0]) || !width.is_multiple_of(SIGLIP_HEAD_DIM) {
        return Err(ModelError::Config(format!(
            "the vision tower ({} position embeddings, width {width}) is not a SigLIP tower of {SIGLIP_HEAD_DIM}-wide heads over a square grid",
            pos[0]
        )));
    }
    Ok(VisionConfig {
        // Saturating: a hostile header's product is then refused by the limits, not wrapped.
        image_size: side.saturating_mul(patch_size),
        patch_size,
        width,
        depth: depth(shapes, &format!("{VISION}encoder.layers.")),
        mlp_dim: fc1[0],
        num_heads: width / SIGLIP_HEAD_DIM,
        layer_norm_eps: 1e-6,
    })
}

/// The model config: LeRobot's sizes and features, and the stacks' dimensions from the
/// weights. Dimensions other than the named variants' are not refused (tests, shrunken
/// experiments and the shipped demo have them): see [`variant_remark`] for what is said.
pub fn model_config(
    lr: &LeRobotConfig,
    name: &str,
    shapes: &Shapes,
    remarks: &mut Remarks,
) -> Result<ModelConfig> {
    let embedding = [EMBED_TOKENS, LM_HEAD]
        .into_iter()
        .find(|n| shapes.contains_key(*n))
        .ok_or_else(|| {
            ModelError::Config(format!(
                "model.safetensors has neither `{EMBED_TOKENS}` nor `{LM_HEAD}`"
            ))
        })?;
    let vocab = shape(shapes, embedding, 2)?[0];
    let vlm = gemma_dims(shapes, LANGUAGE, vocab)?;
    let expert = gemma_dims(shapes, EXPERT, 0)?;
    for (field, variant, g) in [
        ("paligemma_variant", &lr.paligemma_variant, &vlm),
        ("action_expert_variant", &lr.action_expert_variant, &expert),
    ] {
        variant_remark(field, variant, g, remarks)?;
    }
    let vision = vision_dims(shapes)?;
    if vision.image_size != lr.image_resolution.0 {
        return Err(ModelError::Config(format!(
            "config.json: image_resolution {:?}, but the vision tower's position embeddings cover {}x{} pixels",
            lr.image_resolution, vision.image_size, vision.image_size
        )));
    }
    let cfg = ModelConfig {
        name: name.to_string(),
        variant: lr.variant()?,
        vision,
        vlm,
        expert,
        action_horizon: lr.chunk_size,
        action_dim: lr.max_action_dim,
        state_dim: lr.max_state_dim,
        max_prompt_tokens: lr.tokenizer_max_length,
        cameras: lr.cameras(),
        init_seed: 0,
    };
    cfg.validate()?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::layers::tensors::tensor_specs;

    fn lerobot_config(variant: &str, cameras: usize) -> LeRobotConfig {
        let images: serde_json::Map<String, serde_json::Value> = (0..cameras)
            .map(|i| {
                let f = serde_json::json!({"type": "VISUAL", "shape": [3, 224, 224]});
                (format!("observation.images.cam{i}"), f)
            })
            .collect();
        let json = serde_json::json!({
            "type": variant,
            "input_features": images,
            "output_features": {"action": {"type": "ACTION", "shape": [7]}},
            "paligemma_variant": "gemma_2b",
            "action_expert_variant": "gemma_300m",
            "chunk_size": 50, "n_action_steps": 50,
            "max_state_dim": 32, "max_action_dim": 32,
            "image_resolution": [224, 224],
            "tokenizer_max_length": 48,
        });
        LeRobotConfig::from_json(&json.to_string(), &json)
            .unwrap()
            .0
    }

    /// The real pi0 / pi0.5 shapes give back exactly the real dimensions, with no note.
    #[test]
    fn real_checkpoint_shapes_give_the_named_variants() {
        for name in ["pi0", "pi05"] {
            let preset = ModelConfig::preset(&format!("{name}-random")).unwrap();
            let shapes: Shapes = tensor_specs(&preset)
                .into_iter()
                .map(|s| (s.name, s.shape))
                .collect();
            let mut remarks = Remarks::default();
            let lr = lerobot_config(name, 3);
            let cfg = model_config(&lr, name, &shapes, &mut remarks).unwrap();
            assert!(remarks.notes.is_empty(), "{remarks:?}");
            assert!(remarks.info.is_empty(), "{remarks:?}");
            assert_eq!(cfg.vision, preset.vision, "{name}");
            assert_eq!(cfg.vlm, preset.vlm, "{name}");
            assert_eq!(cfg.expert, preset.expert, "{name}");
            assert_eq!(cfg.variant, preset.variant);
            assert_eq!(
                (cfg.action_horizon, cfg.action_dim, cfg.state_dim),
                (50, 32, 32)
            );
        }
    }

    #[test]
    fn a_vision_tower_without_siglip_heads_is_refused() {
        let preset = ModelConfig::preset("small").unwrap();
        let shapes: Shapes = tensor_specs(&preset)
            .into_iter()
            .map(|s| (s.name, s.shape))
            .collect();
        let err = model_config(
            &lerobot_config("pi0", 2),
            "small",
            &shapes,
            &mut Remarks::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("72-wide heads"), "{err}");
    }

    fn remarks_for(variant: &str, edit: impl FnOnce(&mut GemmaConfig)) -> Remarks {
        let (width, depth, mlp_dim, num_heads, num_kv_heads, head_dim) =
            named_gemma(variant).unwrap();
        let mut g = GemmaConfig {
            width,
            depth,
            mlp_dim,
            num_heads,
            num_kv_heads,
            head_dim,
            vocab_size: 0,
            rms_norm_eps: 1e-6,
            rope_theta: 10_000.0,
        };
        edit(&mut g);
        let mut remarks = Remarks::default();
        variant_remark("paligemma_variant", variant, &g, &mut remarks).unwrap();
        remarks
    }

    /// A model built at its own size (the demo's 128-wide VLM, labelled gemma_2b as
    /// LeRobot's config must) is information; what looks like a damaged or mislabelled
    /// checkpoint stays a warning.
    #[test]
    fn only_a_checkpoint_that_looks_wrong_is_warned_about() {
        let demo = remarks_for("gemma_2b", |g| {
            (g.width, g.depth, g.mlp_dim, g.head_dim) = (128, 3, 256, 16)
        });
        assert!(demo.notes.is_empty(), "{demo:?}");
        assert!(demo.info[0].contains("width 128"), "{demo:?}");

        let missing_layer = remarks_for("gemma_2b", |g| g.depth = 17);
        assert!(missing_layer.info.is_empty(), "{missing_layer:?}");
        assert!(
            missing_layer.notes[0].contains("depth 17"),
            "{missing_layer:?}"
        );

        let mislabelled = remarks_for("gemma_2b", |g| {
            let (w, d, m, h, kv, hd) = named_gemma("gemma_300m").unwrap();
            (
                g.width,
                g.depth,
                g.mlp_dim,
                g.num_heads,
                g.num_kv_heads,
                g.head_dim,
            ) = (w, d, m, h, kv, hd)
        });
        assert!(
            mislabelled.notes[0].contains("they are gemma_300m's"),
            "{mislabelled:?}"
        );

        let exact = remarks_for("gemma_300m", |_| {});
        assert!(exact.notes.is_empty() && exact.info.is_empty());
    }

    /// A header whose tensor has fewer dimensions than the loader reads off it is refused
    /// naming the tensor, not indexed out of bounds.
    #[test]
    fn a_tensor_of_the_wrong_rank_is_refused_naming_it() {
        let preset = ModelConfig::preset("pi0-random").unwrap();
        let mut shapes: Shapes = tensor_specs(&preset)
            .into_iter()
            .map(|s| (s.name, s.shape))
            .collect();
        shapes.insert(EMBED_TOKENS.to_string(), vec![]);
        let err = model_config(
            &lerobot_config("pi0", 3),
            "pi0",
            &shapes,
            &mut Remarks::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains(EMBED_TOKENS) && err.contains("expected 2 dimensions"),
            "{err}"
        );
    }
}
