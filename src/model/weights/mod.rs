//! Checkpoint tensors by their pi0 / pi0.5 / SmolVLA PyTorch names, from `model.safetensors` or a
//! deterministic seeded initialisation.

pub mod safetensors_write;
pub mod scope;

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::Path;

use crate::model::error::{ModelError, Result};

pub const VISION: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model.";
pub const PROJECTOR: &str = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear.";
pub const LANGUAGE: &str = "paligemma_with_expert.paligemma.model.language_model.";
pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model.";
pub const EMBED_TOKENS: &str =
    "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
/// Released checkpoints often store only the tied LM head.
pub const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";

/// SmolVLA's names (LeRobot's `SmolVLMWithExpertModel`: SmolVLM2 and the action expert).
pub const SMOL_VISION: &str = "vlm_with_expert.vlm.model.vision_model.";
/// The connector's projection after the pixel shuffle (no bias).
pub const SMOL_CONNECTOR: &str = "vlm_with_expert.vlm.model.connector.modality_projection.proj";
pub const SMOL_TEXT: &str = "vlm_with_expert.vlm.model.text_model.";
pub const SMOL_EMBED_TOKENS: &str = "vlm_with_expert.vlm.model.text_model.embed_tokens.weight";
pub const SMOL_EXPERT: &str = "vlm_with_expert.lm_expert.";
/// SmolVLM2's LM head: saved by LeRobot, never used for actions.
pub const SMOL_LM_HEAD: &str = "vlm_with_expert.vlm.lm_head.weight";

/// How the seeded initialisation fills a tensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// Uniform with variance 1 / fan_in (keeps activations at unit scale).
    Linear { fan_in: usize },
    /// Small uniform offsets (biases, RMSNorm's zero-centred scale).
    Small,
    /// LayerNorm scale: 1 plus small offsets.
    NearOne,
    /// Uniform with the given half-width.
    Uniform(f32),
}

#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
}

/// FNV-1a, so each tensor's values depend only on the seed and its own name.
fn name_seed(seed: u64, name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn seeded_values(spec: &TensorSpec, seed: u64) -> Vec<f32> {
    let n: usize = spec.shape.iter().product();
    let mut rng = ChaCha8Rng::seed_from_u64(name_seed(seed, &spec.name));
    let (offset, half) = match spec.init {
        Init::Linear { fan_in } => (0.0, (3.0 / fan_in as f32).sqrt()),
        Init::Small => (0.0, 0.05),
        Init::NearOne => (1.0, 0.05),
        Init::Uniform(h) => (0.0, h),
    };
    (0..n)
        .map(|_| offset + rng.random_range(-half..=half))
        .collect()
}

/// A checkpoint's tensors in the dtypes they were stored in (seeded ones f32), keyed by the
/// canonical (unprefixed) names.
///
/// A layer builds fused and transposed copies of the tensors it reads, so the loaders
/// [`take_as`](Weights::take_as) each one straight in the dtype the layer keeps it in: the
/// checkpoint's tensor goes as the layer's copy is made, the model is never held twice in
/// memory, and a bf16 checkpoint served in bf16 never exists in f32. [`get`](Weights::get) leaves the
/// tensor in place (sharing its storage), for reading without building.
pub struct Weights {
    tensors: HashMap<String, Tensor>,
}

impl Weights {
    fn new(tensors: HashMap<String, Tensor>) -> Weights {
        Weights { tensors }
    }

    /// Deterministic initialisation of `specs` (the model's, from
    /// `crate::model::layers::tensors`): each tensor's values depend only on the seed and
    /// its own name.
    pub fn seeded(specs: Vec<TensorSpec>, seed: u64, device: &Device) -> Result<Weights> {
        let values: Vec<(TensorSpec, Vec<f32>)> = specs
            .into_par_iter()
            .map(|spec| {
                let v = seeded_values(&spec, seed);
                (spec, v)
            })
            .collect();
        let mut tensors = HashMap::new();
        for (spec, v) in values {
            tensors.insert(spec.name, Tensor::from_vec(v, spec.shape, device)?);
        }
        Ok(Weights::new(tensors))
    }

    /// Reads `model.safetensors`; names with LeRobot's `model.` prefix are accepted.
    pub fn from_safetensors(path: &Path, device: &Device) -> Result<Weights> {
        let raw =
            candle_core::safetensors::load(path, device).map_err(|e| ModelError::io(path, e))?;
        let mut w = Weights::new(HashMap::with_capacity(raw.len()));
        for (name, t) in raw {
            let name = name
                .strip_prefix("model.")
                .map(str::to_string)
                .unwrap_or(name);
            w.insert(name, t);
        }
        Ok(w)
    }

    /// No tensors yet; see [`Weights::insert`].
    pub fn empty() -> Weights {
        Weights::new(HashMap::new())
    }

    /// Adds a tensor under its canonical name, in its own dtype.
    pub fn insert(&mut self, name: String, t: Tensor) {
        self.tensors.insert(name, t);
    }

    /// Writes the tensors as `model.safetensors` is read (readable by other users, see
    /// [`crate::model::weights::safetensors_write`]).
    pub fn save(&self, path: &Path) -> Result<()> {
        let tensors = self.tensors.iter().map(|(k, t)| (k.as_str(), t));
        crate::model::weights::safetensors_write::save(tensors, None, path)
    }

    pub fn names(&self) -> Vec<String> {
        self.tensors.keys().cloned().collect()
    }

    pub fn tensors_mut(&mut self) -> &mut HashMap<String, Tensor> {
        &mut self.tensors
    }

    /// The tensor `name` with the expected shape, or an error naming both shapes. It
    /// stays here; the returned tensor shares its storage.
    pub fn get(&self, name: &str, expected: &[usize]) -> Result<Tensor> {
        let key = self.key(name, expected)?;
        Ok(self.tensors[key].clone())
    }

    /// The tensor `name` with the expected shape, removed from these weights, or an error
    /// naming both shapes (a tensor already taken is missing).
    pub fn take(&mut self, name: &str, expected: &[usize]) -> Result<Tensor> {
        let key = self.key(name, expected)?;
        Ok(self.tensors.remove(key).expect("looked up above"))
    }

    /// [`take`](Weights::take), converted from its stored dtype straight to `dtype` (no
    /// copy when they are the same).
    pub fn take_as(&mut self, name: &str, expected: &[usize], dtype: DType) -> Result<Tensor> {
        Ok(self.take(name, expected)?.to_dtype(dtype)?)
    }

    /// Where `name` is stored, once its shape is checked: its own name, or for the
    /// language embedding the tied LM head.
    fn key<'n>(&self, name: &'n str, expected: &[usize]) -> Result<&'n str> {
        let key = match self.tensors.contains_key(name) {
            true => name,
            false if name == EMBED_TOKENS && self.tensors.contains_key(LM_HEAD) => LM_HEAD,
            false if name == EMBED_TOKENS => {
                return Err(ModelError::MissingTensor {
                    name: format!("{name} (or the tied {LM_HEAD})"),
                    expected: expected.to_vec(),
                })
            }
            false => {
                return Err(ModelError::MissingTensor {
                    name: name.to_string(),
                    expected: expected.to_vec(),
                })
            }
        };
        let actual = self.tensors[key].dims();
        if actual != expected {
            return Err(ModelError::TensorShape {
                name: name.to_string(),
                expected: expected.to_vec(),
                actual: actual.to_vec(),
            });
        }
        Ok(key)
    }

    /// Checks every tensor of `specs` (the model's) before any layer is built, so a bad
    /// file fails with the first offending name.
    pub fn check(&self, specs: &[TensorSpec]) -> Result<()> {
        for spec in specs {
            self.key(&spec.name, &spec.shape)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
