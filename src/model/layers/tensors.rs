//! Every tensor the model reads, under its pi0 / pi0.5 / SmolVLA checkpoint name, each name written
//! here once.
//!
//! A declaration fills a struct generic over the tensor type through a
//! [`Scope`](crate::model::weights::scope::Scope): over the weights it takes each
//! tensor (checked, and in the dtype its layer keeps it in) for the layer's `build`;
//! over a listing it gives [`tensor_specs`], which the seeded weights, the check before a
//! build and the LeRobot loader's choice of tensors follow.

use candle_core::{DType, Device};

use crate::model::config::{GemmaConfig, ModelConfig, SmolVlaConfig, Variant, VisionConfig};
use crate::model::error::Result;
use crate::model::weights::scope::{LinearTensors, Scope, Source, Specs};
use crate::model::weights::{
    Init, TensorSpec, Weights, EMBED_TOKENS, EXPERT, LANGUAGE, PROJECTOR, SMOL_CONNECTOR,
    SMOL_EMBED_TOKENS, SMOL_EXPERT, SMOL_TEXT, SMOL_VISION, VISION,
};

/// Where a family keeps its stacks in the checkpoint.
struct Names {
    vision: &'static str,
    embed_tokens: &'static str,
    vlm: &'static str,
    expert: &'static str,
}

const PI0: Names = Names {
    vision: VISION,
    embed_tokens: EMBED_TOKENS,
    vlm: LANGUAGE,
    expert: EXPERT,
};

const SMOLVLA: Names = Names {
    vision: SMOL_VISION,
    embed_tokens: SMOL_EMBED_TOKENS,
    vlm: SMOL_TEXT,
    expert: SMOL_EXPERT,
};

fn names(variant: Variant) -> &'static Names {
    match variant {
        Variant::Pi0 | Variant::Pi05 => &PI0,
        Variant::SmolVla => &SMOLVLA,
    }
}

/// One SigLIP encoder layer's tensors.
pub struct VitLayerTensors<T> {
    pub ln1: (T, T),
    pub ln2: (T, T),
    /// Taken in f32: the query projection is scaled before it is cast, so it is rounded
    /// once.
    pub q: LinearTensors<T>,
    pub k: LinearTensors<T>,
    pub v: LinearTensors<T>,
    pub o: LinearTensors<T>,
    pub fc1: LinearTensors<T>,
    pub fc2: LinearTensors<T>,
}

/// The vision tower and the multi-modal projector: matmul weights, biases and the
/// position embedding in the compute dtype, the layer norms in f32.
pub struct VitTensors<T> {
    /// [width, 3, patch, patch], as the convolution stores it.
    pub patch_w: T,
    pub patch_b: T,
    pub pos: T,
    pub layers: Vec<VitLayerTensors<T>>,
    pub post_ln: (T, T),
    /// Into the prefix width: pi0's multi-modal projector, or SmolVLA's connector
    /// projection (over the pixel-shuffled tokens, without a bias).
    pub projector: T,
    pub projector_bias: Option<T>,
}

impl<T> VitTensors<T> {
    /// `shuffle`: SmolVLA's pixel-shuffle scale factor (its connector), None for pi0's
    /// projector.
    pub fn declare<S: Source<Tensor = T>>(
        s: &mut Scope<S>,
        cfg: &VisionConfig,
        vision_prefix: &str,
        shuffle: Option<usize>,
        out_width: usize,
        dt: DType,
    ) -> Result<Self> {
        let (d, p) = (cfg.width, cfg.patch_size);
        let mut tower = s.under(vision_prefix);
        let mut emb = tower.pp("embeddings");
        let patch = Init::Linear { fan_in: 3 * p * p };
        let patch_w = emb.tensor("patch_embedding.weight", &[d, 3, p, p], patch, dt)?;
        let patch_b = emb.tensor("patch_embedding.bias", &[d], Init::Small, dt)?;
        let tokens = cfg.tokens_per_image();
        let pos = emb.tensor(
            "position_embedding.weight",
            &[tokens, d],
            Init::Uniform(0.5),
            dt,
        )?;
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let mut l = tower.pp(format_args!("encoder.layers.{i}"));
            let mut attn = l.pp("self_attn");
            let (q, k, v, o) = (
                attn.linear("q_proj", d, d, DType::F32)?,
                attn.linear("k_proj", d, d, dt)?,
                attn.linear("v_proj", d, d, dt)?,
                attn.linear("out_proj", d, d, dt)?,
            );
            layers.push(VitLayerTensors {
                ln1: l.layer_norm("layer_norm1", d)?,
                ln2: l.layer_norm("layer_norm2", d)?,
                q,
                k,
                v,
                o,
                fc1: l.linear("mlp.fc1", cfg.mlp_dim, d, dt)?,
                fc2: l.linear("mlp.fc2", d, cfg.mlp_dim, dt)?,
            });
        }
        let post_ln = tower.layer_norm("post_layernorm", d)?;
        let (projector, projector_bias) = match shuffle {
            None => {
                let l = s.linear(PROJECTOR.trim_end_matches('.'), out_width, d, dt)?;
                (l.weight, Some(l.bias))
            }
            Some(f) => (s.weight(SMOL_CONNECTOR, out_width, d * f * f, dt)?, None),
        };
        Ok(VitTensors {
            patch_w,
            patch_b,
            pos,
            layers,
            post_ln,
            projector,
            projector_bias,
        })
    }
}

/// An RMSNorm: a plain scale [width] in f32 (Gemma's stores w of its (1 + w) scale,
/// Llama's the scale itself), or pi0.5's adaRMS `dense` projection [3 * width, cond] of
/// the conditioning vector.
pub enum NormTensors<T> {
    Scale(T),
    Ada(LinearTensors<T>),
}

/// How a decoder stack is laid out beyond its dimensions.
#[derive(Debug, Clone, Copy)]
pub struct StackLayout {
    /// Some(cond width) for pi0.5's adaRMS norms.
    pub ada_cond: Option<usize>,
    /// Llama's norms (the scale itself, seeded near one) rather than Gemma's (1 + w).
    pub llama: bool,
    /// SmolVLA's expert: which layers cross-attend, and the width of the prefix keys and
    /// values their K/V projections read (the VLM's K/V heads x head width).
    pub cross: Option<(SmolVlaConfig, usize)>,
    /// The stack's own tokens attend causally among themselves (SmolVLA's action tokens);
    /// otherwise all to all.
    pub causal: bool,
}

impl StackLayout {
    pub fn gemma(ada_cond: Option<usize>) -> StackLayout {
        StackLayout {
            ada_cond,
            llama: false,
            cross: None,
            causal: false,
        }
    }

    /// The stack of `cfg`'s family: `expert` picks the action expert's.
    pub fn of(cfg: &ModelConfig, expert: bool) -> StackLayout {
        match (cfg.variant, cfg.smolvla) {
            (Variant::Pi05, _) if expert => Self::gemma(Some(cfg.expert.width)),
            (Variant::SmolVla, Some(m)) => StackLayout {
                ada_cond: None,
                llama: true,
                cross: expert.then_some((m, cfg.vlm.num_kv_heads * cfg.vlm.head_dim)),
                causal: expert,
            },
            _ => Self::gemma(None),
        }
    }

    /// Whether layer `i` cross-attends to the prefix.
    pub fn cross_layer(&self, i: usize) -> bool {
        self.cross.is_some_and(|(m, _)| m.cross_layer(i))
    }
}

impl<T> NormTensors<T> {
    fn declare<S: Source<Tensor = T>>(
        s: &mut Scope<S>,
        name: &str,
        width: usize,
        layout: &StackLayout,
        dt: DType,
    ) -> Result<Self> {
        let init = if layout.llama {
            Init::NearOne
        } else {
            Init::Small
        };
        Ok(match layout.ada_cond {
            None => Self::Scale(s.pp(name).tensor("weight", &[width], init, DType::F32)?),
            Some(cond) => Self::Ada(s.pp(name).linear("dense", 3 * width, cond, dt)?),
        })
    }
}

/// One Gemma decoder layer's tensors (no biases).
pub struct GemmaLayerTensors<T> {
    /// Taken in f32, scaled before it is cast (see [`VitLayerTensors::q`]).
    pub q: T,
    pub k: T,
    pub v: T,
    pub o: T,
    pub gate: T,
    pub up: T,
    pub down: T,
    pub input_norm: NormTensors<T>,
    pub post_norm: NormTensors<T>,
}

/// A Gemma stack under `prefix` (the prefix VLM or the action expert).
pub struct GemmaTensors<T> {
    pub layers: Vec<GemmaLayerTensors<T>>,
    pub final_norm: NormTensors<T>,
}

impl<T> GemmaTensors<T> {
    pub fn declare<S: Source<Tensor = T>>(
        s: &mut Scope<S>,
        prefix: &str,
        cfg: &GemmaConfig,
        layout: &StackLayout,
        dt: DType,
    ) -> Result<Self> {
        let (d, hd) = (cfg.width, cfg.head_dim);
        let (heads, kv) = (cfg.num_heads * hd, cfg.num_kv_heads * hd);
        let mut stack = s.under(prefix);
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let mut l = stack.pp(format_args!("layers.{i}"));
            // A cross-attending layer projects the prefix's keys and values, not its own
            // tokens.
            let kv_in = match layout.cross {
                Some((_, width)) if layout.cross_layer(i) => width,
                _ => d,
            };
            layers.push(GemmaLayerTensors {
                q: l.weight("self_attn.q_proj", heads, d, DType::F32)?,
                k: l.weight("self_attn.k_proj", kv, kv_in, dt)?,
                v: l.weight("self_attn.v_proj", kv, kv_in, dt)?,
                o: l.weight("self_attn.o_proj", d, heads, dt)?,
                gate: l.weight("mlp.gate_proj", cfg.mlp_dim, d, dt)?,
                up: l.weight("mlp.up_proj", cfg.mlp_dim, d, dt)?,
                down: l.weight("mlp.down_proj", d, cfg.mlp_dim, dt)?,
                input_norm: NormTensors::declare(&mut l, "input_layernorm", d, layout, dt)?,
                post_norm: NormTensors::declare(&mut l, "post_attention_layernorm", d, layout, dt)?,
            });
        }
        let final_norm = NormTensors::declare(&mut stack, "norm", d, layout, dt)?;
        Ok(GemmaTensors { layers, final_norm })
    }
}

/// How the expert takes in the state and the flow-matching time.
pub enum HeadTensors<T> {
    /// A state token's projection; time mixed into the action tokens by an MLP over
    /// [action, time].
    Pi0 {
        state_proj: LinearTensors<T>,
        time_in: LinearTensors<T>,
        time_out: LinearTensors<T>,
    },
    /// The time's MLP, whose output conditions the adaRMS norms.
    Pi05 {
        time_in: LinearTensors<T>,
        time_out: LinearTensors<T>,
    },
    /// pi0's time MLP; the state token is projected to the VLM's width and is the
    /// prefix's last token.
    SmolVla {
        state_proj: LinearTensors<T>,
        time_in: LinearTensors<T>,
        time_out: LinearTensors<T>,
    },
}

/// The action expert: its Gemma stack and the action / time / state projections.
pub struct ExpertTensors<T> {
    pub stack: GemmaTensors<T>,
    pub head: HeadTensors<T>,
    pub action_in: LinearTensors<T>,
    pub action_out: LinearTensors<T>,
}

impl<T> ExpertTensors<T> {
    pub fn declare<S: Source<Tensor = T>>(
        s: &mut Scope<S>,
        cfg: &ModelConfig,
        dt: DType,
    ) -> Result<Self> {
        let (e, d) = (cfg.expert.width, cfg.action_dim);
        let layout = StackLayout::of(cfg, true);
        let stack = GemmaTensors::declare(s, names(cfg.variant).expert, &cfg.expert, &layout, dt)?;
        let head = match cfg.variant {
            Variant::Pi0 => HeadTensors::Pi0 {
                state_proj: s.linear("state_proj", e, cfg.state_dim, dt)?,
                time_in: s.linear("action_time_mlp_in", e, 2 * e, dt)?,
                time_out: s.linear("action_time_mlp_out", e, e, dt)?,
            },
            Variant::Pi05 => HeadTensors::Pi05 {
                time_in: s.linear("time_mlp_in", e, e, dt)?,
                time_out: s.linear("time_mlp_out", e, e, dt)?,
            },
            Variant::SmolVla => HeadTensors::SmolVla {
                state_proj: s.linear("state_proj", cfg.vlm.width, cfg.state_dim, dt)?,
                time_in: s.linear("action_time_mlp_in", e, 2 * e, dt)?,
                time_out: s.linear("action_time_mlp_out", e, e, dt)?,
            },
        };
        Ok(ExpertTensors {
            stack,
            head,
            action_in: s.linear("action_in_proj", e, d, dt)?,
            action_out: s.linear("action_out_proj", d, e, dt)?,
        })
    }
}

/// The whole policy's tensors.
pub struct PolicyTensors<T> {
    pub vit: VitTensors<T>,
    /// [vocab, width]; a checkpoint may store only the tied LM head instead.
    pub embed_tokens: T,
    pub vlm: GemmaTensors<T>,
    pub expert: ExpertTensors<T>,
}

impl<T> PolicyTensors<T> {
    /// Declares every tensor of `cfg`'s model, matmul weights in `dt`.
    pub fn declare<S: Source<Tensor = T>>(
        source: &mut S,
        cfg: &ModelConfig,
        dt: DType,
    ) -> Result<Self> {
        let mut s = Scope::root(source);
        let (vocab, width) = (cfg.vlm.vocab_size, cfg.vlm.width);
        // Scaled by sqrt(width) in the forward pass, so unit-scale tokens come from a
        // 1/sqrt(width) half-width.
        let embed = Init::Uniform((3.0 / width as f32).sqrt());
        let n = names(cfg.variant);
        let shuffle = cfg.smolvla.map(|m| m.scale_factor);
        let vlm_layout = StackLayout::of(cfg, false);
        Ok(PolicyTensors {
            vit: VitTensors::declare(&mut s, &cfg.vision, n.vision, shuffle, width, dt)?,
            embed_tokens: s.tensor(n.embed_tokens, &[vocab, width], embed, dt)?,
            vlm: GemmaTensors::declare(&mut s, n.vlm, &cfg.vlm, &vlm_layout, dt)?,
            expert: ExpertTensors::declare(&mut s, cfg, dt)?,
        })
    }
}

/// Every tensor `cfg`'s model reads, with its shape and seeded initialisation.
pub fn tensor_specs(cfg: &ModelConfig) -> Vec<TensorSpec> {
    let mut specs = Specs::default();
    PolicyTensors::declare(&mut specs, cfg, DType::F32).expect("a listing takes nothing");
    specs.0
}

/// Deterministic weights for `cfg`: the same config and seed give the same tensors.
pub fn seeded_weights(cfg: &ModelConfig, device: &Device) -> Result<Weights> {
    Weights::seeded(tensor_specs(cfg), cfg.init_seed, device)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The listing names each tensor once, and declaring over the weights takes exactly
    /// the listed tensors, in the listed shapes, for both variants.
    #[test]
    fn the_listing_is_what_a_declaration_takes() {
        for variant in [Variant::Pi0, Variant::Pi05, Variant::SmolVla] {
            let mut cfg = ModelConfig::preset("tiny").unwrap();
            cfg.variant = variant;
            if variant == Variant::SmolVla {
                cfg = ModelConfig::preset("smolvla-tiny").unwrap();
            }
            let specs = tensor_specs(&cfg);
            let listed: std::collections::HashSet<&str> =
                specs.iter().map(|s| s.name.as_str()).collect();
            assert_eq!(
                listed.len(),
                specs.len(),
                "{variant:?}: a name listed twice"
            );
            let mut w = seeded_weights(&cfg, &Device::Cpu).unwrap();
            let t = PolicyTensors::declare(&mut w, &cfg, DType::F32).unwrap();
            assert!(w.names().is_empty(), "{variant:?}: left {:?}", w.names());
            let shape = t.vit.layers[1].fc1.weight.dims().to_vec();
            let fc1 = format!("{}encoder.layers.1.mlp.fc1.weight", names(variant).vision);
            let listed = specs.iter().find(|s| s.name == fc1).unwrap();
            assert_eq!(shape, listed.shape);
        }
    }

    /// SmolVLA's cross-attending expert layers project the prefix's K/V heads, the joint
    /// ones their own tokens; the connector's projection reads the pixel-shuffled tokens.
    #[test]
    fn smolvla_s_shapes_follow_its_layout() {
        let cfg = ModelConfig::preset("smolvla-tiny").unwrap();
        let specs = tensor_specs(&cfg);
        let shape = |name: &str| {
            specs
                .iter()
                .find(|s| s.name == name)
                .unwrap_or_else(|| panic!("{name} not listed"))
                .shape
                .clone()
        };
        let e = SMOL_EXPERT;
        assert_eq!(
            shape(&format!("{e}layers.0.self_attn.k_proj.weight")),
            [32, 48]
        );
        assert_eq!(
            shape(&format!("{e}layers.1.self_attn.k_proj.weight")),
            [32, 32]
        );
        assert_eq!(
            shape(&format!("{e}layers.1.self_attn.q_proj.weight")),
            [64, 48]
        );
        assert_eq!(shape(&format!("{SMOL_CONNECTOR}.weight")), [64, 128]);
        assert_eq!(shape("state_proj.weight"), [64, 8]);
        assert!(specs
            .iter()
            .all(|s| !s.name.ends_with("connector.modality_projection.proj.bias")));
    }

    /// A query projection is taken in f32 whatever the compute dtype, so it is scaled
    /// before it is rounded; the rest arrive in the compute dtype, norms in f32.
    #[test]
    fn each_tensor_arrives_in_the_dtype_its_layer_keeps() {
        let cfg = ModelConfig::preset("tiny").unwrap();
        let mut w = seeded_weights(&cfg, &Device::Cpu).unwrap();
        let t = PolicyTensors::declare(&mut w, &cfg, DType::BF16).unwrap();
        assert_eq!(t.vit.layers[0].q.weight.dtype(), DType::F32);
        assert_eq!(t.vit.layers[0].k.weight.dtype(), DType::BF16);
        assert_eq!(t.vit.layers[0].ln1.0.dtype(), DType::F32);
        assert_eq!(t.vlm.layers[0].q.dtype(), DType::F32);
        assert_eq!(t.vlm.layers[0].down.dtype(), DType::BF16);
        assert!(matches!(&t.vlm.final_norm, NormTensors::Scale(s) if s.dtype() == DType::F32));
        assert_eq!(t.embed_tokens.dtype(), DType::BF16);
    }
}
