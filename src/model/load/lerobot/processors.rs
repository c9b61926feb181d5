//! LeRobot's saved processor pipelines (`policy_preprocessor.json`,
//! `policy_postprocessor.json`) and the normaliser statistics they point to.
//!
//! Every step LeRobot 0.6.1 writes for pi0 and pi0.5 is understood: the ones that only
//! batch or move devices need no work here; the rename map gives cameras other names;
//! the normalisers become a [`Normalizer`] each; the tokenizer step names the tokenizer.
//! An unknown step, or a known one configured to do something this server does not, is
//! an error, since skipping it would silently change the actions.

use candle_core::{Device, Tensor};
use serde::Deserialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::model::error::{ModelError, Result};
use crate::model::input::robot_io::{NormMode, Normalizer};

#[derive(Debug, Deserialize)]
struct Pipeline {
    steps: Vec<Step>,
}

#[derive(Debug, Deserialize)]
struct Step {
    registry_name: String,
    #[serde(default)]
    config: serde_json::Value,
    state_file: Option<String>,
}

#[derive(Debug, Deserialize)]
struct NormalizerStep {
    #[serde(default = "default_eps")]
    eps: f32,
    #[serde(default)]
    norm_map: BTreeMap<String, String>,
    #[serde(default)]
    features: BTreeMap<String, crate::model::load::lerobot::config::Feature>,
}

fn default_eps() -> f32 {
    1e-8
}

/// What the two pipelines do around the model.
#[derive(Debug, Clone, Default)]
pub struct Processors {
    /// `observation.state`'s normalisation (identity without stats).
    pub state: Option<Normalizer>,
    /// `action`'s un-normalisation.
    pub action: Option<Normalizer>,
    /// The tokenizer the preprocessor loads (a hub name, e.g. google/paligemma-3b-pt-224).
    pub tokenizer_name: Option<String>,
    pub tokenizer_max_length: Option<usize>,
    /// The preprocessor's `rename_map`: (the robot's key, the policy's key).
    pub renames: Vec<(String, String)>,
    /// The files the pipelines name (so the directory check knows them).
    pub files: Vec<PathBuf>,
    /// Statistics a normaliser step needs that the directory lacks: (feature, what is
    /// missing). See [`check_normalisation`].
    pub gaps: Vec<(String, String)>,
}

/// The features whose normalisation matters to the robot: (feature, kind in
/// `normalization_mapping`, the pipeline that does it, what it does).
const NORMALISED: [(&str, &str, &str, &str); 2] = [
    (
        "observation.state",
        "STATE",
        "policy_preprocessor.json",
        "normalises the state",
    ),
    (
        "action",
        "ACTION",
        "policy_postprocessor.json",
        "un-normalises the actions",
    ),
];

/// Refuses a policy whose state or actions would pass un-normalised although config.json's
/// `normalization_mapping` says the policy was trained normalised (a pipeline file, its
/// normaliser step or its statistics missing), unless `allow` (then it is a note). Served
/// without them, the actions are in the model's normalised units, not the robot's, which
/// can drive an arm to the wrong place.
pub fn check_normalisation(
    mapping: &BTreeMap<String, String>,
    dir: &Path,
    p: &Processors,
    allow: bool,
    notes: &mut Vec<String>,
) -> Result<()> {
    let mut missing = Vec::new();
    for (key, kind, file, what) in NORMALISED {
        let normaliser = if key == "action" { &p.action } else { &p.state };
        let trained_normalised = mapping
            .get(kind)
            .and_then(|m| NormMode::parse(m))
            .is_some_and(|m| m != NormMode::Identity);
        if normaliser.is_none() && trained_normalised {
            missing.push(match p.files.contains(&dir.join(file)) {
                true => format!("a normalizer step for `{key}` in {file} (it {what})"),
                false => format!("{file} (it {what})"),
            });
        }
        missing.extend(
            p.gaps
                .iter()
                .filter(|(k, _)| k == key)
                .map(|(_, g)| g.clone()),
        );
    }
    if missing.is_empty() {
        return Ok(());
    }
    let missing = missing.join("; ");
    if allow {
        notes.push(format!(
            "serving un-normalised values (--allow-unnormalized): missing {missing}"
        ));
        return Ok(());
    }
    Err(ModelError::Config(format!(
        "the policy's normalisation is incomplete, missing {missing}. Without it the model \
         gets the state and the robot gets actions in the wrong units, which can drive a robot \
         to the wrong place: restore the file(s) from the checkpoint, or pass \
         --allow-unnormalized (VLA_ALLOW_UNNORMALIZED=true) to serve un-normalised values anyway"
    )))
}

/// Reads both pipelines of `dir`; a missing pipeline file leaves its side empty.
pub fn read(dir: &Path, notes: &mut Vec<String>) -> Result<Processors> {
    let mut p = Processors::default();
    for (file, side) in [
        ("policy_preprocessor.json", Side::Pre),
        ("policy_postprocessor.json", Side::Post),
    ] {
        let path = dir.join(file);
        if !path.exists() {
            notes.push(format!(
                "no {file}: {}",
                match side {
                    Side::Pre => "the state reaches the model as the client sends it",
                    Side::Post => "actions are returned in the model's normalised units",
                }
            ));
            continue;
        }
        p.files.push(path.clone());
        let text = std::fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
        let pipeline: Pipeline =
            serde_json::from_str(&text).map_err(|e| ModelError::Config(format!("{file}: {e}")))?;
        for (i, step) in pipeline.steps.iter().enumerate() {
            read_step(dir, file, i, step, side, &mut p)?;
        }
    }
    Ok(p)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Side {
    Pre,
    Post,
}

fn read_step(
    dir: &Path,
    file: &str,
    i: usize,
    step: &Step,
    side: Side,
    p: &mut Processors,
) -> Result<()> {
    let name = step.registry_name.as_str();
    let at = || format!("{file}: step {i} ({name})");
    let unsupported = |what: &str| {
        Err(ModelError::Config(format!(
            "{}: {what} is not supported",
            at()
        )))
    };
    let cfg = &step.config;
    match (side, name) {
        // Batching, devices and the pi0 newline need nothing here (the prompt path adds
        // the newline); pi0.5's state-in-prompt step is the model's own prompt format.
        (_, "to_batch_processor" | "device_processor")
        | (
            Side::Pre,
            "pi0_new_line_processor"
            | "smolvla_new_line_processor"
            | "pi05_prepare_state_tokenizer_processor_step",
        ) => {}
        (Side::Pre, "rename_observations_processor") => {
            if let Some(map) = cfg.get("rename_map").and_then(|m| m.as_object()) {
                for (from, to) in map {
                    let Some(to) = to.as_str() else {
                        return unsupported(&format!("renaming `{from}` to a non-string"));
                    };
                    p.renames.push((from.clone(), to.to_string()));
                }
            }
        }
        (Side::Pre, "relative_actions_processor") | (Side::Post, "absolute_actions_processor") => {
            if cfg
                .get("enabled")
                .and_then(|e| e.as_bool())
                .unwrap_or(false)
            {
                return unsupported("relative actions");
            }
        }
        (Side::Pre, "tokenizer_processor") => {
            if cfg
                .get("padding_side")
                .and_then(|s| s.as_str())
                .is_some_and(|s| s != "right")
            {
                return unsupported("left padding");
            }
            p.tokenizer_name = cfg
                .get("tokenizer_name")
                .and_then(|s| s.as_str())
                .map(str::to_string);
            p.tokenizer_max_length = cfg
                .get("max_length")
                .and_then(|n| n.as_u64())
                .map(|n| n as usize);
        }
        (Side::Pre, "normalizer_processor") | (Side::Post, "unnormalizer_processor") => {
            let n: NormalizerStep = serde_json::from_value(cfg.clone())
                .map_err(|e| ModelError::Config(format!("{}: {e}", at())))?;
            // A missing statistics file leaves the features it would have normalised
            // without statistics: a gap `check_normalisation` reports.
            let (stats, stats_file) = match &step.state_file {
                Some(f) => {
                    let path = dir.join(f);
                    p.files.push(path.clone());
                    match path.exists() {
                        true => (load_stats(&path)?, f.clone()),
                        false => (HashMap::new(), format!("{f}, not found")),
                    }
                }
                None => (HashMap::new(), format!("{file} names no state_file")),
            };
            let mode_of = |kind: &str| -> Result<NormMode> {
                let s = n
                    .norm_map
                    .get(kind)
                    .map(String::as_str)
                    .unwrap_or("IDENTITY");
                NormMode::parse(s).ok_or_else(|| {
                    ModelError::Config(format!("{}: unknown normalisation mode `{s}`", at()))
                })
            };
            for (key, feature) in &n.features {
                let mode = mode_of(&feature.kind)?;
                let has_stats = has_stats(&stats, key);
                match (feature.kind.as_str(), side) {
                    ("STATE", Side::Pre) if key == "observation.state" => {
                        let (n, gap) = normalizer(mode, key, &stats, &stats_file, n.eps, at)?;
                        p.state = Some(n);
                        p.gaps.extend(gap.map(|g| (key.clone(), g)));
                    }
                    ("ACTION", Side::Post) if key == "action" => {
                        let (n, gap) = normalizer(mode, key, &stats, &stats_file, n.eps, at)?;
                        p.action = Some(n);
                        p.gaps.extend(gap.map(|g| (key.clone(), g)));
                    }
                    // The preprocessor normalises training actions; inference has none.
                    ("ACTION", Side::Pre) => {}
                    _ if mode == NormMode::Identity || !has_stats => {}
                    _ => return unsupported(&format!("normalising `{key}` ({})", feature.kind)),
                }
            }
        }
        _ => {
            return Err(ModelError::Config(format!(
                "{}: unknown processor step",
                at()
            )))
        }
    }
    Ok(())
}

/// A feature's normaliser. LeRobot passes a feature without stats through unchanged, and
/// so does this, but it also says which statistics (of `stats_file`) were missing.
fn normalizer(
    mode: NormMode,
    key: &str,
    stats: &HashMap<String, Vec<f32>>,
    stats_file: &str,
    eps: f32,
    at: impl Fn() -> String,
) -> Result<(Normalizer, Option<String>)> {
    let Some((a, b)) = mode.stat_names() else {
        return Ok((Normalizer::identity(), None));
    };
    let (ka, kb) = (format!("{key}.{a}"), format!("{key}.{b}"));
    match (stats.get(&ka), stats.get(&kb)) {
        (Some(va), Some(vb)) if va.len() == vb.len() => Ok((
            Normalizer {
                mode,
                a: va.clone(),
                b: vb.clone(),
                eps,
            },
            None,
        )),
        (None, None) if !has_stats(stats, key) => Ok((
            Normalizer::identity(),
            Some(format!("the statistics {ka} and {kb} ({stats_file})")),
        )),
        _ => Err(ModelError::Config(format!(
            "{}: `{key}` needs the statistics {ka} and {kb} of one length",
            at()
        ))),
    }
}

/// Whether the stats file has any statistic of feature `key` (`{key}.mean`, ...).
fn has_stats(stats: &HashMap<String, Vec<f32>>, key: &str) -> bool {
    let prefix = format!("{key}.");
    stats.keys().any(|k| k.starts_with(&prefix))
}

fn load_stats(path: &Path) -> Result<HashMap<String, Vec<f32>>> {
    let raw =
        candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| ModelError::io(path, e))?;
    raw.into_iter()
        .map(|(k, t): (String, Tensor)| {
            let v = t
                .to_dtype(candle_core::DType::F32)?
                .flatten_all()?
                .to_vec1()?;
            Ok((k, v))
        })
        .collect()
}
