//! The command-line options that pick a model, shared by `serve` and `bench`.

use anyhow::Context;
use std::path::PathBuf;

use crate::model::cpu::{IsaChoice, Kernels};
use crate::model::device::DeviceChoice;
use crate::model::precision::DtypeChoice;
use crate::model::{LoadOptions, Policy};

#[derive(clap::Args, Debug, Clone)]
pub struct ModelArgs {
    /// Preset name (tiny, small, pi0, pi05) or model directory.
    #[arg(
        long = "model",
        value_name = "MODEL",
        env = "VLA_MODEL",
        default_value = "small"
    )]
    pub name: String,
    /// tokenizer.json to use instead of the model directory's.
    #[arg(long, env = "VLA_TOKENIZER")]
    pub tokenizer: Option<PathBuf>,
    /// Fitted two-step adaptor (adapter.safetensors); plain two-step Euler without one.
    #[arg(long, env = "VLA_ADAPTER")]
    pub adapter: Option<PathBuf>,
    /// Instruction set of the CPU's element-wise kernels: `auto` (the best the CPU has),
    /// or a ceiling: `avx512`, `avx2`, `scalar` (to compare them on one machine; gemm's
    /// matmuls always take the CPU's best).
    #[arg(long, env = "VLA_CPU_ISA", default_value = "auto")]
    pub cpu_isa: IsaChoice,
    /// `fast`: the CPU kernels; `generic`: candle's ops for every stage, the code a GPU
    /// runs (slower on the CPU; to check that path without a GPU).
    #[arg(long, env = "VLA_KERNELS", value_enum, default_value = "fast")]
    pub kernels: Kernels,
    /// Where the model runs: `auto` (CUDA device 0 in a CUDA build when it opens, else the
    /// CPU), `cpu`, `cuda` or `cuda:N`.
    #[arg(long, env = "VLA_DEVICE", default_value = "auto")]
    pub device: DeviceChoice,
    /// What the weights are stored and multiplied in: `auto` (bf16 on a GPU, f32 on the
    /// CPU), `f32`, `bf16` or `f16`. Norms, softmax and the sampler stay f32 in any case.
    #[arg(long, env = "VLA_DTYPE", value_enum, default_value = "auto")]
    pub dtype: DtypeChoice,
    /// Serve a LeRobot policy whose normaliser statistics (its policy_preprocessor.json,
    /// policy_postprocessor.json or their .safetensors) are missing, passing the state and
    /// actions through un-normalised: its actions are then in the model's units, not the
    /// robot's. Without this, such a policy is refused.
    #[arg(long, env = "VLA_ALLOW_UNNORMALIZED")]
    pub allow_unnormalized: bool,
}

impl ModelArgs {
    /// Loads the model on the `--device` in the `--dtype`.
    pub fn load(&self) -> anyhow::Result<Policy> {
        check_model_dir(&self.name)?;
        crate::model::cpu::isa::set_limit(self.cpu_isa);
        crate::model::cpu::set_kernels(self.kernels);
        let device = self.device.open()?;
        let opts = LoadOptions {
            adapter: self.adapter.clone(),
            tokenizer: self.tokenizer.clone(),
            no_adapter: false,
            dtype: Some(self.dtype.resolve(&device)),
            allow_unnormalized: self.allow_unnormalized,
        };
        Policy::load(&self.name, &opts, &device).with_context(|| format!("loading `{}`", self.name))
    }
}

/// A `--model` that names no preset must be a directory with a `config.json`: says which
/// of these is wrong, before any loading, since a deployment whose model volume is
/// missing or still empty is the common case and "No such file" would not say which.
fn check_model_dir(name: &str) -> anyhow::Result<()> {
    use crate::model::config::{ModelConfig, PRESETS};
    if ModelConfig::preset(name).is_some() {
        return Ok(());
    }
    let dir = std::path::Path::new(name);
    let wants = "a model directory holds vla-serve's config.json and model.safetensors, \
                 or is a LeRobot pi0 / pi0.5 policy directory (config.json, model.safetensors)";
    if !dir.exists() {
        anyhow::bail!(
            "`{name}` is neither a preset ({}) nor a model directory: nothing is at that path \
             (is the model volume mounted there?)",
            PRESETS.join(", ")
        );
    }
    if !dir.is_dir() {
        anyhow::bail!("`{name}` is a file, not a model directory: {wants}");
    }
    if !dir.join("config.json").is_file() {
        let empty = std::fs::read_dir(dir).is_ok_and(|mut d| d.next().is_none());
        anyhow::bail!(
            "model directory `{name}` {}: {wants}",
            if empty {
                "is empty"
            } else {
                "has no config.json"
            }
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::check_model_dir;

    fn message(name: &str) -> String {
        check_model_dir(name).unwrap_err().to_string()
    }

    #[test]
    fn a_missing_or_empty_model_directory_is_named_as_such() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("model");
        let name = dir.to_str().unwrap();
        let missing = message(name);
        assert!(
            missing.contains("neither a preset") && missing.contains("nothing is at that path")
        );
        std::fs::create_dir(&dir).unwrap();
        assert!(message(name).contains("is empty"), "{}", message(name));
        std::fs::write(dir.join("model.safetensors"), b"").unwrap();
        let no_config = message(name);
        assert!(no_config.contains("has no config.json") && no_config.contains("LeRobot"));
        assert!(message(dir.join("model.safetensors").to_str().unwrap()).contains("is a file"));
        std::fs::write(dir.join("config.json"), b"{}").unwrap();
        check_model_dir(name).unwrap();
        check_model_dir("tiny").unwrap();
    }
}
