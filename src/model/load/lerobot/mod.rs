//! A policy directory as LeRobot 0.6.1's `save_pretrained` writes it for `pi0` and
//! `pi05`: `config.json`, `model.safetensors`, and the pre/post-processor pipelines with
//! their normaliser statistics.
//!
//! Whatever else the directory holds, any config key or tensor the model does not read,
//! and any difference from LeRobot's behaviour that does not change the actions is
//! returned as a note, which the loader logs at start-up. What would change the actions
//! (an unknown processor step, relative actions, a mismatched statistic) is an error.

pub mod config;
pub mod processors;

use candle_core::Device;
use std::path::Path;

use crate::model::config::ModelConfig;
use crate::model::error::{ModelError, Result};
use crate::model::input::conventions::Preprocessing;
use crate::model::input::robot_io::{Normalizer, RobotIo};
use crate::model::weights::{tensor_specs, Weights, LM_HEAD};
use config::{LeRobotConfig, Shapes};

/// The LeRobot expert's LM head: built and saved by LeRobot, never used.
const EXPERT_LM_HEAD: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";

/// Files a LeRobot policy directory may hold that inference needs no part of.
const KNOWN_UNUSED_FILES: &[(&str, &str)] = &[
    ("README.md", "the model card"),
    ("train_config.json", "the training run's settings"),
    (".gitattributes", "git settings"),
];

pub struct LeRobotPolicy {
    pub cfg: ModelConfig,
    pub weights: Weights,
    pub io: RobotIo,
    /// The hub name of the tokenizer the preprocessor loads, if it names one.
    pub tokenizer_name: Option<String>,
    /// Ignored files, keys and tensors, and other start-up remarks.
    pub notes: Vec<String>,
}

/// Whether `dir/config.json` is LeRobot's; a missing or unreadable file is not.
pub fn is_lerobot_dir(dir: &Path) -> bool {
    std::fs::read_to_string(dir.join("config.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|j| config::is_lerobot(&j))
}

/// Loads a LeRobot pi0 / pi0.5 directory. `extra_files` are the other files the caller
/// itself reads from it (tokenizer, adaptor), so they are not reported. A policy trained
/// normalised whose normaliser statistics are missing is refused unless
/// `allow_unnormalized` (see [`processors::check_normalisation`]).
pub fn load(
    dir: &Path,
    extra_files: &[&str],
    allow_unnormalized: bool,
    device: &Device,
) -> Result<LeRobotPolicy> {
    let mut notes = Vec::new();
    let config_path = dir.join("config.json");
    let text =
        std::fs::read_to_string(&config_path).map_err(|e| ModelError::io(&config_path, e))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| ModelError::Config(format!("config.json: {e}")))?;
    let (lr, unknown_keys) = LeRobotConfig::from_json(&text, &json)?;
    if !unknown_keys.is_empty() {
        notes.push(format!(
            "config.json: ignored unknown keys {}",
            unknown_keys.join(", ")
        ));
    }
    lr.check(&mut notes)?;

    let weights_path = dir.join("model.safetensors");
    if !weights_path.exists() {
        return Err(ModelError::io(
            &weights_path,
            "not found (a LeRobot policy directory needs its weights)",
        ));
    }
    // Memory-mapped, so the unused tensors (the expert's LM head alone is a gigabyte at
    // the real dimensions) are never read.
    // SAFETY: the map is read-only and lives only while the tensors are copied out of it,
    // below, within this call. A checkpoint file changed or truncated by another process
    // meanwhile would be undefined behaviour; model directories are not written while a
    // server loads them (deployments mount them read-only).
    let st = unsafe { candle_core::safetensors::MmapedSafetensors::new(&weights_path) }
        .map_err(|e| ModelError::io(&weights_path, e))?;
    // (canonical name, stored name) and the shapes by canonical name, from one header read.
    let mut stored = Vec::new();
    let mut shapes = Shapes::new();
    for (name, view) in st.tensors() {
        let canonical = name.strip_prefix("model.").unwrap_or(&name).to_string();
        shapes.insert(canonical.clone(), view.shape().to_vec());
        stored.push((canonical, name));
    }
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| lr.policy_type.clone());
    let cfg = config::model_config(&lr, &name, &shapes, &mut notes)?;

    let needed: std::collections::HashSet<String> =
        tensor_specs(&cfg).into_iter().map(|s| s.name).collect();
    let mut weights = Weights::empty();
    let mut unused = Vec::new();
    for (canonical, stored_name) in &stored {
        // The VLM's LM head is the tied embedding when the embedding itself is absent.
        let tied =
            canonical == LM_HEAD && !shapes.contains_key(crate::model::weights::EMBED_TOKENS);
        if needed.contains(canonical) || tied {
            let t = st
                .load(stored_name, device)
                .map_err(|e| ModelError::io(&weights_path, e))?;
            weights.insert(canonical.clone(), t);
        } else if canonical != LM_HEAD && canonical != EXPERT_LM_HEAD {
            unused.push(stored_name.clone());
        }
    }
    if !unused.is_empty() {
        notes.push(format!(
            "model.safetensors: ignored tensors the model does not use: {}",
            unused.join(", ")
        ));
    }

    let procs = processors::read(dir, &mut notes)?;
    processors::check_normalisation(
        &lr.normalization_mapping,
        dir,
        &procs,
        allow_unnormalized,
        &mut notes,
    )?;
    let (state_dim, action_dim) = (lr.state_dim()?, lr.action_dim()?);
    let state = checked(procs.state, "observation.state", state_dim)?;
    let action = checked(procs.action, "action", action_dim)?;
    if let Some(n) = procs
        .tokenizer_max_length
        .filter(|&n| n != lr.tokenizer_max_length)
    {
        notes.push(format!(
            "the preprocessor pads prompts to {n} tokens, config.json says tokenizer_max_length {}: using {}",
            lr.tokenizer_max_length, lr.tokenizer_max_length
        ));
    }

    report_unknown_files(dir, extra_files, &procs.files, &mut notes)?;
    // A rename onto a camera makes the robot's key another name of that camera; the
    // state is one vector whatever its key was called.
    let mut camera_aliases = Vec::new();
    for (from, to) in procs.renames {
        if cfg.cameras.contains(&to) {
            camera_aliases.push((from, to));
        } else if to != "observation.state" {
            notes.push(format!(
                "policy_preprocessor.json: rename of `{from}` to `{to}` ignored (not a camera of the policy)"
            ));
        }
    }
    let io = RobotIo {
        state_dim,
        action_dim,
        state,
        action,
        action_steps: lr.n_action_steps,
        preprocessing: Preprocessing::LeRobot,
        camera_aliases,
    };
    Ok(LeRobotPolicy {
        cfg,
        weights,
        io,
        tokenizer_name: procs.tokenizer_name,
        notes,
    })
}

fn checked(n: Option<Normalizer>, key: &str, dim: usize) -> Result<Normalizer> {
    let n = n.unwrap_or_else(Normalizer::identity);
    if n.mode != crate::model::input::robot_io::NormMode::Identity && n.a.len() != dim {
        return Err(ModelError::Config(format!(
            "the normaliser statistics of `{key}` have {} values, the feature has {dim}",
            n.a.len()
        )));
    }
    Ok(n)
}

fn report_unknown_files(
    dir: &Path,
    extra: &[&str],
    pipeline_files: &[std::path::PathBuf],
    notes: &mut Vec<String>,
) -> Result<()> {
    let entries = std::fs::read_dir(dir).map_err(|e| ModelError::io(dir, e))?;
    let mut names: Vec<String> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    for name in names {
        let path = dir.join(&name);
        if ["config.json", "model.safetensors"].contains(&name.as_str())
            || extra.contains(&name.as_str())
            || pipeline_files.contains(&path)
        {
            continue;
        }
        match KNOWN_UNUSED_FILES.iter().find(|(n, _)| *n == name) {
            Some((_, what)) => notes.push(format!("{name}: not needed for inference ({what})")),
            None => notes.push(format!(
                "{name}: not part of a LeRobot pi0/pi05 policy, ignored"
            )),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{LoadOptions, Policy};
    use std::path::PathBuf;

    fn fixture(variant: &str) -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/lerobot")
            .join(variant)
    }

    /// A copy of a fixture directory with one JSON file edited.
    fn edited(
        variant: &str,
        file: &str,
        edit: impl FnOnce(&mut serde_json::Value),
    ) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for entry in std::fs::read_dir(fixture(variant)).unwrap() {
            let path = entry.unwrap().path();
            std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
        }
        let path = dir.path().join(file);
        let mut json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        edit(&mut json);
        std::fs::write(&path, json.to_string()).unwrap();
        dir
    }

    fn load_err(dir: &Path) -> String {
        load(dir, &[], false, &Device::Cpu)
            .err()
            .expect("loading fails")
            .to_string()
    }

    #[test]
    fn fixtures_are_recognised_and_read() {
        assert!(is_lerobot_dir(&fixture("pi05")));
        let p = load(&fixture("pi05"), &[], false, &Device::Cpu).unwrap();
        assert_eq!(p.cfg.variant, crate::model::Variant::Pi05);
        // pi0.5 normalises with quantiles by default.
        assert_eq!(
            p.io.state.mode,
            crate::model::input::robot_io::NormMode::Quantiles
        );
        assert_eq!(
            p.tokenizer_name.as_deref(),
            Some("google/paligemma-3b-pt-224")
        );
        // The shrunken test model is not gemma_2b: said, not refused.
        assert!(
            p.notes
                .iter()
                .any(|n| n.contains("paligemma_variant is gemma_2b")),
            "{:?}",
            p.notes
        );
    }

    #[test]
    fn the_hub_tokenizer_must_be_given() {
        let err = Policy::load(
            fixture("pi0").to_str().unwrap(),
            &LoadOptions::default(),
            &Device::Cpu,
        )
        .err()
        .unwrap()
        .to_string();
        assert!(
            err.contains("google/paligemma-3b-pt-224") && err.contains("--tokenizer"),
            "{err}"
        );
    }

    #[test]
    fn unknown_keys_and_files_are_reported() {
        let dir = edited("pi0", "config.json", |j| j["use_lora_magic"] = true.into());
        std::fs::write(dir.path().join("notes.txt"), "x").unwrap();
        std::fs::write(dir.path().join("train_config.json"), "{}").unwrap();
        let p = load(dir.path(), &[], false, &Device::Cpu).unwrap();
        let all = p.notes.join("\n");
        assert!(all.contains("use_lora_magic"), "{all}");
        assert!(all.contains("notes.txt: not part of"), "{all}");
        assert!(all.contains("train_config.json: not needed"), "{all}");
        assert!(
            !all.contains("policy_preprocessor"),
            "the pipelines are understood: {all}"
        );
    }

    #[test]
    fn steps_that_would_change_the_actions_are_refused() {
        let dir = edited("pi0", "policy_preprocessor.json", |j| {
            j["steps"]
                .as_array_mut()
                .unwrap()
                .push(serde_json::json!({"registry_name": "my_filter", "config": {}}));
        });
        let err = load_err(dir.path());
        assert!(
            err.contains("policy_preprocessor.json")
                && err.contains("my_filter")
                && err.contains("unknown processor step"),
            "{err}"
        );

        let dir = edited("pi0", "config.json", |j| {
            j["use_relative_actions"] = true.into()
        });
        assert!(load_err(dir.path()).contains("relative actions"));
    }

    #[test]
    fn renamed_robot_keys_become_camera_names() {
        let dir = edited("pi0", "policy_preprocessor.json", |j| {
            for s in j["steps"].as_array_mut().unwrap() {
                if s["registry_name"] == "rename_observations_processor" {
                    s["config"]["rename_map"] = serde_json::json!({
                        "observation.images.cam_high": "observation.images.top",
                        "observation.joints": "observation.state",
                        "observation.images.extra": "observation.images.nowhere",
                    });
                }
            }
        });
        let p = load(dir.path(), &[], false, &Device::Cpu).unwrap();
        assert_eq!(
            p.io.camera_aliases,
            [(
                "observation.images.cam_high".to_string(),
                "observation.images.top".to_string()
            )]
        );
        assert!(
            p.notes
                .iter()
                .any(|n| n.contains("observation.images.nowhere")),
            "{:?}",
            p.notes
        );
        // The alias reaches the camera through the policy, by its full or short name.
        let tokenizer = fixture("").join("tokenizer.json");
        let opts = LoadOptions {
            tokenizer: Some(tokenizer),
            ..Default::default()
        };
        let policy = Policy::load(dir.path().to_str().unwrap(), &opts, &Device::Cpu).unwrap();
        let img = vec![0u8; 32 * 32 * 3];
        for name in ["observation.images.cam_high", "cam_high"] {
            let obs = crate::model::Observation {
                images: vec![(
                    name,
                    crate::model::ImageView::new(32, 32, &img, "i").unwrap(),
                )],
                state: &[0.0; 6],
                prompt: "go",
            };
            assert_eq!(
                policy.prepare(&obs).unwrap().cameras,
                ["observation.images.top"]
            );
        }
    }

    #[test]
    fn features_and_statistics_must_agree() {
        // observation.state grows to 7 values; the saved statistics have 6.
        let dir = edited("pi0", "config.json", |j| {
            j["input_features"]["observation.state"]["shape"] = serde_json::json!([7])
        });
        let err = load_err(dir.path());
        assert!(
            err.contains("observation.state") && err.contains("6 values") && err.contains("has 7"),
            "{err}"
        );

        let dir = edited("pi0", "config.json", |j| {
            j["image_resolution"] = serde_json::json!([64, 64])
        });
        assert!(load_err(dir.path()).contains("image_resolution"));

        let dir = edited("pi0", "config.json", |j| {
            j["paligemma_variant"] = "gemma_7b".into()
        });
        assert!(load_err(dir.path()).contains("gemma_7b"));
    }

    /// A copy of the pi0 fixture without the files `drop` picks.
    fn without(drop: impl Fn(&str) -> bool) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for entry in std::fs::read_dir(fixture("pi0")).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_str().unwrap().to_string();
            if !drop(&name) {
                std::fs::copy(&path, dir.path().join(name)).unwrap();
            }
        }
        dir
    }

    #[test]
    fn missing_normaliser_statistics_are_refused_unless_allowed() {
        // No processor files at all: both pipelines are named, and the flag.
        let dir = without(|n| n.starts_with("policy_"));
        let err = load_err(dir.path());
        for says in [
            "policy_preprocessor.json",
            "policy_postprocessor.json",
            "--allow-unnormalized",
            "VLA_ALLOW_UNNORMALIZED",
        ] {
            assert!(err.contains(says), "{says} missing: {err}");
        }
        let p = load(dir.path(), &[], true, &Device::Cpu).unwrap();
        assert_eq!(
            p.io.action.mode,
            crate::model::input::robot_io::NormMode::Identity
        );
        assert!(
            p.notes.iter().any(|n| n.contains("un-normalised")),
            "{:?}",
            p.notes
        );

        // The pipelines without the statistics files they name: those files are named.
        let dir = without(|n| n.starts_with("policy_") && n.ends_with(".safetensors"));
        let err = load_err(dir.path());
        for says in [
            "policy_preprocessor_step_6_normalizer_processor.safetensors, not found",
            "observation.state.mean",
            "policy_postprocessor_step_0_unnormalizer_processor.safetensors, not found",
            "action.mean",
        ] {
            assert!(err.contains(says), "{says} missing: {err}");
        }
        assert!(load(dir.path(), &[], true, &Device::Cpu).is_ok());

        // Only the postprocessor gone: only the actions are named.
        let dir = without(|n| n.starts_with("policy_postprocessor"));
        let err = load_err(dir.path());
        assert!(
            err.contains("policy_postprocessor.json") && !err.contains("policy_preprocessor"),
            "{err}"
        );

        // A policy trained without normalisation needs no statistics.
        let dir = without(|n| n.starts_with("policy_"));
        let config = dir.path().join("config.json");
        let mut json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&config).unwrap()).unwrap();
        json["normalization_mapping"] =
            serde_json::json!({"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ACTION": "IDENTITY"});
        std::fs::write(&config, json.to_string()).unwrap();
        assert!(load(dir.path(), &[], false, &Device::Cpu).is_ok());
    }

    #[test]
    fn camera_order_follows_the_file() {
        let dir = edited("pi0", "config.json", |_| {});
        // Swap the two cameras' places in the file's text.
        let path = dir.path().join("config.json");
        let text = std::fs::read_to_string(fixture("pi0").join("config.json")).unwrap();
        let swapped = text
            .replace("observation.images.top", "observation.images.TMP")
            .replace("observation.images.wrist", "observation.images.top")
            .replace("observation.images.TMP", "observation.images.wrist");
        std::fs::write(&path, swapped).unwrap();
        let p = load(dir.path(), &[], false, &Device::Cpu).unwrap();
        assert_eq!(
            p.cfg.cameras,
            ["observation.images.wrist", "observation.images.top"]
        );
        let p = load(&fixture("pi0"), &[], false, &Device::Cpu).unwrap();
        assert_eq!(
            p.cfg.cameras,
            ["observation.images.top", "observation.images.wrist"]
        );
    }
}
