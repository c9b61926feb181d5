//! LeRobot's `config.json` for its `pi0`, `pi05` and `smolvla` policies (the model's
//! dimensions are read off the checkpoint: [`super::dims`], [`super::smolvla`]).

use serde::de::{Deserializer, MapAccess, Visitor};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt;

use crate::model::config::Variant;
use crate::model::error::{ModelError, Result};
use crate::model::layers::expert::{TIME_MAX_PERIOD, TIME_MIN_PERIOD};

/// A feature of `input_features` / `output_features`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Feature {
    #[serde(rename = "type")]
    pub kind: String,
    pub shape: Vec<usize>,
}

/// The fields of LeRobot 0.6.1's `PI0Config` / `PI05Config` / `SmolVLAConfig` that
/// inference reads (each family's own are empty or None for the other).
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
    #[serde(default)]
    pub paligemma_variant: String,
    #[serde(default)]
    pub action_expert_variant: String,
    #[serde(default = "float32")]
    pub dtype: String,
    pub chunk_size: usize,
    pub n_action_steps: usize,
    pub max_state_dim: usize,
    pub max_action_dim: usize,
    #[serde(default = "ten")]
    pub num_inference_steps: usize,
    /// SmolVLA's name for the sampler's steps.
    #[serde(default)]
    pub num_steps: Option<usize>,
    #[serde(default = "min_period")]
    pub min_period: f64,
    #[serde(default = "max_period")]
    pub max_period: f64,
    #[serde(default)]
    pub use_relative_actions: bool,
    #[serde(default)]
    pub rtc_config: Option<serde_json::Value>,
    #[serde(default)]
    pub image_resolution: Option<(usize, usize)>,
    /// SmolVLA's image size.
    #[serde(default)]
    pub resize_imgs_with_padding: Option<(usize, usize)>,
    #[serde(default)]
    pub empty_cameras: usize,
    #[serde(default)]
    pub normalization_mapping: BTreeMap<String, String>,
    pub tokenizer_max_length: usize,
    #[serde(flatten)]
    pub smolvla: SmolVlaKeys,
}

/// SmolVLA's own keys (all absent from a pi0 config).
#[derive(Debug, Clone, Default, Deserialize)]
pub struct SmolVlaKeys {
    #[serde(default)]
    pub vlm_model_name: Option<String>,
    #[serde(default)]
    pub attention_mode: Option<String>,
    #[serde(default)]
    pub num_vlm_layers: Option<i64>,
    #[serde(default)]
    pub num_expert_layers: Option<i64>,
    #[serde(default)]
    pub self_attn_every_n_layers: Option<i64>,
    #[serde(default)]
    pub expert_width_multiplier: Option<f64>,
    #[serde(default)]
    pub add_image_special_tokens: bool,
    #[serde(default)]
    pub adapt_to_pi_aloha: bool,
    #[serde(default)]
    pub use_delta_joint_actions_aloha: bool,
    #[serde(default)]
    pub prefix_length: Option<i64>,
    #[serde(default)]
    pub pad_language_to: Option<String>,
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
    "num_steps",
    "resize_imgs_with_padding",
    "vlm_model_name",
    "attention_mode",
    "num_vlm_layers",
    "num_expert_layers",
    "self_attn_every_n_layers",
    "expert_width_multiplier",
    "add_image_special_tokens",
    "adapt_to_pi_aloha",
    "use_delta_joint_actions_aloha",
    "prefix_length",
    "pad_language_to",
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
    "load_vlm_weights",
    "use_cache",
    "train_state_proj",
];

/// Whether a parsed `config.json` is LeRobot's (it names its policy by `type`).
pub fn is_lerobot(json: &serde_json::Value) -> bool {
    matches!(
        json.get("type").and_then(|t| t.as_str()),
        Some("pi0" | "pi05" | "smolvla")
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
            "smolvla" => Ok(Variant::SmolVla),
            t => Err(ModelError::Config(format!(
                "config.json: policy type `{t}` is not pi0, pi05 or smolvla"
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

    /// The square images are resized to: pi0's `image_resolution`, SmolVLA's
    /// `resize_imgs_with_padding`.
    pub fn resolution(&self) -> Result<(usize, usize)> {
        let (field, value) = match self.policy_type.as_str() {
            "smolvla" => ("resize_imgs_with_padding", self.resize_imgs_with_padding),
            _ => ("image_resolution", self.image_resolution),
        };
        value.ok_or_else(|| ModelError::Config(format!("config.json: `{field}` is missing")))
    }

    /// The sampler's steps the policy was configured with.
    pub fn steps(&self) -> usize {
        self.num_steps.unwrap_or(self.num_inference_steps)
    }

    /// What inference cannot honour is an error; what it can ignore is a note.
    pub fn check(&self, notes: &mut Vec<String>) -> Result<()> {
        let err = |m: String| Err(ModelError::Config(format!("config.json: {m}")));
        // The model config's limits under LeRobot's names, before anything is built of
        // them (`cameras()` makes a name per empty camera).
        use crate::model::config::limits;
        for (field, value, max) in [
            ("chunk_size", self.chunk_size, limits::ACTION_HORIZON),
            ("max_state_dim", self.max_state_dim, limits::ROBOT_DIM),
            ("max_action_dim", self.max_action_dim, limits::ROBOT_DIM),
            (
                "tokenizer_max_length",
                self.tokenizer_max_length,
                limits::PROMPT_TOKENS,
            ),
            ("empty_cameras", self.empty_cameras, limits::CAMERAS),
        ] {
            if value > max {
                return err(format!("{field} {value} is over the limit of {max}"));
            }
        }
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
        let (h, w) = self.resolution()?;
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
