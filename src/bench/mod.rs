//! `vla-serve bench`: the ablation table (token reuse x two-step sampling x prefix reuse)
//! for a model on a synthetic, temporally coherent frame stream, and with
//! `--drift-study` the drift rule's sweep. A benchmark, not a test.
//!
//! Every row replays the same frames with the same per-frame noise seeds; each row starts
//! a fresh session after its warm-up, so chunks alternate full / reuse from the first
//! measured Act. Figures are medians over the measured Acts; `action_rel_l2` and
//! `vit_cosine` compare with the baseline row (10 steps, full ViT) on the same frame.
//! The report names the CPU, the instruction set the kernels ran and the matmul
//! reference at the model's own shapes, measured in the same run.

mod drift;
mod markdown;
pub mod matmul;
mod rows;

use crate::cli::model_args::{AdaptorArgs, ModelArgs};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

use crate::model::kernels::isa::{cpu_model, gemm_kernel, Isa};
use crate::model::reuse::DriftMetric;
use crate::model::{
    ChunkKind, ImageView, InferOptions, InferOutput, Observation, Policy, ReuseState,
};
use crate::stats::ms;
use crate::synthetic::{changed_patch_fraction, SyntheticConfig, SyntheticStream};
use crate::transport::wire;

pub use crate::stats::median;
pub use drift::{DriftReport, DriftRow};
pub use markdown::markdown;
pub use matmul::MatmulRef;
pub use rows::{Row, ROWS};

#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    #[command(flatten)]
    pub adaptor: AdaptorArgs,
    /// Measured Acts per row (medians are taken over these).
    #[arg(long, env = "VLA_BENCH_ACTS", default_value_t = 20)]
    pub acts: usize,
    /// Unmeasured Acts per row before a fresh session starts.
    #[arg(long, env = "VLA_BENCH_WARMUP", default_value_t = 3)]
    pub warmup: usize,
    /// Fraction of tokens recomputed on reuse chunks.
    #[arg(
        long = "reuse-rho",
        alias = "rho",
        env = "VLA_REUSE_RHO",
        default_value_t = 0.4
    )]
    pub rho: f32,
    #[arg(long, env = "VLA_REFRESH_EVERY", default_value_t = 2)]
    pub refresh_every: u32,
    /// Target fraction of patches that change between consecutive synthetic frames.
    #[arg(long, env = "VLA_CHANGE_FRACTION", default_value_t = 0.3)]
    pub change_fraction: f32,
    #[arg(
        long,
        env = "VLA_PROMPT",
        default_value = "pick up the red block and place it in the bowl"
    )]
    pub prompt: String,
    #[arg(long, env = "VLA_SEED", default_value_t = 0)]
    pub seed: u64,
    /// Only these rows (comma separated names; `baseline` always runs). Rows: baseline,
    /// reuse-attention, reuse-layer, two-step, both-attention, both-layer,
    /// both-attention-llm, both-layer-llm.
    #[arg(long, env = "VLA_BENCH_ROWS", value_delimiter = ',')]
    pub rows: Vec<String>,
    /// Also write the table as JSON.
    #[arg(long, env = "VLA_BENCH_JSON")]
    pub json: Option<PathBuf>,
    /// Instead of the table: the drift rule's sweep over change fractions and refresh
    /// periods, with and without the rule, and which drift metric predicts the error.
    #[arg(long, env = "VLA_BENCH_DRIFT_STUDY")]
    pub drift_study: bool,
    /// Change fractions of the drift sweep.
    #[arg(long, value_delimiter = ',', default_value = "0.1,0.3,0.6")]
    pub study_changes: Vec<f32>,
    /// Refresh periods of the drift sweep.
    #[arg(long, value_delimiter = ',', default_value = "2,4,8")]
    pub study_refresh: Vec<u32>,
    /// The drift rule of the sweep's "with drift" runs.
    #[arg(long, env = "VLA_DRIFT_METRIC", default_value = "changed-fraction", value_parser = wire::flag::<wire::DriftMetric, DriftMetric>())]
    pub drift_metric: DriftMetric,
    #[arg(long, env = "VLA_DRIFT_THRESHOLD", default_value_t = 0.4)]
    pub drift_threshold: f32,
}

/// Where and how the run happened: the CPU, the kernels' instruction set, gemm's kernel.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    pub cpu: String,
    /// The instruction set of the element-wise kernels (`--cpu-isa` may lower it).
    pub kernels_isa: String,
    /// The best the CPU has.
    pub detected_isa: String,
    pub gemm_kernel: String,
    pub threads: usize,
    /// `cpu` or `cuda`: where the model ran.
    pub device: &'static str,
    /// `fast` (the CPU kernels) or `generic` (candle's ops, as on a GPU).
    pub kernels: &'static str,
    /// The compute dtype of the weights and the matmul references.
    pub dtype: &'static str,
}

impl Machine {
    /// This machine, and how `policy` runs on it.
    pub fn of(policy: &Policy) -> Machine {
        // The fast kernels are f32 on the CPU only; everything else takes candle's ops.
        let fast = policy.compute().fast();
        let generic = !policy.device().is_cpu()
            || policy.dtype() != candle_core::DType::F32
            || fast.is_none();
        Machine {
            cpu: cpu_model(),
            // Where candle's ops run the element-wise work, what the CPU has.
            kernels_isa: fast.unwrap_or_else(Isa::detected).to_string(),
            detected_isa: Isa::detected().to_string(),
            gemm_kernel: gemm_kernel().to_string(),
            threads: rayon::current_num_threads(),
            device: if policy.device().is_cpu() {
                "cpu"
            } else {
                "cuda"
            },
            kernels: if generic { "generic" } else { "fast" },
            dtype: crate::model::load::precision::name(policy.dtype()),
        }
    }
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub preset: String,
    pub acts: usize,
    pub rho: f32,
    pub refresh_every: u32,
    pub change_fraction_target: f32,
    pub change_fraction_measured: f32,
    pub adaptor_fitted: bool,
    pub machine: Machine,
    /// This run's dense matmul GFLOP/s at the ViT's MLP shape (also in `matmul`).
    pub matmul_gflops: f64,
    /// This run's matmul GFLOP/s at each stage's largest layer shape.
    pub matmul: Vec<MatmulRef>,
    pub rows: Vec<Row>,
}

/// One synthetic frame: RGB8 bytes per camera.
pub(crate) type Frame = Vec<Vec<u8>>;

pub(crate) struct Frames {
    pub frames: Vec<Frame>,
    /// The measured mean fraction of patches changing between consecutive frames.
    pub change: f32,
}

pub(crate) fn make_frames(
    policy: &Policy,
    change_fraction: f32,
    seed: u64,
    count: usize,
) -> Frames {
    let cfg = policy.config();
    let v = &cfg.vision;
    let mut stream = SyntheticStream::new(SyntheticConfig::new(
        v.image_size,
        v.patch_size,
        cfg.cameras.len(),
        change_fraction,
        seed,
    ));
    let frames: Vec<Vec<Vec<u8>>> = (0..count).map(|_| stream.next_frame()).collect();
    let changes: Vec<f32> = frames
        .windows(2)
        .flat_map(|w| {
            w[0].iter()
                .zip(&w[1])
                .map(|(a, b)| changed_patch_fraction(a, b, v.image_size, v.patch_size))
        })
        .collect();
    let change = changes.iter().sum::<f32>() / changes.len().max(1) as f32;
    Frames { frames, change }
}

fn state_at(i: usize, dim: usize) -> Vec<f32> {
    (0..dim)
        .map(|d| (0.3 * i as f32 + d as f32).sin() * 0.8)
        .collect()
}

/// Runs `f` on the observation of frame `i` of the stream (its state follows from `i`).
fn with_observation<R>(
    policy: &Policy,
    frame: &[Vec<u8>],
    i: usize,
    args: &BenchArgs,
    f: impl FnOnce(&Observation) -> anyhow::Result<R>,
) -> anyhow::Result<R> {
    let cfg = policy.config();
    let s = cfg.vision.image_size;
    let state = state_at(i, policy.state_dim());
    let images = cfg
        .cameras
        .iter()
        .zip(frame)
        .map(|(c, f)| Ok((c.as_str(), ImageView::new(s, s, f, c)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    f(&Observation {
        images,
        state: &state,
        prompt: &args.prompt,
    })
}

/// One Act on frame `i` of the stream (its state and noise seed follow from `i`).
pub(crate) fn act(
    policy: &Policy,
    session: &mut ReuseState,
    frame: &[Vec<u8>],
    i: usize,
    args: &BenchArgs,
    opts: &InferOptions,
) -> anyhow::Result<InferOutput> {
    let opts = InferOptions {
        seed: Some(args.seed.wrapping_mul(1_000_003).wrapping_add(i as u64)),
        ..opts.clone()
    };
    with_observation(policy, frame, i, args, |obs| {
        Ok(policy.infer(session, obs, &opts)?)
    })
}

/// The mean Act time over the refresh cycle: the median full-chunk and reuse-chunk Acts
/// weighted by how often each ran (the plain median once only one kind has chunks).
pub(crate) fn cycle_ms(outs: &[InferOutput]) -> f64 {
    let total_of = |k: ChunkKind| -> Vec<f64> {
        outs.iter()
            .filter(|o| o.reuse.kind == k)
            .map(|o| ms(o.timings.total))
            .collect()
    };
    let (full, reuse) = (total_of(ChunkKind::Full), total_of(ChunkKind::Reuse));
    let share = full.len() as f64 / outs.len().max(1) as f64;
    match (median(&full), median(&reuse)) {
        (Some(f), Some(r)) => share * f + (1.0 - share) * r,
        (f, r) => f.or(r).unwrap_or(0.0),
    }
}

/// Warms up on `warm` with a throwaway session, then runs `measured` on a fresh one (so
/// chunks alternate from the first measured Act), ticking `bar` once per Act.
pub(crate) fn run_stream(
    policy: &Policy,
    args: &BenchArgs,
    (warm, measured): (&[Frame], &[Frame]),
    opts: &InferOptions,
    bar: &indicatif::ProgressBar,
) -> anyhow::Result<Vec<InferOutput>> {
    let mut session = ReuseState::new();
    for (i, f) in warm.iter().enumerate() {
        act(policy, &mut session, f, i, args, opts)?;
        bar.inc(1);
    }
    // Replaced, not shadowed: a shadowed session would keep its reuse cache (hundreds of
    // MB at smolvla_base's size) alive beside the measured one, which one robot never has.
    session = ReuseState::new();
    let mut outs = Vec::with_capacity(measured.len());
    for (i, f) in measured.iter().enumerate() {
        outs.push(act(policy, &mut session, f, warm.len() + i, args, opts)?);
        bar.inc(1);
    }
    Ok(outs)
}

/// Tokens of the prefix for this run's prompt (image tokens of every camera + prompt);
/// SmolVLA's image tokens are its pixel-shuffled ones, not the ViT's patches.
fn prefix_tokens(policy: &Policy, args: &BenchArgs, frame: &[Vec<u8>]) -> anyhow::Result<usize> {
    let per_image = policy.config().image_tokens();
    with_observation(policy, frame, 0, args, |obs| {
        let p = policy.prepare(obs)?;
        Ok(p.cameras.len() * per_image + p.token_ids.len())
    })
}

pub(crate) fn progress(len: usize) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:>24} [{bar:40}] {pos}/{len} {elapsed}")
            .unwrap(),
    );
    bar
}

/// Runs the ablation rows and returns the report.
pub fn run_bench(policy: &Policy, args: &BenchArgs) -> anyhow::Result<Report> {
    let cfg = policy.config().clone();
    let frames = make_frames(
        policy,
        args.change_fraction,
        args.seed,
        args.acts.max(1) + args.warmup,
    );
    let cams = cfg.cameras.len();
    let tokens = prefix_tokens(policy, args, &frames.frames[0])?;
    // Measured before and after the rows; per shape the better of the two counts.
    let before = matmul::measure(policy, cams, tokens, None)?;
    let rows = rows::run(policy, args, &frames.frames)?;
    let refs = matmul::measure(policy, cams, tokens, Some(&before))?;
    Ok(Report {
        preset: cfg.name.clone(),
        acts: args.acts.max(1),
        rho: args.rho,
        refresh_every: args.refresh_every,
        change_fraction_target: args.change_fraction,
        change_fraction_measured: frames.change,
        adaptor_fitted: policy.adaptor().is_some(),
        machine: Machine::of(policy),
        matmul_gflops: matmul::of(&refs, "vit_mlp"),
        matmul: refs,
        rows,
    })
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    if args.acts < 20 {
        tracing::warn!(
            "--acts {} is below the 20 Acts the figures are meant to be medians of",
            args.acts
        );
    }
    let t = Instant::now();
    let policy = args.model.load(&args.adaptor)?;
    tracing::info!(
        "loaded `{}` ({}) in {:.1} s",
        args.model.name,
        policy.weights_source(),
        t.elapsed().as_secs_f64()
    );
    if args.drift_study {
        let report = drift::run(&policy, &args)?;
        print!("{}", drift::markdown(&report));
        if let Some(path) = &args.json {
            std::fs::write(path, serde_json::to_string_pretty(&report)?)?;
        }
        return Ok(());
    }
    let report = run_bench(&policy, &args)?;
    print!("{}", markdown(&report));
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests;
