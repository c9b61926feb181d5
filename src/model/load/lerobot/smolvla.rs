//! A LeRobot SmolVLA checkpoint's dimensions: the vision tower, the connector and both
//! stacks read off the tensor shapes, the head layout (which shapes do not tell) from
//! the SmolVLM config the policy was built on.
//!
//! LeRobot's `config.json` names its VLM only by `vlm_model_name`, a hub id whose config
//! LeRobot downloads. This server never downloads, so the VLM config comes from, in this
//! order: `vlm_config.json` in the policy directory (a SmolVLM `config.json` copied
//! there), `vlm_model_name` itself when it is a local directory holding `config.json`,
//! or the SmolVLM2 configs it knows by their hub ids.

use std::path::Path;

use crate::model::config::{
    ExpertAttention, GemmaConfig, ModelConfig, SmolVlaConfig, VisionConfig,
};
use crate::model::error::{ModelError, Result};
use crate::model::load::checkpoint::Shapes;
use crate::model::weights::{
    SMOL_CONNECTOR, SMOL_EMBED_TOKENS, SMOL_EXPERT, SMOL_TEXT, SMOL_VISION,
};

use super::config::LeRobotConfig;
use super::dims::{config_of, depth, shape, Remarks};

/// The file in a policy directory that holds its VLM's config.
pub const VLM_CONFIG_FILE: &str = "vlm_config.json";

/// What the tensor shapes do not tell of a SmolVLM: its heads, epsilons and the
/// connector's scale factor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VlmHeads {
    pub text_heads: usize,
    pub text_kv_heads: usize,
    pub text_head_dim: usize,
    pub rms_norm_eps: f64,
    pub vision_heads: usize,
    pub layer_norm_eps: f64,
    pub scale_factor: usize,
}

/// The SmolVLM2 configs known by their hub ids (transformers' `config.json` of each).
fn known(id: &str) -> Option<VlmHeads> {
    match id {
        "HuggingFaceTB/SmolVLM2-500M-Video-Instruct" => Some(VlmHeads {
            text_heads: 15,
            text_kv_heads: 5,
            text_head_dim: 64,
            rms_norm_eps: 1e-5,
            vision_heads: 12,
            layer_norm_eps: 1e-6,
            scale_factor: 4,
        }),
        _ => None,
    }
}

fn field(json: &serde_json::Value, path: &str) -> Option<f64> {
    path.split('.')
        .try_fold(json, |v, key| v.get(key))
        .and_then(serde_json::Value::as_f64)
}

/// The heads of a SmolVLM `config.json` (transformers' `SmolVLMConfig` / `Idefics3Config`).
fn from_json(text: &str, what: &str) -> Result<VlmHeads> {
    let json: serde_json::Value =
        serde_json::from_str(text).map_err(|e| ModelError::Config(format!("{what}: {e}")))?;
    let get = |path: &str| -> Result<f64> {
        field(&json, path).ok_or_else(|| ModelError::Config(format!("{what}: `{path}` is missing")))
    };
    let count = |path: &str| -> Result<usize> {
        let v = get(path)?;
        match (1.0..=1e6).contains(&v) && v.fract() == 0.0 {
            true => Ok(v as usize),
            false => Err(ModelError::Config(format!("{what}: `{path}` is {v}"))),
        }
    };
    let heads = count("text_config.num_attention_heads")?;
    let head_dim = match field(&json, "text_config.head_dim") {
        Some(_) => count("text_config.head_dim")?,
        None => count("text_config.hidden_size")? / heads,
    };
    Ok(VlmHeads {
        text_heads: heads,
        text_kv_heads: match field(&json, "text_config.num_key_value_heads") {
            Some(_) => count("text_config.num_key_value_heads")?,
            None => heads,
        },
        text_head_dim: head_dim,
        rms_norm_eps: field(&json, "text_config.rms_norm_eps").unwrap_or(1e-5),
        vision_heads: count("vision_config.num_attention_heads")?,
        layer_norm_eps: field(&json, "vision_config.layer_norm_eps").unwrap_or(1e-6),
        scale_factor: count("scale_factor")?,
    })
}

/// The VLM's heads for a policy in `dir` (see the module's comment for where they come
/// from). `read` names the file it read, if any, for the loader's file report.
pub fn vlm_heads(dir: &Path, lr: &LeRobotConfig, read: &mut Option<String>) -> Result<VlmHeads> {
    let local = dir.join(VLM_CONFIG_FILE);
    if local.is_file() {
        let text = std::fs::read_to_string(&local).map_err(|e| ModelError::io(&local, e))?;
        *read = Some(VLM_CONFIG_FILE.into());
        return from_json(&text, VLM_CONFIG_FILE);
    }
    let name = lr.smolvla.vlm_model_name.as_deref().unwrap_or("");
    let named = Path::new(name).join("config.json");
    if !name.is_empty() && named.is_file() {
        let text = std::fs::read_to_string(&named).map_err(|e| ModelError::io(&named, e))?;
        return from_json(&text, &named.display().to_string());
    }
    known(name).ok_or_else(|| {
        ModelError::Config(format!(
            "config.json: vlm_model_name `{name}` is not a SmolVLM2 this server knows \
             (HuggingFaceTB/SmolVLM2-500M-Video-Instruct) and no local config was found: copy \
             that VLM's config.json into the policy directory as {VLM_CONFIG_FILE}"
        ))
    })
}

/// SmolVLA's keys that inference cannot honour are errors; those it can ignore, notes.
pub fn check(lr: &LeRobotConfig, notes: &mut Vec<String>) -> Result<()> {
    let k = &lr.smolvla;
    let err = |m: String| Err(ModelError::Config(format!("config.json: {m}")));
    if k.add_image_special_tokens {
        return err(
            "add_image_special_tokens is true: image special tokens are not supported".into(),
        );
    }
    if k.adapt_to_pi_aloha || k.use_delta_joint_actions_aloha {
        return err("adapt_to_pi_aloha / use_delta_joint_actions_aloha: ALOHA's conversions are not supported".into());
    }
    if let Some(n) = k.num_expert_layers.filter(|&n| n > 0) {
        if Some(n) != k.num_vlm_layers {
            return err(format!(
                "num_expert_layers {n} with num_vlm_layers {:?}: an expert with fewer layers than the VLM is not supported",
                k.num_vlm_layers
            ));
        }
    }
    match k.attention_mode.as_deref() {
        Some("cross_attn") | Some("self_attn") | None => {}
        Some(m) => {
            return err(format!(
                "attention_mode `{m}` is not cross_attn or self_attn"
            ))
        }
    }
    if k.prefix_length.is_some_and(|n| n > 0) {
        notes.push(
            "config.json: prefix_length pads the prefix with masked tokens: nothing to serve"
                .into(),
        );
    }
    Ok(())
}

fn stack(shapes: &Shapes, prefix: &str, heads: &VlmHeads, vocab: usize) -> Result<GemmaConfig> {
    let attn = format!("{prefix}layers.0.self_attn.");
    let q = shape(shapes, &format!("{attn}q_proj.weight"), 2)?;
    let gate = shape(shapes, &format!("{prefix}layers.0.mlp.gate_proj.weight"), 2)?;
    Ok(GemmaConfig {
        width: q[1],
        depth: depth(shapes, &format!("{prefix}layers.")),
        mlp_dim: gate[0],
        num_heads: heads.text_heads,
        num_kv_heads: heads.text_kv_heads,
        head_dim: heads.text_head_dim,
        vocab_size: vocab,
        rms_norm_eps: heads.rms_norm_eps,
        // LeRobot's SmolVLA rotates at 10,000 whatever the text config says.
        rope_theta: 10_000.0,
    })
}

fn vision(shapes: &Shapes, heads: &VlmHeads) -> Result<VisionConfig> {
    let emb = format!("{SMOL_VISION}embeddings.");
    let patch = shape(shapes, &format!("{emb}patch_embedding.weight"), 4)?;
    let pos = shape(shapes, &format!("{emb}position_embedding.weight"), 2)?;
    let fc1 = shape(
        shapes,
        &format!("{SMOL_VISION}encoder.layers.0.mlp.fc1.weight"),
        2,
    )?;
    let side = (pos[0] as f64).sqrt().round() as usize;
    if side.checked_mul(side) != Some(pos[0]) {
        return Err(ModelError::Config(format!(
            "the vision tower's {} position embeddings are not a square grid",
            pos[0]
        )));
    }
    Ok(VisionConfig {
        image_size: side.saturating_mul(patch[3]),
        patch_size: patch[3],
        width: patch[0],
        depth: depth(shapes, &format!("{SMOL_VISION}encoder.layers.")),
        mlp_dim: fc1[0],
        num_heads: heads.vision_heads,
        layer_norm_eps: heads.layer_norm_eps,
    })
}

/// The model config of a SmolVLA checkpoint: LeRobot's sizes and features, the
/// dimensions from the weights, the heads from the VLM config.
pub fn model_config(
    lr: &LeRobotConfig,
    name: &str,
    shapes: &Shapes,
    heads: &VlmHeads,
    remarks: &mut Remarks,
) -> Result<ModelConfig> {
    let vocab = shape(shapes, SMOL_EMBED_TOKENS, 2)?[0];
    let vlm = stack(shapes, SMOL_TEXT, heads, vocab)?;
    let expert = stack(shapes, SMOL_EXPERT, heads, 0)?;
    let vision = vision(shapes, heads)?;
    let connector = shape(shapes, &format!("{SMOL_CONNECTOR}.weight"), 2)?;
    let f = heads.scale_factor;
    if connector[1] != vision.width.saturating_mul(f * f) {
        return Err(ModelError::Config(format!(
            "model.safetensors: `{SMOL_CONNECTOR}.weight` has shape {connector:?}, expected \
             [{}, {}] (the vision width {} x scale_factor {f} squared)",
            vlm.width,
            vision.width.saturating_mul(f * f),
            vision.width
        )));
    }
    let k = &lr.smolvla;
    if let Some(n) = k.num_vlm_layers.filter(|&n| n > 0) {
        if n as usize != vlm.depth {
            remarks.notes.push(format!(
                "config.json: num_vlm_layers {n}, but the weights hold {} text layers: using the weights'",
                vlm.depth
            ));
        }
    }
    let resolution = lr.resolution()?;
    if vision.image_size != resolution.0 {
        return Err(ModelError::Config(format!(
            "config.json: resize_imgs_with_padding {resolution:?}, but the vision tower's position embeddings cover {}x{} pixels",
            vision.image_size, vision.image_size
        )));
    }
    let attention_mode = match k.attention_mode.as_deref() {
        Some("self_attn") => ExpertAttention::SelfAttn,
        _ => ExpertAttention::CrossAttn,
    };
    let layout = SmolVlaConfig {
        scale_factor: f,
        attention_mode,
        self_attn_every_n_layers: k.self_attn_every_n_layers.unwrap_or(2).max(0) as usize,
    };
    config_of(lr, name, vision, vlm, expert, Some(layout))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::layers::tensors::tensor_specs;

    /// smolvla_base's shapes with its VLM's known heads give back exactly the preset.
    #[test]
    fn smolvla_base_shapes_give_its_dimensions() {
        let preset = ModelConfig::preset("smolvla-random").unwrap();
        let shapes: Shapes = tensor_specs(&preset)
            .into_iter()
            .map(|s| (s.name, s.shape))
            .collect();
        let images: serde_json::Map<String, serde_json::Value> = (1..=3)
            .map(|i| {
                let f = serde_json::json!({"type": "VISUAL", "shape": [3, 512, 512]});
                (format!("observation.images.camera{i}"), f)
            })
            .collect();
        let json = serde_json::json!({
            "type": "smolvla",
            "input_features": images,
            "output_features": {"action": {"type": "ACTION", "shape": [6]}},
            "chunk_size": 50, "n_action_steps": 50,
            "max_state_dim": 32, "max_action_dim": 32,
            "resize_imgs_with_padding": [512, 512],
            "tokenizer_max_length": 48,
            "vlm_model_name": "HuggingFaceTB/SmolVLM2-500M-Video-Instruct",
            "attention_mode": "cross_attn", "num_vlm_layers": 16, "self_attn_every_n_layers": 2,
        });
        let lr = LeRobotConfig::from_json(&json.to_string(), &json)
            .unwrap()
            .0;
        let heads = known(lr.smolvla.vlm_model_name.as_deref().unwrap()).unwrap();
        let mut remarks = Remarks::default();
        let cfg = model_config(&lr, "smolvla_base", &shapes, &heads, &mut remarks).unwrap();
        assert!(remarks.notes.is_empty(), "{remarks:?}");
        assert_eq!(cfg.vision, preset.vision);
        assert_eq!(cfg.vlm, preset.vlm);
        assert_eq!(cfg.expert, preset.expert);
        assert_eq!(cfg.smolvla, preset.smolvla);
        assert_eq!(cfg.cameras, preset.cameras);
    }

    #[test]
    fn a_vlm_config_gives_its_heads() {
        let text = r#"{"scale_factor": 2, "text_config": {"num_attention_heads": 4,
            "num_key_value_heads": 2, "hidden_size": 64, "rms_norm_eps": 1e-5},
            "vision_config": {"num_attention_heads": 2}}"#;
        let h = from_json(text, "vlm_config.json").unwrap();
        assert_eq!((h.text_heads, h.text_kv_heads, h.text_head_dim), (4, 2, 16));
        assert_eq!((h.vision_heads, h.scale_factor), (2, 2));
        let err = from_json(r#"{"text_config": {}}"#, "vlm_config.json").unwrap_err();
        assert!(err.to_string().contains("num_attention_heads"), "{err}");
    }
}
