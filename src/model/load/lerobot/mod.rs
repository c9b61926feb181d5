//! A policy directory as LeRobot 0.6.1's `save_pretrained` writes it for `pi0`, `pi05`
//! and `smolvla`: `config.json`, `model.safetensors`, and the pre/post-processor
//! pipelines with their normaliser statistics (SmolVLA's VLM config beside them when
//! its VLM is not one the loader knows: [`smolvla`]).
//!
//! Whatever else the directory holds, any config key or tensor the model does not read,
//! and any difference from LeRobot's behaviour that does not change the actions is
//! returned as a note, which the loader logs at start-up. What would change the actions
//! (an unknown processor step, relative actions, a mismatched statistic) is an error.

pub mod config;
pub mod dims;
pub mod processors;
pub mod smolvla;

use candle_core::Device;
use std::path::Path;

use crate::model::config::ModelConfig;
use crate::model::error::{ModelError, Result};
use crate::model::input::conventions::Preprocessing;
use crate::model::input::robot_io::{Normalizer, RobotIo};
use crate::model::layers::tensors::tensor_specs;
use crate::model::load::checkpoint::Checkpoint;
use crate::model::weights::{Weights, SMOL_LM_HEAD};
use config::LeRobotConfig;
use dims::Remarks;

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
    /// Ignored files, keys and tensors, and other start-up remarks: logged as warnings.
    pub notes: Vec<String>,
    /// What loading did that needs no attention (see [`dims::Remarks`]): logged as
    /// information.
    pub info: Vec<String>,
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
    let mut remarks = Remarks::default();
    let notes = &mut remarks.notes;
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
    lr.check(notes)?;
    let smolvla = lr.variant()? == crate::model::config::Variant::SmolVla;
    if smolvla {
        smolvla::check(&lr, notes)?;
    }

    let weights_path = dir.join("model.safetensors");
    if !weights_path.exists() {
        return Err(ModelError::io(
            &weights_path,
            "not found (a LeRobot policy directory needs its weights)",
        ));
    }
    // Memory-mapped, so the unused tensors (the expert's LM head alone is a gigabyte at
    // the real dimensions) are never read.
    let checkpoint = Checkpoint::open(&weights_path)?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| lr.policy_type.clone());
    let mut vlm_file = None;
    let cfg = match smolvla {
        true => {
            let heads = smolvla::vlm_heads(dir, &lr, &mut vlm_file)?;
            smolvla::model_config(&lr, &name, checkpoint.shapes(), &heads, &mut remarks)?
        }
        false => dims::model_config(&lr, &name, checkpoint.shapes(), &mut remarks)?,
    };
    let notes = &mut remarks.notes;
    let (weights, mut unused) = checkpoint.load(&tensor_specs(&cfg), device)?;
    unused.retain(|n| {
        let n = n.strip_prefix("model.").unwrap_or(n);
        n != EXPERT_LM_HEAD && n != SMOL_LM_HEAD
    });
    if !unused.is_empty() {
        notes.push(format!(
            "model.safetensors: ignored tensors the model does not use: {}",
            unused.join(", ")
        ));
    }

    let procs = processors::read(dir, notes)?;
    processors::check_normalisation(
        &lr.normalization_mapping,
        dir,
        &procs,
        allow_unnormalized,
        notes,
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

    let mut extra: Vec<&str> = extra_files.to_vec();
    extra.extend(vlm_file.as_deref());
    report_unknown_files(dir, &extra, &procs.files, notes)?;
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
        preprocessing: match smolvla {
            true => Preprocessing::SmolVla,
            false => Preprocessing::LeRobot,
        },
        camera_aliases,
    };
    Ok(LeRobotPolicy {
        cfg,
        weights,
        io,
        tokenizer_name: procs.tokenizer_name,
        notes: remarks.notes,
        info: remarks.info,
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
                "{name}: not part of a LeRobot pi0/pi05/smolvla policy, ignored"
            )),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests;
