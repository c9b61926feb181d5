//! `vla-serve calibrate`: fits the two-step adaptor `g_phi` against the 10-step Euler teacher.
//!
//! For every calibration observation the teacher (10 Euler steps) and the plain two-step sampler run
//! from the same seeded noise (seed `seed * 1_000_003 + index`). The two-step trace gives `v0` and
//! `v_mid`; `v_mid` is evaluated at `x_start - 0.7 v0` whatever the adaptor, so fitting
//! `||x2 - x10||^2` needs no model calls beyond this collection pass. The last `--holdout` samples
//! are held out (and also get a 4-step Euler result) for the error table.
//!
//! # Recorded observations (`--observations FILE`)
//! A safetensors file holding
//! - `images.<camera>`: u8 `[S, H, W, 3]` RGB8 HWC frames, one tensor per camera present; camera
//!   names are the model's (`config().cameras`), at least one must be present, any size is fine
//!   (frames are resized with padding as at serving time);
//! - `state`: f32 `[S, k]` with `k <= state_dim` (zero-padded like a request's state);
//! - optionally the instruction, either as `__metadata__` entry `prompt` (a string) or as a tensor
//!   `prompt`: u8 `[len]` with its UTF-8 bytes (the tensor wins if both are given); without one,
//!   `--prompt` is used.
//!
//! The first `min(S, --samples)` frames are used, in order.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, ensure, Context};
use candle_core::{DType, Device, Tensor};
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::model::adapter::{
    fit, relative_l2, Adaptor, CalibrationSample, FitOptions, TwoStepCoefficients,
};
use crate::model::sampler::{euler, two_step};
use crate::model::{LoadOptions, ModelConfig, OwnedObservation, Policy};
use crate::synthetic::{SyntheticConfig, SyntheticStream};

#[derive(clap::Args, Debug, Clone)]
pub struct CalibrateArgs {
    /// Preset name (tiny, small, pi0, pi05) or model directory.
    #[arg(long, env = "VLA_MODEL", default_value = "small")]
    pub model: String,
    /// tokenizer.json overriding the model directory's.
    #[arg(long, env = "VLA_TOKENIZER")]
    pub tokenizer: Option<PathBuf>,
    /// Adapter file to write [default: <model dir>/adapter.safetensors for a model directory,
    /// else ./adapter.safetensors].
    #[arg(long, env = "VLA_CALIBRATE_OUT")]
    pub out: Option<PathBuf>,
    /// Calibration samples in all (train + held out).
    #[arg(long, env = "VLA_CALIBRATE_SAMPLES", default_value_t = 96)]
    pub samples: usize,
    /// Samples held out for the error table, taken from the end.
    #[arg(long, env = "VLA_CALIBRATE_HOLDOUT", default_value_t = 32)]
    pub holdout: usize,
    /// Recorded observations (safetensors, see the module docs); synthetic frames otherwise.
    #[arg(long, env = "VLA_CALIBRATE_OBSERVATIONS")]
    pub observations: Option<PathBuf>,
    /// Instruction for synthetic frames (and recorded ones without a prompt).
    #[arg(
        long,
        env = "VLA_PROMPT",
        default_value = "pick up the red block and place it in the bowl"
    )]
    pub prompt: String,
    /// Fraction of patches changing between synthetic frames.
    #[arg(long, env = "VLA_CHANGE_FRACTION", default_value_t = 0.3)]
    pub change_fraction: f32,
    /// Seeds the synthetic stream and state, the noise and the adaptor's initialisation.
    #[arg(long, env = "VLA_SEED", default_value_t = 0)]
    pub seed: u64,
    /// Hidden width of g_phi.
    #[arg(long, env = "VLA_CALIBRATE_HIDDEN", default_value_t = FitOptions::default().hidden)]
    pub hidden: usize,
    /// Full-batch AdamW steps.
    #[arg(long, env = "VLA_CALIBRATE_EPOCHS", default_value_t = FitOptions::default().epochs)]
    pub epochs: usize,
    #[arg(long, env = "VLA_CALIBRATE_LEARNING_RATE", default_value_t = FitOptions::default().learning_rate)]
    pub learning_rate: f64,
    /// Also write the table as JSON here.
    #[arg(long, env = "VLA_CALIBRATE_JSON")]
    pub json: Option<PathBuf>,
}

/// Noise seed of sample `index`: distinct per sample and per run seed, reproducible.
pub fn noise_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(index as u64)
}

/// A smooth state trajectory in [-1, 1]: one sine per dimension with seeded phase and frequency,
/// so consecutive samples look like a robot moving rather than noise.
pub fn synthetic_state(state_dim: usize, index: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x57A7_E5EE_D000_0001);
    (0..state_dim)
        .map(|_| {
            let phase: f32 = rng.random_range(0.0..std::f32::consts::TAU);
            let freq: f32 = rng.random_range(0.05..0.25);
            (freq * index as f32 + phase).sin()
        })
        .collect()
}

/// `count` consecutive frames of one synthetic stream over all the model's cameras.
pub fn synthetic_observations(
    cfg: &ModelConfig,
    state_dim: usize,
    count: usize,
    prompt: &str,
    change_fraction: f32,
    seed: u64,
) -> Vec<OwnedObservation> {
    let v = &cfg.vision;
    let mut stream = SyntheticStream::new(SyntheticConfig::new(
        v.image_size,
        v.patch_size,
        cfg.cameras.len(),
        change_fraction,
        seed,
    ));
    (0..count)
        .map(|i| OwnedObservation {
            images: cfg
                .cameras
                .iter()
                .cloned()
                .zip(stream.next_frame())
                .map(|(c, d)| (c, v.image_size, v.image_size, d))
                .collect(),
            state: synthetic_state(state_dim, i, seed),
            prompt: prompt.to_string(),
        })
        .collect()
}

/// The `__metadata__` map of a safetensors file, read from its JSON header (candle's loader drops it).
fn safetensors_metadata(path: &Path) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
    let mut f = std::fs::File::open(path).with_context(|| format!("{}", path.display()))?;
    let mut n = [0u8; 8];
    f.read_exact(&mut n)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let mut header = vec![
        0u8;
        usize::try_from(u64::from_le_bytes(n))
            .unwrap_or(usize::MAX)
            .min(100 << 20)
    ];
    f.read_exact(&mut header)
        .with_context(|| format!("{}: truncated safetensors header", path.display()))?;
    let mut json: serde_json::Value = serde_json::from_slice(&header)
        .with_context(|| format!("{}: bad safetensors header", path.display()))?;
    Ok(
        match json.get_mut("__metadata__").map(serde_json::Value::take) {
            Some(serde_json::Value::Object(m)) => m,
            _ => Default::default(),
        },
    )
}

/// Reads up to `max` recorded observations (format in the module docs). Errors name the tensor.
pub fn load_recorded(
    path: &Path,
    cfg: &ModelConfig,
    max: usize,
    fallback_prompt: &str,
) -> anyhow::Result<Vec<OwnedObservation>> {
    let p = path.display();
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
        .with_context(|| format!("{p}: cannot read observations"))?;
    let sd = cfg.state_dim;
    let state = tensors
        .get("state")
        .with_context(|| format!("{p}: missing tensor `state` (f32 [S, <= {sd}])"))?;
    let (s, k) = match state.dims() {
        [s, k] if *k <= sd && state.dtype() == DType::F32 => (*s, *k),
        d => bail!(
            "{p}: tensor `state` is {:?} {d:?}, expected f32 [S, <= {sd}]",
            state.dtype()
        ),
    };
    let state: Vec<f32> = state.flatten_all()?.to_vec1()?;

    let mut cameras = Vec::new();
    for (name, t) in &tensors {
        let Some(cam) = name.strip_prefix("images.") else {
            continue;
        };
        ensure!(
            cfg.cameras.iter().any(|c| c == cam),
            "{p}: tensor `{name}`: unknown camera (the model's cameras are {})",
            cfg.cameras.join(", ")
        );
        match t.dims() {
            [n, h, w, 3] if *n == s && t.dtype() == DType::U8 => {
                cameras.push((cam.to_string(), *h, *w, t.flatten_all()?.to_vec1::<u8>()?))
            }
            d => bail!(
                "{p}: tensor `{name}` is {:?} {d:?}, expected u8 [{s}, H, W, 3] (S from `state`)",
                t.dtype()
            ),
        }
    }
    ensure!(
        !cameras.is_empty(),
        "{p}: no `images.<camera>` tensor (cameras: {})",
        cfg.cameras.join(", ")
    );
    // Model camera order, so the file's tensor order cannot change what the ViT sees.
    cameras.sort_by_key(|(c, ..)| cfg.cameras.iter().position(|m| m == c));

    let prompt = match tensors.get("prompt") {
        Some(t) if t.dtype() == DType::U8 && t.rank() == 1 => String::from_utf8(t.to_vec1()?)
            .with_context(|| format!("{p}: tensor `prompt` is not UTF-8"))?,
        Some(t) => bail!(
            "{p}: tensor `prompt` is {:?} {:?}, expected u8 [len] (UTF-8)",
            t.dtype(),
            t.dims()
        ),
        None => match safetensors_metadata(path)?.get("prompt") {
            Some(serde_json::Value::String(s)) => s.clone(),
            Some(_) => bail!("{p}: metadata `prompt` is not a string"),
            None => fallback_prompt.to_string(),
        },
    };
    Ok((0..s.min(max))
        .map(|i| OwnedObservation {
            images: cameras
                .iter()
                .map(|(c, h, w, d)| {
                    (
                        c.clone(),
                        *h,
                        *w,
                        d[i * h * w * 3..(i + 1) * h * w * 3].to_vec(),
                    )
                })
                .collect(),
            state: state[i * k..(i + 1) * k].to_vec(),
            prompt: prompt.clone(),
        })
        .collect())
}

/// One calibration sample plus, for held-out samples, the 4-step Euler result from the same noise.
pub struct Collected {
    pub sample: CalibrationSample,
    pub euler4: Option<Tensor>,
}

/// Runs teacher and student on every observation; samples from `held_out_from` on also get 4-step
/// Euler. `on_sample` is called after each sample (progress).
pub fn collect_samples(
    policy: &Policy,
    observations: &[OwnedObservation],
    held_out_from: usize,
    seed: u64,
    mut on_sample: impl FnMut(),
) -> anyhow::Result<Vec<Collected>> {
    let to_f32 = |t: Tensor| t.to_dtype(DType::F32);
    observations
        .iter()
        .enumerate()
        .map(|(i, obs)| {
            let one = || -> crate::model::Result<Collected> {
                let prepared = policy.prepare(&obs.view()?)?;
                let (tokens, _) =
                    policy
                        .vit()
                        .forward_full(&prepared.patches, prepared.cameras.len(), None)?;
                let ctx = policy.action_context(&tokens, &prepared)?;
                let noise = policy.noise(Some(noise_seed(seed, i)))?;
                let v = |x: &Tensor, t: f32| policy.velocity(&ctx, x, t);
                let target = euler(&noise, 10, v)?;
                let trace = two_step(&noise, None, v)?;
                let euler4 = if i >= held_out_from {
                    Some(to_f32(euler(&noise, 4, v)?)?)
                } else {
                    None
                };
                let sample = CalibrationSample {
                    x_start: to_f32(noise)?,
                    v0: to_f32(trace.v0)?,
                    v_mid: to_f32(trace.v_mid)?,
                    target: to_f32(target)?,
                };
                Ok(Collected { sample, euler4 })
            };
            let c = one().with_context(|| format!("calibration sample {i}"))?;
            on_sample();
            Ok(c)
        })
        .collect()
}

#[derive(Debug, Clone, Serialize)]
pub struct HeldOutRow {
    pub sampler: String,
    pub velocity_evaluations: usize,
    pub mean: f32,
    pub median: f32,
    /// Mean over the training samples (two-step rows only: Euler-4 runs on held-out samples).
    pub train_mean: Option<f32>,
}

#[derive(Debug, Clone, Serialize)]
pub struct HeldOutTable {
    pub train_samples: usize,
    pub held_out_samples: usize,
    pub rows: Vec<HeldOutRow>,
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

fn mean(v: &[f32]) -> f32 {
    crate::stats::mean(&f64s(v)) as f32
}

fn median(v: &[f32]) -> f32 {
    crate::stats::median(&f64s(v)).unwrap_or(f64::NAN) as f32
}

/// Relative L2 error to the teacher of the two-step combination with `coeffs(v0)` per sample.
pub fn two_step_errors(
    samples: &[Collected],
    coeffs: impl Fn(&Tensor) -> crate::model::Result<TwoStepCoefficients>,
) -> anyhow::Result<Vec<f32>> {
    samples
        .iter()
        .map(|c| {
            let s = &c.sample;
            Ok(relative_l2(
                &coeffs(&s.v0)?.combine(&s.x_start, &s.v0, &s.v_mid)?,
                &s.target,
            )?)
        })
        .collect()
}

/// The error table: plain two-step, fitted two-step, 4-step Euler, all against the 10-step result.
pub fn evaluate(
    adaptor: &Adaptor,
    train: &[Collected],
    held_out: &[Collected],
) -> anyhow::Result<HeldOutTable> {
    ensure!(!held_out.is_empty(), "no held-out samples to evaluate");
    let (h, d) = (adaptor.horizon(), adaptor.action_dim());
    let device = held_out[0].sample.x_start.device().clone();
    let plain = |_: &Tensor| TwoStepCoefficients::plain(h, d, &device);
    let fitted = |v0: &Tensor| adaptor.coefficients(v0);
    let euler4 = held_out
        .iter()
        .enumerate()
        .map(|(i, c)| {
            Ok(relative_l2(
                c.euler4
                    .as_ref()
                    .with_context(|| format!("held-out sample {i} has no 4-step result"))?,
                &c.sample.target,
            )?)
        })
        .collect::<anyhow::Result<Vec<f32>>>()?;
    let row = |name: &str, evals, errs: Vec<f32>, train: Option<Vec<f32>>| HeldOutRow {
        sampler: name.into(),
        velocity_evaluations: evals,
        mean: mean(&errs),
        median: median(&errs),
        train_mean: train.filter(|t| !t.is_empty()).map(|t| mean(&t)),
    };
    Ok(HeldOutTable {
        train_samples: train.len(),
        held_out_samples: held_out.len(),
        rows: vec![
            row(
                "two-step (plain)",
                2,
                two_step_errors(held_out, plain)?,
                Some(two_step_errors(train, plain)?),
            ),
            row(
                "two-step (fitted)",
                2,
                two_step_errors(held_out, fitted)?,
                Some(two_step_errors(train, fitted)?),
            ),
            row("euler-4", 4, euler4, None),
        ],
    })
}

impl HeldOutTable {
    pub fn to_markdown(&self) -> String {
        let mut s = String::from("| sampler | velocity evals | held-out mean rel. L2 | held-out median rel. L2 | train mean rel. L2 |\n|---|---:|---:|---:|---:|\n");
        for r in &self.rows {
            let train = r.train_mean.map_or("-".into(), |t| format!("{t:.4}"));
            s += &format!(
                "| {} | {} | {:.4} | {:.4} | {train} |\n",
                r.sampler, r.velocity_evaluations, r.mean, r.median
            );
        }
        s += &format!("\nrelative L2 error to 10-step Euler from the same noise; {} train / {} held-out samples\n", self.train_samples, self.held_out_samples);
        s
    }
}

fn bar(len: usize, msg: &'static str) -> ProgressBar {
    let style = ProgressStyle::with_template(
        "{msg:>10} [{bar:40}] {pos}/{len} {elapsed_precise} (eta {eta}) {prefix}",
    )
    .expect("valid template")
    .progress_chars("=> ");
    ProgressBar::new(len as u64)
        .with_style(style)
        .with_message(msg)
}

/// Collects, fits and evaluates; `progress` shows indicatif bars on stderr.
pub fn calibrate(
    policy: &Policy,
    observations: &[OwnedObservation],
    holdout: usize,
    seed: u64,
    fit_opts: &FitOptions,
    progress: bool,
) -> anyhow::Result<(Adaptor, HeldOutTable)> {
    let n = observations.len();
    ensure!(
        holdout >= 1 && holdout < n,
        "--holdout must be at least 1 and leave training samples: {holdout} of {n} samples"
    );
    let split = n - holdout;
    let pb = if progress {
        bar(n, "samples")
    } else {
        ProgressBar::hidden()
    };
    let collected = collect_samples(policy, observations, split, seed, || pb.inc(1))?;
    pb.finish();
    let (train, held_out) = collected.split_at(split);
    let samples: Vec<CalibrationSample> = train.iter().map(|c| c.sample.clone()).collect();
    let pb = if progress {
        bar(fit_opts.epochs + 1, "fitting")
    } else {
        ProgressBar::hidden()
    };
    let adaptor = fit(&samples, fit_opts, |epoch, loss| {
        pb.set_position(epoch as u64 + 1);
        pb.set_prefix(format!("loss {loss:.3e}"));
    })?;
    pb.finish();
    let table = evaluate(&adaptor, train, held_out)?;
    Ok((adaptor, table))
}

pub fn default_out(model: &str) -> PathBuf {
    if Path::new(model).is_dir() {
        Path::new(model).join("adapter.safetensors")
    } else {
        PathBuf::from("adapter.safetensors")
    }
}

pub fn save_adaptor(adaptor: &Adaptor, path: &Path) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    Ok(adaptor.save(path)?)
}

pub fn run(args: CalibrateArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    let device = crate::model::policy::default_device()?;
    let load = LoadOptions {
        adapter: None,
        tokenizer: args.tokenizer.clone(),
        no_adapter: true,
    };
    let policy = Policy::load(&args.model, &load, &device)
        .with_context(|| format!("loading model `{}`", args.model))?;
    let cfg = policy.config();
    let observations = match &args.observations {
        Some(path) => load_recorded(path, cfg, args.samples, &args.prompt)?,
        None => synthetic_observations(
            cfg,
            policy.state_dim(),
            args.samples,
            &args.prompt,
            args.change_fraction,
            args.seed,
        ),
    };
    if observations.len() < args.samples {
        tracing::warn!(
            "the observations file has {} frames: using all of them, not {}",
            observations.len(),
            args.samples
        );
    }
    tracing::info!(model = %cfg.name, weights = policy.weights_source(), ?device, samples = observations.len(), "calibrating the two-step adaptor");
    let fit_opts = FitOptions {
        hidden: args.hidden,
        epochs: args.epochs,
        learning_rate: args.learning_rate,
        seed: args.seed,
        ..FitOptions::default()
    };
    let (adaptor, table) = calibrate(
        &policy,
        &observations,
        args.holdout,
        args.seed,
        &fit_opts,
        true,
    )?;

    let out = args.out.clone().unwrap_or_else(|| default_out(&args.model));
    save_adaptor(&adaptor, &out)?;
    println!("{}", table.to_markdown());
    println!(
        "adapter (hidden {}) written to {}",
        adaptor.hidden(),
        out.display()
    );
    if let Some(json) = &args.json {
        std::fs::write(json, serde_json::to_string_pretty(&table)?)
            .with_context(|| format!("writing {}", json.display()))?;
        println!("table written to {}", json.display());
    }
    println!("total {:.1} s", start.elapsed().as_secs_f64());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use std::collections::HashMap;

    fn tiny() -> Policy {
        Policy::load("tiny", &LoadOptions::default(), &Device::Cpu).unwrap()
    }

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: CalibrateArgs,
    }

    #[test]
    fn cli_run_writes_a_loadable_adapter_and_json_table() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("nested/adapter.safetensors");
        let json = dir.path().join("table.json");
        let argv = [
            "x",
            "--model",
            "tiny",
            "--samples",
            "24",
            "--holdout",
            "8",
            "--epochs",
            "30",
            "--hidden",
            "16",
        ];
        let mut args = Cli::try_parse_from(argv).unwrap().args;
        args.out = Some(out.clone());
        args.json = Some(json.clone());
        run(args).unwrap();
        let cfg = ModelConfig::preset("tiny").unwrap();
        let a = Adaptor::load(&out, cfg.action_horizon, cfg.action_dim, &Device::Cpu).unwrap();
        assert_eq!(a.hidden(), 16);
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
        assert_eq!(
            (v["train_samples"].as_u64(), v["held_out_samples"].as_u64()),
            (Some(16), Some(8))
        );
        assert_eq!(v["rows"].as_array().unwrap().len(), 3);
    }

    #[test]
    fn fitted_is_no_worse_than_plain_on_train_and_collection_is_reproducible() {
        let policy = tiny();
        let obs = synthetic_observations(
            policy.config(),
            policy.state_dim(),
            24,
            "pick it up",
            0.3,
            3,
        );
        assert!(obs[5].state.iter().all(|x| x.abs() <= 1.0) && obs[5].state != obs[6].state);
        let opts = FitOptions {
            hidden: 16,
            epochs: 40,
            ..FitOptions::default()
        };
        let (adaptor, table) = calibrate(&policy, &obs, 8, 3, &opts, false).unwrap();
        let names: Vec<&str> = table.rows.iter().map(|r| r.sampler.as_str()).collect();
        assert_eq!(names, ["two-step (plain)", "two-step (fitted)", "euler-4"]);
        assert_eq!((table.train_samples, table.held_out_samples), (16, 8));
        let (plain, fitted) = (
            table.rows[0].train_mean.unwrap(),
            table.rows[1].train_mean.unwrap(),
        );
        assert!(
            fitted <= plain * 1.0001,
            "train: fitted {fitted} vs plain {plain}"
        );
        assert!(table
            .rows
            .iter()
            .all(|r| r.mean.is_finite() && r.median.is_finite()));
        assert!(table.to_markdown().contains("| euler-4 | 4 |"));
        assert_eq!(adaptor.horizon(), policy.config().action_horizon);
        // Same seed, same sample: the teacher target is bit-identical.
        let a = collect_samples(&policy, &obs[..2], 2, 3, || {}).unwrap();
        let b = collect_samples(&policy, &obs[..2], 1, 3, || {}).unwrap();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(flat(&a[1].sample.target), flat(&b[1].sample.target));
        assert!(a[1].euler4.is_none() && b[1].euler4.is_some() && b[0].euler4.is_none());
    }

    /// Adds a `__metadata__` entry to a candle-written safetensors file (candle cannot write one).
    fn add_metadata(path: &Path, key: &str, value: &str) {
        let bytes = std::fs::read(path).unwrap();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        header["__metadata__"] = serde_json::json!({ key: value });
        let mut h = serde_json::to_vec(&header).unwrap();
        h.resize(h.len().div_ceil(8) * 8, b' ');
        let mut out = (h.len() as u64).to_le_bytes().to_vec();
        out.extend(h);
        out.extend(&bytes[8 + n..]);
        std::fs::write(path, out).unwrap();
    }

    #[test]
    fn recorded_observations_load_and_errors_name_the_tensor() {
        let policy = tiny();
        let cfg = policy.config().clone();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("obs.safetensors");
        let dev = Device::Cpu;
        let (s, h, w) = (5, 20, 30);
        let pixels: Vec<u8> = (0..s * h * w * 3).map(|i| (i * 7 % 251) as u8).collect();
        let images = Tensor::from_vec(pixels, (s, h, w, 3), &dev).unwrap();
        let state = Tensor::from_vec(
            (0..s * 5).map(|i| i as f32 * 0.01).collect::<Vec<_>>(),
            (s, 5),
            &dev,
        )
        .unwrap();
        let prompt = Tensor::new("stack the cups".as_bytes(), &dev).unwrap();
        let mut t: HashMap<String, Tensor> = HashMap::from([
            ("images.left_wrist_0_rgb".into(), images),
            ("state".into(), state),
            ("prompt".into(), prompt),
        ]);
        candle_core::safetensors::save(&t, &path).unwrap();

        let obs = load_recorded(&path, &cfg, 4, "fallback").unwrap();
        assert_eq!(obs.len(), 4);
        assert_eq!(
            (obs[1].prompt.as_str(), obs[1].state.len(), obs[1].state[0]),
            ("stack the cups", 5, 5.0 * 0.01)
        );
        assert_eq!(obs[0].images[0].0, "left_wrist_0_rgb");
        let collected = collect_samples(&policy, &obs, 3, 0, || {}).unwrap();
        assert_eq!(
            collected[0].sample.target.dims(),
            [cfg.action_horizon, cfg.action_dim]
        );

        // The prompt from the metadata instead of a tensor.
        t.remove("prompt");
        candle_core::safetensors::save(&t, &path).unwrap();
        assert_eq!(
            load_recorded(&path, &cfg, 9, "fallback").unwrap()[0].prompt,
            "fallback"
        );
        add_metadata(&path, "prompt", "open the drawer");
        assert_eq!(
            load_recorded(&path, &cfg, 9, "fallback").unwrap()[4].prompt,
            "open the drawer"
        );

        let err = |t: &HashMap<String, Tensor>| {
            candle_core::safetensors::save(t, &path).unwrap();
            format!(
                "{:#}",
                load_recorded(&path, &cfg, 9, "p").expect_err("an error")
            )
        };
        let mut bad = t.clone();
        bad.remove("state");
        assert!(err(&bad).contains("`state`"), "{}", err(&bad));
        let mut bad = t.clone();
        bad.insert(
            "images.top_rgb".into(),
            t["images.left_wrist_0_rgb"].clone(),
        );
        assert!(err(&bad).contains("images.top_rgb"));
        let mut bad = t.clone();
        bad.insert(
            "images.base_0_rgb".into(),
            Tensor::zeros((s, h, w), DType::U8, &dev).unwrap(),
        );
        assert!(err(&bad).contains("`images.base_0_rgb`"));
    }
}
