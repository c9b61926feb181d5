//! The model's dimensions, read off a LeRobot checkpoint's tensor shapes (LeRobot's
//! config names only a variant), and the model config they make with LeRobot's
//! `config.json`.

use crate::model::config::{GemmaConfig, ModelConfig, VisionConfig};
use crate::model::error::{ModelError, Result};
use crate::model::load::checkpoint::Shapes;
use crate::model::weights::{EMBED_TOKENS, EXPERT, LANGUAGE, LM_HEAD, VISION};

use super::config::LeRobotConfig;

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

/// `name`'s shape, which must have `rank` dimensions: the dimensions are read off it by
/// index.
pub(super) fn shape<'a>(shapes: &'a Shapes, name: &str, rank: usize) -> Result<&'a [usize]> {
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

pub(super) fn depth(shapes: &Shapes, layers: &str) -> usize {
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
        None => remarks.info.push(format!(
            "{text} (a model at its own size: LeRobot's config names only gemma_2b or gemma_300m)"
        )),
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
    let resolution = lr.resolution()?;
    if vision.image_size != resolution.0 {
        return Err(ModelError::Config(format!(
            "config.json: image_resolution {:?}, but the vision tower's position embeddings cover {}x{} pixels",
            resolution, vision.image_size, vision.image_size
        )));
    }
    config_of(lr, name, vision, vlm, expert, None)
}

/// The model config of stacks read off a LeRobot checkpoint, with the sizes and features
/// of its `config.json`, validated.
pub(super) fn config_of(
    lr: &LeRobotConfig,
    name: &str,
    vision: VisionConfig,
    vlm: GemmaConfig,
    expert: GemmaConfig,
    smolvla: Option<crate::model::config::SmolVlaConfig>,
) -> Result<ModelConfig> {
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
        smolvla,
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
