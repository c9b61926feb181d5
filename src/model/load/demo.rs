//! The trained pick-cube policies that ship with vla-serve, LeRobot policy directories in
//! the source tree's `models/` (how they were made: `training/pick_cube/`):
//! `--model demo` (pi0, `models/demo/`) and `--model demo-smolvla` (SmolVLA,
//! `models/demo-smolvla/`) serve them like any LeRobot directory.
//!
//! Each is looked for beside the binary (`<binary's folder>/models/<name>`, or
//! `<prefix>/share/vla-serve/models/<name>` for a binary in `<prefix>/bin`, as the
//! container images lay them out), then in the source tree the binary was built from (so
//! `cargo run` and `cargo install --path .` find them with no setup).

use std::path::{Path, PathBuf};

use crate::model::error::{ModelError, Result};

/// The name `--model` takes for the pi0 demo policy (the default one).
pub const DEMO: &str = "demo";
/// The name `--model` takes for the SmolVLA demo policy.
pub const DEMO_SMOLVLA: &str = "demo-smolvla";
/// Every shipped policy's name, as `--model` takes it.
pub const DEMOS: [&str; 2] = [DEMO, DEMO_SMOLVLA];

/// The places a shipped policy's directory is looked for, in order.
fn candidates(name: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(Path::to_path_buf))
    {
        out.push(dir.join("models").join(name));
        // An install under a prefix: bin/ and share/vla-serve/ side by side.
        if let Some(prefix) = dir.parent() {
            out.push(prefix.join("share/vla-serve/models").join(name));
        }
    }
    out.push(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models")
            .join(name),
    );
    out
}

/// The directory `model` names: a shipped policy's when it is one of [`DEMOS`], else
/// `model` itself.
pub fn resolve(model: &str) -> Result<PathBuf> {
    if !DEMOS.contains(&model) {
        return Ok(PathBuf::from(model));
    }
    let tried = candidates(model);
    tried
        .iter()
        .find(|d| d.join("config.json").is_file())
        .cloned()
        .ok_or_else(|| {
            let list: Vec<String> = tried.iter().map(|d| d.display().to_string()).collect();
            ModelError::Config(format!(
                "the shipped policy `{model}` is not installed: none of {} holds it; copy the \
                 source tree's models/{model} beside the binary, or pass that directory's path \
                 to --model",
                list.join(", ")
            ))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn other_names_pass_through_and_the_demo_is_found_in_the_source_tree() {
        assert_eq!(resolve("some/dir").unwrap(), PathBuf::from("some/dir"));
        let dir = resolve(DEMO).unwrap();
        assert!(dir.join("model.safetensors").is_file(), "{}", dir.display());
        assert!(dir.join("tokenizer.json").is_file(), "{}", dir.display());
    }

    /// The shipped model is what a newcomer starts first: loading it warns of nothing
    /// (its own-size dimensions are information, see `lerobot::dims::variant_remark`).
    #[test]
    fn the_demo_loads_without_a_warning() {
        let extra = ["tokenizer.json", "adaptor.safetensors"];
        let dir = resolve(DEMO).unwrap();
        let p = crate::model::load::lerobot::load(&dir, &extra, false, &candle_core::Device::Cpu)
            .unwrap();
        assert!(p.notes.is_empty(), "{:?}", p.notes);
        assert!(
            p.info
                .iter()
                .any(|i| i.contains("paligemma_variant is gemma_2b")),
            "{:?}",
            p.info
        );
    }

    /// The SmolVLA demo loads as SmolVLA (its VLM's heads from `vlm_config.json` beside
    /// it) and, like the pi0 one, warns of nothing.
    #[test]
    fn the_smolvla_demo_loads_as_smolvla_without_a_warning() {
        let extra = ["tokenizer.json", "adaptor.safetensors"];
        let dir = resolve(DEMO_SMOLVLA).unwrap();
        assert!(dir.ends_with("models/demo-smolvla"), "{}", dir.display());
        let p = crate::model::load::lerobot::load(&dir, &extra, false, &candle_core::Device::Cpu)
            .unwrap();
        assert!(p.notes.is_empty(), "{:?}", p.notes);
        assert_eq!(p.cfg.variant, crate::model::config::Variant::SmolVla);
        assert!(
            dir.join("adaptor.safetensors").is_file(),
            "{}",
            dir.display()
        );
    }
}
