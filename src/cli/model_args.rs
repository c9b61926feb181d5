//! The command-line options that pick a model and where it runs, shared by `serve`,
//! `bench` and `calibrate`; and the fitted adaptor's, which `serve` and `bench` take.

use anyhow::Context;
use std::path::PathBuf;

use crate::model::kernels::{Compute, IsaChoice, Kernels};
use crate::model::load::device::DeviceChoice;
use crate::model::load::precision::DtypeChoice;
use crate::model::sampling::schedule::MidTime;
use crate::model::{LoadOptions, Policy};

#[derive(clap::Args, Debug, Clone)]
pub struct ModelArgs {
    #[arg(
        long = "model",
        value_name = "MODEL",
        env = "VLA_MODEL",
        default_value = "small",
        help = model_help()
    )]
    pub name: String,
    /// tokenizer.json to use instead of the model directory's.
    #[arg(long, env = "VLA_TOKENIZER")]
    pub tokenizer: Option<PathBuf>,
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
    /// Where two-step sampling takes its second velocity, strictly between 0 and 1 [default:
    /// the adaptor's; 0.3, the paper's, without one]. `calibrate` fits the adaptor there
    /// and records it in the adaptor's file; serving with an adaptor fitted elsewhere is
    /// refused.
    #[arg(long, env = "VLA_TWO_STEP_MID_TIME", value_parser = crate::cli::values::mid_time)]
    pub two_step_mid_time: Option<MidTime>,
}

/// Which fitted two-step adaptor a served model uses.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct AdaptorArgs {
    /// Fitted two-step adaptor (adaptor.safetensors); plain two-step Euler without one.
    #[arg(
        long,
        alias = "adapter",
        env = "VLA_ADAPTOR",
        conflicts_with = "no_adaptor"
    )]
    pub adaptor: Option<PathBuf>,
    /// Ignore the model directory's adaptor.safetensors: plain two-step Euler (to compare
    /// the two on one model).
    #[arg(long, alias = "no-adapter", env = "VLA_NO_ADAPTOR")]
    pub no_adaptor: bool,
}

/// `--model`'s help, listing the presets the loader knows (the one list,
/// [`crate::model::presets::PRESETS`]).
fn model_help() -> String {
    format!(
        "A preset ({}: seeded random weights), `{}` or `{}` (the trained pick-cube policies, \
         pi0 and SmolVLA) or a model directory (vla-serve's own or a LeRobot pi0 / pi0.5 / \
         SmolVLA policy)",
        crate::model::presets::PRESETS.join(", "),
        crate::model::load::demo::DEMO,
        crate::model::load::demo::DEMO_SMOLVLA
    )
}

impl ModelArgs {
    /// Loads the model on the `--device` in the `--dtype`, with the adaptor `adaptor`
    /// says (none given: the model directory's own).
    pub fn load(&self, adaptor: &AdaptorArgs) -> anyhow::Result<Policy> {
        self.load_with(LoadOptions {
            adaptor: adaptor.adaptor.clone(),
            no_adaptor: adaptor.no_adaptor,
            ..Default::default()
        })
    }

    /// Loads the model as `load` does, `opts` deciding the adaptor and whether missing
    /// normaliser statistics are allowed (either way when `--allow-unnormalized`).
    pub fn load_with(&self, opts: LoadOptions) -> anyhow::Result<Policy> {
        let device = self.device.open()?;
        let opts = LoadOptions {
            compute: Compute::chosen(self.kernels, self.cpu_isa),
            tokenizer: self.tokenizer.clone(),
            dtype: Some(self.dtype.resolve(&device)),
            allow_unnormalized: self.allow_unnormalized || opts.allow_unnormalized,
            two_step_mid: self.two_step_mid_time.or(opts.two_step_mid),
            ..opts
        };
        Policy::load(&self.name, &opts, &device).with_context(|| format!("loading `{}`", self.name))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        model: ModelArgs,
    }

    /// The help lists every preset the loader takes, and no name it refuses.
    #[test]
    fn the_help_lists_the_presets_the_loader_takes() {
        let help = Cli::command().render_help().to_string();
        for name in crate::model::presets::PRESETS {
            assert!(help.contains(name), "{name} missing from: {help}");
            assert!(crate::model::ModelConfig::preset(name).is_some());
        }
        assert!(help.contains("`demo`"), "{help}");
        assert!(!help.contains("pi0, pi05"), "{help}");
    }
}
