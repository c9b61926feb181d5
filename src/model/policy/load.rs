//! Loading a `Policy`: presets, LeRobot policy directories and vla-serve's own format,
//! the tokenizer and the two-step adaptor beside them.

use candle_core::{DType, Device};
use std::path::{Path, PathBuf};

use crate::model::config::ModelConfig;
use crate::model::error::{ModelError, Result};
use crate::model::input::preprocess::Preprocessor;
use crate::model::input::tokenizer::PromptTokenizer;
use crate::model::kernels::path::Compute;
use crate::model::layers::expert::ActionExpert;
use crate::model::layers::gemma::GemmaStack;
use crate::model::layers::tensors::{tensor_specs, PolicyTensors, StackLayout};
use crate::model::layers::vit::Vit;
use crate::model::load::checkpoint::Checkpoint;
use crate::model::load::memory::seeded_weights;
use crate::model::load::precision::{default_dtype, supported};
use crate::model::policy::Policy;
use crate::model::sampling::adaptor::Adaptor;
use crate::model::sampling::schedule::MidTime;
use crate::model::weights::Weights;

/// Where a model comes from: a preset name or a directory.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// Overrides `adaptor.safetensors` in the model directory.
    pub adaptor: Option<PathBuf>,
    /// Overrides `tokenizer.json` in the model directory.
    pub tokenizer: Option<PathBuf>,
    /// Loads no adaptor at all (calibration replaces it, so a stale one must not block it).
    pub no_adaptor: bool,
    /// The two-step mid time without an adaptor (None: the paper's 0.3). With an adaptor
    /// it must be the adaptor's, which is used in any case.
    pub two_step_mid: Option<MidTime>,
    /// The compute dtype; None: the device's default (`precision::default_dtype`).
    pub dtype: Option<DType>,
    /// Serves a LeRobot policy whose normaliser statistics are missing, un-normalised,
    /// instead of refusing it.
    pub allow_unnormalized: bool,
    /// Which code runs the stages (default: the fast kernels at the CPU's best
    /// instruction set; candle's ops wherever the tensors are not f32 on the CPU).
    pub compute: Compute,
}

/// A model directory's fitted adaptor: `adaptor.safetensors`, or the file's old name
/// `adapter.safetensors` in directories written before.
fn adaptor_in(dir: &Path) -> PathBuf {
    let file = dir.join("adaptor.safetensors");
    let old = dir.join("adapter.safetensors");
    if !file.exists() && old.exists() {
        old
    } else {
        file
    }
}

impl Policy {
    /// Loads `model`: a preset name (seeded weights), a LeRobot pi0 / pi05 policy
    /// directory (see [`crate::model::load::lerobot`]), or a directory with vla-serve's `config.json`
    /// and optionally `model.safetensors`; either directory may hold `tokenizer.json` and
    /// `adaptor.safetensors`.
    pub fn load(model: &str, opts: &LoadOptions, device: &Device) -> Result<Policy> {
        let mut io = None;
        let mut notes = Vec::new();
        let mut info = Vec::new();
        let mut tokenizer_name = None;
        let (cfg, weights, source, dir) = if let Some(cfg) = ModelConfig::preset(model) {
            let w = seeded_weights(&cfg, device)?;
            let source = format!("seeded (init_seed {})", cfg.init_seed);
            (cfg, w, source, None)
        } else {
            let resolved = crate::model::load::demo::resolve(model)?;
            let model = resolved.to_str().unwrap_or(model);
            check_model_dir(model)?;
            let dir = Path::new(model);
            if crate::model::load::lerobot::is_lerobot_dir(dir) {
                let lr = crate::model::load::lerobot::load(
                    dir,
                    &[
                        "tokenizer.json",
                        "adaptor.safetensors",
                        "adapter.safetensors",
                    ],
                    opts.allow_unnormalized,
                    device,
                )?;
                io = Some(lr.io);
                notes = lr.notes;
                info = lr.info;
                tokenizer_name = lr.tokenizer_name;
                let source = format!("{} (LeRobot)", dir.join("model.safetensors").display());
                (lr.cfg, lr.weights, source, Some(dir.to_path_buf()))
            } else {
                let (cfg, w, source) = Self::load_native(dir, device, &mut notes)?;
                (cfg, w, source, Some(dir.to_path_buf()))
            }
        };
        let tokenizer_path = opts
            .tokenizer
            .clone()
            .or_else(|| dir.as_ref().map(|d| d.join("tokenizer.json")));
        let tokenizer = match tokenizer_path {
            Some(p) if p.exists() => PromptTokenizer::from_file(&p)?,
            Some(p) if opts.tokenizer.is_some() => {
                return Err(ModelError::io(&p, "tokenizer file not found"))
            }
            _ => match tokenizer_name {
                // LeRobot's preprocessor would download it from the hub; this server
                // never downloads, so the user must hand the file over.
                Some(name) => {
                    return Err(ModelError::Config(format!(
                        "this policy's preprocessor tokenizes with `{name}`: pass that tokenizer's tokenizer.json with --tokenizer (or put it in the model directory)"
                    )))
                }
                None => PromptTokenizer::Bytes,
            },
        };
        let mut weights = weights;
        let dtype = opts.dtype.unwrap_or_else(|| default_dtype(device));
        let mut policy = Policy::from_weights_in(cfg, &mut weights, tokenizer, device, dtype)?;
        policy.compute = opts.compute;
        // What is left the model does not use.
        drop(weights);
        policy.weights_source = source;
        policy.pre = Preprocessor::new(&policy.cfg, io.as_ref());
        policy.io = io;
        for note in &notes {
            tracing::warn!("{model}: {note}");
        }
        for line in &info {
            tracing::info!("{model}: {line}");
        }
        policy.notes = notes;
        let adaptor_path = match opts.no_adaptor {
            true => None,
            false => opts
                .adaptor
                .clone()
                .or_else(|| dir.as_ref().map(|d| adaptor_in(d))),
        };
        policy.two_step_mid = opts.two_step_mid.unwrap_or_default();
        match adaptor_path {
            Some(p) if p.exists() => {
                let a =
                    Adaptor::load(&p, policy.cfg.action_horizon, policy.cfg.action_dim, device)?;
                if let Some(asked) = opts.two_step_mid.filter(|m| *m != a.mid_time()) {
                    return Err(ModelError::Config(format!(
                        "{} was fitted at two-step mid time {}, and {} was asked for: drop the \
                         mid time, or calibrate an adaptor at {} (or serve without the adaptor)",
                        p.display(),
                        a.mid_time().time(),
                        asked.time(),
                        asked.time()
                    )));
                }
                policy.set_adaptor(Some(a));
            }
            Some(p) if opts.adaptor.is_some() => {
                return Err(ModelError::io(&p, "adaptor file not found"))
            }
            _ => {}
        }
        Ok(policy)
    }

    /// A directory in vla-serve's own format: `config.json`, `model.safetensors` or
    /// seeded weights. The config's dimensions are checked before anything is allocated,
    /// and the checkpoint's shapes against them before any tensor is read.
    fn load_native(
        dir: &Path,
        device: &Device,
        notes: &mut Vec<String>,
    ) -> Result<(ModelConfig, Weights, String)> {
        let cfg = ModelConfig::from_json_file(&dir.join("config.json"))?;
        let weights_path = dir.join("model.safetensors");
        if weights_path.exists() {
            let (w, unused) = Checkpoint::open(&weights_path)?.load(&tensor_specs(&cfg), device)?;
            if !unused.is_empty() {
                notes.push(format!(
                    "model.safetensors: ignored tensors the model does not use: {}",
                    unused.join(", ")
                ));
            }
            return Ok((cfg, w, weights_path.display().to_string()));
        }
        tracing::warn!(
            "{} has no model.safetensors: using seeded weights",
            dir.display()
        );
        let w = seeded_weights(&cfg, device)?;
        let source = format!("seeded (init_seed {})", cfg.init_seed);
        Ok((cfg, w, source))
    }

    /// Builds the model in the device's default dtype, checking the weights first, then
    /// taking every tensor it uses from them.
    pub fn from_weights(
        cfg: ModelConfig,
        w: &mut Weights,
        tokenizer: PromptTokenizer,
        device: &Device,
    ) -> Result<Policy> {
        Self::from_weights_in(cfg, w, tokenizer, device, default_dtype(device))
    }

    /// [`Policy::from_weights`] with the weights stored and multiplied in `dtype` (on the
    /// default `Compute`).
    pub fn from_weights_in(
        cfg: ModelConfig,
        w: &mut Weights,
        tokenizer: PromptTokenizer,
        device: &Device,
        dtype: DType,
    ) -> Result<Policy> {
        if !supported(dtype) {
            return Err(ModelError::Config(format!(
                "compute dtype {dtype:?}: expected f32, bf16 or f16"
            )));
        }
        cfg.validate()?;
        crate::model::load::memory::check_act_within(
            &cfg,
            crate::model::load::memory::memory_limit(),
        )?;
        w.check(&tensor_specs(&cfg))?;
        if tokenizer.vocab_size() > cfg.vlm.vocab_size {
            return Err(ModelError::Config(format!(
                "the tokenizer ({}) has {} ids but vlm.vocab_size is {}",
                tokenizer.name(),
                tokenizer.vocab_size(),
                cfg.vlm.vocab_size
            )));
        }
        let t = PolicyTensors::declare(w, &cfg, dtype)?;
        Ok(Policy {
            vit: Vit::build(
                t.vit,
                &cfg.vision,
                cfg.smolvla
                    .map(|m| (m.scale_factor, (cfg.vlm.width as f64).sqrt())),
                dtype,
            )?,
            embed_tokens: t.embed_tokens,
            vlm: GemmaStack::build(t.vlm, &cfg.vlm, &StackLayout::of(&cfg, false), dtype)?,
            expert: ActionExpert::build(t.expert, &cfg, dtype)?,
            tokenizer,
            adaptor: None,
            two_step_mid: MidTime::default(),
            weights_source: "in memory".into(),
            io: None,
            pre: Preprocessor::new(&cfg, None),
            notes: Vec::new(),
            device: device.clone(),
            dtype,
            compute: Compute::default(),
            cfg,
        })
    }
}

/// A model that names no preset must be a directory with a `config.json`: says which of
/// these is wrong, before any loading, since a deployment whose model volume is
/// missing or still empty is the common case and "No such file" would not say which.
fn check_model_dir(name: &str) -> Result<()> {
    use crate::model::presets::PRESETS;
    if ModelConfig::preset(name).is_some() {
        return Ok(());
    }
    let dir = Path::new(name);
    let wants = "a model directory holds vla-serve's config.json and model.safetensors, \
                 or is a LeRobot pi0 / pi0.5 / SmolVLA policy directory (config.json, model.safetensors)";
    if !dir.exists() && matches!(name, "pi0" | "pi05") {
        return Err(ModelError::Config(format!(
            "`{name}` is no preset: the seeded model at {name}'s dimensions is `{name}-random` \
             (random weights); a real {name} checkpoint is a LeRobot policy directory"
        )));
    }
    if !dir.exists() {
        let demos = crate::model::load::demo::DEMOS;
        let hint = match crate::model::load::suggest::closest(
            name,
            demos.iter().copied().chain(PRESETS),
        ) {
            Some(near) => format!("did you mean `{near}`? "),
            None => String::new(),
        };
        return Err(ModelError::Config(format!(
            "`{name}` is neither a preset ({}, {}) nor a model directory: nothing is at that \
             path ({hint}is the model volume mounted there?)",
            demos.join(", "),
            PRESETS.join(", ")
        )));
    }
    if !dir.is_dir() {
        return Err(ModelError::Config(format!(
            "`{name}` is a file, not a model directory: {wants}"
        )));
    }
    if !dir.join("config.json").is_file() {
        let empty = std::fs::read_dir(dir).is_ok_and(|mut d| d.next().is_none());
        return Err(ModelError::Config(format!(
            "model directory `{name}` {}: {wants}",
            if empty {
                "is empty"
            } else {
                "has no config.json"
            }
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{adaptor_in, check_model_dir};
    use crate::model::load::suggest::closest;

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
        check_model_dir("pi0-random").unwrap();
        let old = message("pi0");
        assert!(
            old.contains("`pi0-random`") && old.contains("LeRobot"),
            "{old}"
        );
    }

    #[test]
    fn a_directory_written_with_the_old_adaptor_file_name_still_has_its_adaptor() {
        let tmp = tempfile::tempdir().unwrap();
        let (new, old) = (
            tmp.path().join("adaptor.safetensors"),
            tmp.path().join("adapter.safetensors"),
        );
        assert_eq!(
            adaptor_in(tmp.path()),
            new,
            "neither: the new name (reported missing)"
        );
        std::fs::write(&old, b"").unwrap();
        assert_eq!(adaptor_in(tmp.path()), old);
        std::fs::write(&new, b"").unwrap();
        assert_eq!(adaptor_in(tmp.path()), new, "both: the new name wins");
    }

    /// A slip of the name suggests the preset; a name unlike any suggests nothing.
    #[test]
    fn a_mistyped_model_name_suggests_the_closest() {
        let dem = message("dem");
        assert!(dem.contains("did you mean `demo`?"), "{dem}");
        assert!(message("pi05random").contains("did you mean `pi05-random`?"));
        assert!(message("smal").contains("did you mean `small`?"));
        let far = message("/models/not-here");
        assert!(!far.contains("did you mean"), "{far}");
        assert_eq!(closest("x", ["tiny", "demo"]), None);
    }

    /// A vla-serve model directory whose config asks for too much, or whose checkpoint
    /// does not fit its config, is refused naming the field or the tensor, before the
    /// weights are made or read.
    #[test]
    fn a_native_directory_is_checked_before_anything_is_allocated() {
        use crate::model::{LoadOptions, ModelConfig, Policy};
        use candle_core::Device;
        let load = |dir: &std::path::Path| {
            Policy::load(dir.to_str().unwrap(), &LoadOptions::default(), &Device::Cpu)
                .err()
                .expect("refused")
                .to_string()
        };
        let tmp = tempfile::tempdir().unwrap();
        let mut cfg = ModelConfig::preset("tiny").unwrap();
        cfg.vlm.width = 1_000_000_000;
        std::fs::write(tmp.path().join("config.json"), cfg.to_json()).unwrap();
        let err = load(tmp.path());
        assert!(
            err.contains("config.json: vlm.width 1000000000 is over the limit of 1048576"),
            "{err}"
        );

        // Within every limit, but more than any machine: refused with the figure.
        let mut cfg = ModelConfig::preset("tiny").unwrap();
        for g in [&mut cfg.vlm, &mut cfg.expert] {
            (g.width, g.mlp_dim, g.depth) = (1 << 16, 1 << 20, 64);
        }
        std::fs::write(tmp.path().join("config.json"), cfg.to_json()).unwrap();
        let err = load(tmp.path());
        assert!(
            err.contains("the seeded weights of `tiny` would take"),
            "{err}"
        );

        // tiny's weights under a config whose MLP is wider.
        let tiny = ModelConfig::preset("tiny").unwrap();
        let w = crate::model::layers::tensors::seeded_weights(&tiny, &Device::Cpu).unwrap();
        w.save(&tmp.path().join("model.safetensors")).unwrap();
        let mut cfg = tiny.clone();
        cfg.vlm.mlp_dim = 256;
        std::fs::write(tmp.path().join("config.json"), cfg.to_json()).unwrap();
        let err = load(tmp.path());
        assert!(
            err.contains("mlp.gate_proj.weight` has shape [128, 64], expected [256, 64]"),
            "{err}"
        );
    }
}
