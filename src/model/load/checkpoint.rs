//! `model.safetensors`, memory-mapped: the header's names and shapes are read first, so a
//! checkpoint that does not fit the config is refused naming the tensor before any tensor
//! is read, and then only the tensors the model uses are copied out (an unused one, such
//! as LeRobot's expert LM head, a gigabyte at the real dimensions, never reaches memory).

use candle_core::safetensors::MmapedSafetensors;
use candle_core::Device;
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use crate::model::error::{ModelError, Result};
use crate::model::weights::{TensorSpec, Weights, EMBED_TOKENS, LM_HEAD};

/// Tensor shapes by canonical name (without LeRobot's `model.` prefix).
pub type Shapes = BTreeMap<String, Vec<usize>>;

pub struct Checkpoint {
    path: PathBuf,
    st: MmapedSafetensors,
    /// (canonical name, stored name), in the header's order.
    names: Vec<(String, String)>,
    shapes: Shapes,
}

impl Checkpoint {
    /// Maps the file and reads its header; no tensor is read.
    pub fn open(path: &Path) -> Result<Checkpoint> {
        // SAFETY: the map is read-only and lives only while the tensors are copied out of
        // it, within the loader's call. A checkpoint file changed or truncated by another
        // process meanwhile would be undefined behaviour; model directories are not written
        // while a server loads them (deployments mount them read-only).
        let st = unsafe { MmapedSafetensors::new(path) }.map_err(|e| ModelError::io(path, e))?;
        let mut names = Vec::new();
        let mut shapes = Shapes::new();
        for (stored, view) in st.tensors() {
            let canonical = stored.strip_prefix("model.").unwrap_or(&stored).to_string();
            shapes.insert(canonical.clone(), view.shape().to_vec());
            names.push((canonical, stored));
        }
        Ok(Checkpoint {
            path: path.to_path_buf(),
            st,
            names,
            shapes,
        })
    }

    pub fn shapes(&self) -> &Shapes {
        &self.shapes
    }

    /// Checks every tensor of `specs` (the model's) against the header, as
    /// [`Weights::check`] does the loaded tensors: the first missing or misshapen one is
    /// the error, with its name and both shapes. The language embedding may be stored as
    /// the tied LM head.
    pub fn check(&self, specs: &[TensorSpec]) -> Result<()> {
        for spec in specs {
            let stored = match self.shapes.get(&spec.name) {
                Some(shape) => shape,
                None if spec.name == EMBED_TOKENS && self.shapes.contains_key(LM_HEAD) => {
                    &self.shapes[LM_HEAD]
                }
                None => {
                    let tied = match spec.name == EMBED_TOKENS {
                        true => format!(" (or the tied {LM_HEAD})"),
                        false => String::new(),
                    };
                    return Err(ModelError::MissingTensor {
                        name: format!("{}{tied}", spec.name),
                        expected: spec.shape.clone(),
                    });
                }
            };
            if *stored != spec.shape {
                return Err(ModelError::TensorShape {
                    name: spec.name.clone(),
                    expected: spec.shape.clone(),
                    actual: stored.clone(),
                });
            }
        }
        Ok(())
    }

    /// [`check`](Checkpoint::check)s `specs`, then reads their tensors (the tied LM head
    /// when the embedding itself is absent). Returns them and the stored names of the
    /// tensors left unread, LM heads aside (a Gemma's is its embedding, tied).
    pub fn load(&self, specs: &[TensorSpec], device: &Device) -> Result<(Weights, Vec<String>)> {
        self.check(specs)?;
        let needed: HashSet<&str> = specs.iter().map(|s| s.name.as_str()).collect();
        let tied = !self.shapes.contains_key(EMBED_TOKENS);
        let mut weights = Weights::empty();
        let mut unused = Vec::new();
        for (canonical, stored) in &self.names {
            if needed.contains(canonical.as_str()) || (tied && canonical == LM_HEAD) {
                let t = self
                    .st
                    .load(stored, device)
                    .map_err(|e| ModelError::io(&self.path, e))?;
                weights.insert(canonical.clone(), t);
            } else if canonical != LM_HEAD {
                unused.push(stored.clone());
            }
        }
        Ok((weights, unused))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::ModelConfig;
    use crate::model::layers::tensors::{seeded_weights, tensor_specs};

    fn saved(edit: impl FnOnce(&mut Weights)) -> (tempfile::TempDir, PathBuf) {
        let cfg = ModelConfig::preset("tiny").unwrap();
        let mut w = seeded_weights(&cfg, &Device::Cpu).unwrap();
        edit(&mut w);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        w.save(&path).unwrap();
        (dir, path)
    }

    #[test]
    fn the_model_s_tensors_are_read_and_the_rest_reported() {
        let specs = tensor_specs(&ModelConfig::preset("tiny").unwrap());
        let (_dir, path) = saved(|w| {
            let extra = candle_core::Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu);
            w.insert("stray.weight".into(), extra.unwrap());
        });
        let (mut w, unused) = Checkpoint::open(&path)
            .unwrap()
            .load(&specs, &Device::Cpu)
            .unwrap();
        assert_eq!(unused, ["stray.weight"]);
        w.check(&specs).unwrap();
        assert_eq!(w.names().len(), specs.len());
        w.take(&specs[0].name, &specs[0].shape).unwrap();
    }

    /// A tensor that does not fit the config is refused from the header, naming it.
    #[test]
    fn a_misshapen_or_missing_tensor_is_named() {
        let specs = tensor_specs(&ModelConfig::preset("tiny").unwrap());
        let name = specs[3].name.clone();
        let (_dir, path) = saved(|w| {
            w.tensors_mut().insert(
                name.clone(),
                candle_core::Tensor::zeros(7, candle_core::DType::F32, &Device::Cpu).unwrap(),
            );
        });
        let err = Checkpoint::open(&path)
            .unwrap()
            .load(&specs, &Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains(&name) && err.contains("[7]"), "{err}");
        let (_dir, path) = saved(|w| {
            w.tensors_mut().remove(EMBED_TOKENS);
        });
        let err = Checkpoint::open(&path)
            .unwrap()
            .check(&specs)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("missing tensor") && err.contains(LM_HEAD),
            "{err}"
        );
    }
}
