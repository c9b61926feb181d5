//! `vla-serve bench`: the paper's ablation table (token reuse x two-step sampling) for a
//! preset on a synthetic, temporally coherent frame stream. A benchmark, not a test.
//!
//! Every row replays the same frames with the same per-frame noise seeds; each row starts
//! a fresh session after its warm-up, so chunks alternate full / reuse from the first
//! measured Act. Figures are medians over the measured Acts; `action_rel_l2` and
//! `vit_cosine` compare with the baseline row (10 steps, full ViT) on the same frame.

use crate::model_args::ModelArgs;
use candle_core::{Device, Tensor};
use serde::Serialize;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use crate::model::adapter::relative_l2;
use crate::model::{
    flops, ChunkKind, ImageView, InferOptions, InferOutput, Observation, Policy, ReuseConfig,
    ReuseMode, ReuseState, Sampler,
};
use crate::synthetic::{changed_patch_fraction, SyntheticConfig, SyntheticStream};

#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Measured Acts per row (medians are taken over these).
    #[arg(long, env = "VLA_BENCH_ACTS", default_value_t = 20)]
    pub acts: usize,
    /// Unmeasured Acts per row before a fresh session starts.
    #[arg(long, env = "VLA_BENCH_WARMUP", default_value_t = 3)]
    pub warmup: usize,
    /// Fraction of tokens recomputed on reuse chunks.
    #[arg(long, env = "VLA_REUSE_RHO", default_value_t = 0.4)]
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
    /// Only the rows whose names contain one of these (comma separated).
    #[arg(long, env = "VLA_BENCH_ROWS", value_delimiter = ',')]
    pub rows: Vec<String>,
    /// Also write the table as JSON.
    #[arg(long, env = "VLA_BENCH_JSON")]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub name: String,
    pub reuse_mode: Option<String>,
    pub steps: usize,
    pub vit_ms: f64,
    pub vit_full_ms: Option<f64>,
    pub vit_reuse_ms: Option<f64>,
    pub llm_ms: f64,
    pub action_ms: f64,
    pub total_ms: f64,
    pub fps: f64,
    /// Full-chunk ViT GFLOP/s (analytic FLOPs over measured time).
    pub vit_gflops: f64,
    pub vit_reuse_gflops: Option<f64>,
    pub llm_gflops: f64,
    pub action_gflops: f64,
    /// Mean fraction of patch tokens recomputed per Act.
    pub tokens_recomputed: f64,
    /// Mean relative L2 distance of the actions to the baseline's on the same frame.
    pub action_rel_l2: f64,
    /// Mean cosine of the ViT output tokens to a full recompute, over reuse chunks
    /// (1 when the row has none).
    pub vit_cosine: f64,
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
    /// This run's own dense matmul GFLOP/s at the ViT's MLP shape, the reference for the
    /// ViT's efficiency.
    pub matmul_gflops: f64,
    pub rows: Vec<Row>,
}

struct Config {
    name: &'static str,
    mode: Option<ReuseMode>,
    sampler: Sampler,
}

const CONFIGS: [Config; 6] = [
    Config {
        name: "baseline",
        mode: None,
        sampler: Sampler::Euler { steps: 10 },
    },
    Config {
        name: "reuse-attention",
        mode: Some(ReuseMode::Attention),
        sampler: Sampler::Euler { steps: 10 },
    },
    Config {
        name: "reuse-full",
        mode: Some(ReuseMode::Full),
        sampler: Sampler::Euler { steps: 10 },
    },
    Config {
        name: "two-step",
        mode: None,
        sampler: Sampler::TwoStep,
    },
    Config {
        name: "both-attention",
        mode: Some(ReuseMode::Attention),
        sampler: Sampler::TwoStep,
    },
    Config {
        name: "both-full",
        mode: Some(ReuseMode::Full),
        sampler: Sampler::TwoStep,
    },
];

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

pub fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    Some(if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    })
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Mean over rows of the cosine between corresponding rows of a and b ([tokens, width]).
fn mean_row_cosine(a: &Tensor, b: &Tensor) -> anyhow::Result<f64> {
    let w = a.dim(1)?;
    let (x, y): (Vec<f32>, Vec<f32>) = (a.flatten_all()?.to_vec1()?, b.flatten_all()?.to_vec1()?);
    let c = crate::model::reuse::row_cosines(&x, &y, w);
    Ok(c.iter().map(|&v| v as f64).sum::<f64>() / c.len() as f64)
}

/// Dense f32 matmul throughput at the ViT MLP's shape, measured now: the best of 30
/// runs, so a moment of load from elsewhere on a shared machine does not lower it.
fn matmul_gflops(device: &Device, rows: usize, k: usize, n: usize) -> anyhow::Result<f64> {
    let a = Tensor::randn(0f32, 1.0, (rows, k), device)?;
    let b = Tensor::randn(0f32, 1.0, (k, n), device)?;
    let mut best = f64::INFINITY;
    for _ in 0..30 {
        let t = Instant::now();
        let _ = a.matmul(&b)?;
        device.synchronize()?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (rows * k * n) as f64 / best / 1e9)
}

struct Frames {
    frames: Vec<Vec<Vec<u8>>>,
    change: f32,
}

fn make_frames(policy: &Policy, args: &BenchArgs, count: usize) -> Frames {
    let cfg = policy.config();
    let v = &cfg.vision;
    let mut stream = SyntheticStream::new(SyntheticConfig::new(
        v.image_size,
        v.patch_size,
        cfg.cameras.len(),
        args.change_fraction,
        args.seed,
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

fn act(
    policy: &Policy,
    session: &mut ReuseState,
    frame: &[Vec<u8>],
    i: usize,
    args: &BenchArgs,
    opts: &InferOptions,
) -> anyhow::Result<InferOutput> {
    let cfg = policy.config();
    let s = cfg.vision.image_size;
    let state = state_at(i, policy.state_dim());
    let images = cfg
        .cameras
        .iter()
        .zip(frame)
        .map(|(c, f)| Ok((c.as_str(), ImageView::new(s, s, f, c)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let obs = Observation {
        images,
        state: &state,
        prompt: &args.prompt,
    };
    let opts = InferOptions {
        seed: Some(args.seed.wrapping_mul(1_000_003).wrapping_add(i as u64)),
        ..*opts
    };
    Ok(policy.infer(session, &obs, &opts)?)
}

/// Runs the whole ablation and returns the report.
pub fn run_bench(policy: &Policy, args: &BenchArgs) -> anyhow::Result<Report> {
    let cfg = policy.config().clone();
    let frames = make_frames(policy, args, args.acts.max(1) + args.warmup);
    let (warm, measured) = frames.frames.split_at(args.warmup);
    let rows_all = cfg.cameras.len() * cfg.vision.tokens_per_image();
    let reference = || {
        matmul_gflops(
            policy.device(),
            rows_all,
            cfg.vision.width,
            cfg.vision.mlp_dim,
        )
    };
    // Measured before and after the rows; the better of the two is the machine's figure.
    let matmul_before = reference()?;
    let cams = cfg.cameras.len();
    let per_image = ReuseConfig {
        rho: args.rho,
        ..Default::default()
    }
    .tokens_to_update(cfg.vision.tokens_per_image());
    let selected: Vec<&Config> = CONFIGS
        .iter()
        .filter(|c| {
            c.name == "baseline"
                || args.rows.is_empty()
                || args.rows.iter().any(|r| c.name.contains(r.as_str()))
        })
        .collect();

    let bar = indicatif::ProgressBar::new((selected.len() * (measured.len() + warm.len())) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:>16} [{bar:40}] {pos}/{len} {elapsed}")
            .unwrap(),
    );
    let mut baseline: Vec<(Vec<f32>, Tensor)> = Vec::new();
    let mut rows = Vec::new();
    for c in selected {
        bar.set_message(c.name);
        let opts = InferOptions {
            sampler: c.sampler,
            reuse: c.mode.map(|mode| ReuseConfig {
                rho: args.rho,
                mode,
                refresh_every: args.refresh_every,
                ..Default::default()
            }),
            seed: None,
        };
        let mut session = ReuseState::new();
        for (i, f) in warm.iter().enumerate() {
            act(policy, &mut session, f, i, args, &opts)?;
            bar.inc(1);
        }
        let mut session = ReuseState::new();
        let mut outs = Vec::with_capacity(measured.len());
        for (i, f) in measured.iter().enumerate() {
            outs.push(act(policy, &mut session, f, args.warmup + i, args, &opts)?);
            bar.inc(1);
        }
        if c.name == "baseline" {
            baseline = outs
                .iter()
                .map(|o| (o.actions.clone(), o.image_tokens.clone()))
                .collect();
        }
        rows.push(summarise(&cfg, c, &outs, &baseline, cams, per_image)?);
    }
    bar.finish_and_clear();
    let matmul = matmul_before.max(reference()?);
    Ok(Report {
        preset: cfg.name.clone(),
        acts: measured.len(),
        rho: args.rho,
        refresh_every: args.refresh_every,
        change_fraction_target: args.change_fraction,
        change_fraction_measured: frames.change,
        adaptor_fitted: policy.adaptor().is_some(),
        matmul_gflops: matmul,
        rows,
    })
}

fn summarise(
    cfg: &crate::model::ModelConfig,
    c: &Config,
    outs: &[InferOutput],
    baseline: &[(Vec<f32>, Tensor)],
    cams: usize,
    per_image: usize,
) -> anyhow::Result<Row> {
    let of = |f: &dyn Fn(&InferOutput) -> f64| outs.iter().map(f).collect::<Vec<f64>>();
    let kind = |k: ChunkKind| outs.iter().filter(move |o| o.reuse.kind == k);
    let vit_full: Vec<f64> = kind(ChunkKind::Full).map(|o| ms(o.timings.vit)).collect();
    let vit_reuse: Vec<f64> = kind(ChunkKind::Reuse).map(|o| ms(o.timings.vit)).collect();
    let out_w = cfg.vlm.width;
    let full_flops = flops::vit(&cfg.vision, out_w, cams, None);
    let reuse_flops = c
        .mode
        .map(|m| flops::vit(&cfg.vision, out_w, cams, Some((per_image, m))));
    let prefix_tokens = cams * cfg.vision.tokens_per_image() + outs[0].prompt_tokens;
    let llm_flops = flops::prefix(cfg, prefix_tokens);
    let context = prefix_tokens + usize::from(cfg.variant == crate::model::Variant::Pi0);
    let action_flops = c.sampler.velocity_evaluations() as f64 * flops::expert_step(cfg, context);

    let mut rel = Vec::new();
    let mut cos = Vec::new();
    for (o, (actions, tokens)) in outs.iter().zip(baseline) {
        let a = Tensor::new(o.actions.as_slice(), &Device::Cpu)?;
        let b = Tensor::new(actions.as_slice(), &Device::Cpu)?;
        rel.push(relative_l2(&a, &b)? as f64);
        if o.reuse.kind == ChunkKind::Reuse {
            cos.push(mean_row_cosine(
                &o.image_tokens.to_device(&Device::Cpu)?,
                &tokens.to_device(&Device::Cpu)?,
            )?);
        }
    }
    let total = median(&of(&|o| ms(o.timings.total))).unwrap();
    let llm = median(&of(&|o| ms(o.timings.llm))).unwrap();
    let action = median(&of(&|o| ms(o.timings.action))).unwrap();
    let vit_full_ms = median(&vit_full);
    let vit_reuse_ms = median(&vit_reuse);
    Ok(Row {
        name: c.name.into(),
        reuse_mode: c.mode.map(|m| m.as_str().to_string()),
        steps: c.sampler.velocity_evaluations(),
        vit_ms: median(&of(&|o| ms(o.timings.vit))).unwrap(),
        vit_full_ms,
        vit_reuse_ms,
        llm_ms: llm,
        action_ms: action,
        total_ms: total,
        fps: 1e3 / total,
        vit_gflops: vit_full_ms.map_or(0.0, |t| full_flops / t / 1e6),
        vit_reuse_gflops: vit_reuse_ms.zip(reuse_flops).map(|(t, f)| f / t / 1e6),
        llm_gflops: llm_flops / llm / 1e6,
        action_gflops: action_flops / action / 1e6,
        tokens_recomputed: mean(&of(&|o| {
            o.reuse.tokens_recomputed as f64 / o.reuse.tokens_total as f64
        })),
        action_rel_l2: mean(&rel),
        vit_cosine: if cos.is_empty() { 1.0 } else { mean(&cos) },
    })
}

fn opt(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.1}"))
}

pub fn markdown(r: &Report) -> String {
    let mut s = format!(
        "## vla-serve bench: preset `{}`, {} Acts per row, rho {}, refresh every {}, adaptor {}\n\n\
         Synthetic stream: {:.1} % of patches change per frame (target {:.0} %). Matmul reference: {:.1} GFLOP/s.\n\n",
        r.preset,
        r.acts,
        r.rho,
        r.refresh_every,
        if r.adaptor_fitted { "fitted" } else { "none (plain two-step)" },
        r.change_fraction_measured * 100.0,
        r.change_fraction_target * 100.0,
        r.matmul_gflops
    );
    s += "| row | reuse | steps | ViT ms | ViT full / reuse ms | LLM ms | action ms | total ms | FPS | ViT GFLOP/s full / reuse | tokens recomputed | action rel L2 | ViT cosine |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    for row in &r.rows {
        s += &format!(
            "| {} | {} | {} | {:.1} | {} / {} | {:.1} | {:.1} | {:.1} | {:.2} | {:.1} / {} | {:.1} % | {:.4} | {:.4} |\n",
            row.name,
            row.reuse_mode.as_deref().unwrap_or("-"),
            row.steps,
            row.vit_ms,
            opt(row.vit_full_ms),
            opt(row.vit_reuse_ms),
            row.llm_ms,
            row.action_ms,
            row.total_ms,
            row.fps,
            row.vit_gflops,
            opt(row.vit_reuse_gflops),
            row.tokens_recomputed * 100.0,
            row.action_rel_l2,
            row.vit_cosine
        );
    }
    let find = |n: &str| r.rows.iter().find(|x| x.name == n);
    s += "\n";
    for n in [
        "reuse-attention",
        "reuse-full",
        "both-attention",
        "both-full",
    ] {
        if let Some(row) = find(n) {
            if let (Some(f), Some(u)) = (row.vit_full_ms, row.vit_reuse_ms) {
                s += &format!(
                    "- {n}: reuse-chunk ViT {:.2}x faster than its full chunks\n",
                    f / u
                );
            }
        }
    }
    if let (Some(b), Some(t)) = (find("baseline"), find("two-step")) {
        s += &format!(
            "- action stage: two-step {:.2}x faster than 10 steps\n",
            b.action_ms / t.action_ms
        );
    }
    if let Some(b) = find("baseline") {
        s += &format!(
            "- full-chunk ViT at {:.0} % of the matmul reference; LLM {:.1} GFLOP/s, action {:.1} GFLOP/s\n",
            100.0 * b.vit_gflops / r.matmul_gflops,
            b.llm_gflops,
            b.action_gflops
        );
        for n in ["both-attention", "both-full"] {
            if let Some(x) = find(n) {
                s += &format!(
                    "- {n}: total {:.2}x faster than baseline\n",
                    b.total_ms / x.total_ms
                );
            }
        }
    }
    s
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    if args.acts < 20 {
        tracing::warn!(
            "--acts {} is below the 20 Acts the figures are meant to be medians of",
            args.acts
        );
    }
    let t = Instant::now();
    let policy = args.model.load()?;
    tracing::info!(
        "loaded `{}` ({}) in {:.1} s",
        args.model.name,
        policy.weights_source(),
        t.elapsed().as_secs_f64()
    );
    let report = run_bench(&policy, &args)?;
    print!("{}", markdown(&report));
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_on_tiny_reports_every_row() {
        let policy = Policy::load("tiny", &Default::default(), &Device::Cpu).unwrap();
        let args = BenchArgs {
            model: ModelArgs {
                name: "tiny".into(),
                tokenizer: None,
                adapter: None,
            },
            acts: 4,
            warmup: 1,
            rho: 0.4,
            refresh_every: 2,
            change_fraction: 0.3,
            prompt: "go".into(),
            seed: 1,
            rows: vec![],
            json: None,
        };
        let r = run_bench(&policy, &args).unwrap();
        assert_eq!(r.rows.len(), 6);
        let base = &r.rows[0];
        assert_eq!(base.action_rel_l2, 0.0);
        assert_eq!(base.tokens_recomputed, 1.0);
        let reuse = r.rows.iter().find(|x| x.name == "reuse-full").unwrap();
        // Alternating full / reuse at rho 0.4: (1 + 26/64) / 2 of the tokens.
        assert!((reuse.tokens_recomputed - (1.0 + 26.0 / 64.0) / 2.0).abs() < 1e-9);
        assert!(
            reuse.vit_reuse_ms.is_some()
                && reuse.vit_cosine > 0.5
                && reuse.vit_cosine <= 1.0 + 1e-6
        );
        assert!(
            r.rows
                .iter()
                .find(|x| x.name == "two-step")
                .unwrap()
                .action_rel_l2
                > 0.0
        );
        let md = markdown(&r);
        assert!(md.contains("| both-attention | attention | 2 |"));
        let json: serde_json::Value = serde_json::to_value(&r).unwrap();
        for key in [
            "name",
            "reuse_mode",
            "steps",
            "vit_ms",
            "llm_ms",
            "action_ms",
            "total_ms",
            "fps",
            "vit_gflops",
            "tokens_recomputed",
            "action_rel_l2",
            "vit_cosine",
        ] {
            assert!(json["rows"][0].get(key).is_some(), "{key}");
        }
        assert_eq!(median(&[3.0, 1.0, 2.0, 10.0]), Some(2.5));
    }
}
