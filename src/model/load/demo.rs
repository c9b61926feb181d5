//! `demo`: the trained pick-cube policy that ships with vla-serve, a LeRobot pi0
//! directory (`models/demo/` in the source tree; how it was made:
//! `training/pick_cube/`). `--model demo` serves it like any LeRobot directory.
//!
//! It is looked for beside the binary (`<binary's folder>/models/demo`, or
//! `<prefix>/share/vla-serve/models/demo` for a binary in `<prefix>/bin`, as the container
//! images lay it out), then in the source tree the binary was built from (so `cargo run`
//! and `cargo install --path .` find it with no setup).

use std::path::{Path, PathBuf};

use crate::model::error::{ModelError, Result};

/// The name `--model` takes for the demo policy.
pub const DEMO: &str = "demo";

/// The places the demo directory is looked for, in order.
fn candidates() -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(Path::to_path_buf))
    {
        out.push(dir.join("models").join(DEMO));
        // An install under a prefix: bin/ and share/vla-serve/ side by side.
        if let Some(prefix) = dir.parent() {
            out.push(prefix.join("share/vla-serve/models").join(DEMO));
        }
    }
    out.push(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models")
            .join(DEMO),
    );
    out
}

/// The directory `model` names: the demo's when it is `demo`, else `model` itself.
pub fn resolve(model: &str) -> Result<PathBuf> {
    if model != DEMO {
        return Ok(PathBuf::from(model));
    }
    let tried = candidates();
    tried
        .iter()
        .find(|d| d.join("config.json").is_file())
        .cloned()
        .ok_or_else(|| {
            let list: Vec<String> = tried.iter().map(|d| d.display().to_string()).collect();
            ModelError::Config(format!(
                "the demo policy is not installed: none of {} holds it; copy the source tree's \
                 models/demo beside the binary, or pass that directory's path to --model",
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
}
