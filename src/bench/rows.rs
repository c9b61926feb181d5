//! The ablation rows: each a sampler and a reuse setting, run over the same frames.

use candle_core::{Device, Tensor};
use serde::Serialize;

use super::{cycle_ms, progress, run_stream, BenchArgs};
use crate::model::reuse::DriftPolicy;
use crate::model::{
    flops, ChunkKind, InferOptions, InferOutput, ModelConfig, Policy, ReuseConfig, ReuseMode,
    Sampler, Variant,
};
use crate::stats::{mean, median, ms, relative_l2};
use crate::transport::wire::WireName;

pub struct Config {
    pub name: &'static str,
    pub mode: Option<ReuseMode>,
    pub sampler: Sampler,
    /// Prefix-LLM reuse on reuse chunks.
    pub llm: bool,
}

const fn row(name: &'static str, mode: Option<ReuseMode>, steps: usize, llm: bool) -> Config {
    Config {
        name,
        mode,
        sampler: match steps {
            2 => Sampler::TwoStep,
            _ => Sampler::Euler { steps },
        },
        llm,
    }
}

use ReuseMode::{Attention, Layer};
pub const ROWS: [Config; 8] = [
    row("baseline", None, 10, false),
    row("reuse-attention", Some(Attention), 10, false),
    row("reuse-layer", Some(Layer), 10, false),
    row("two-step", None, 2, false),
    // The seed paper's configuration.
    row("both-attention", Some(Attention), 2, false),
    row("both-layer", Some(Layer), 2, false),
    row("both-attention-llm", Some(Attention), 2, true),
    row("both-layer-llm", Some(Layer), 2, true),
];

#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub name: String,
    pub reuse_mode: Option<String>,
    pub llm_reuse: bool,
    pub steps: usize,
    pub vit_ms: f64,
    pub vit_full_ms: Option<f64>,
    pub vit_reuse_ms: Option<f64>,
    pub llm_ms: f64,
    /// Prefix time on chunks that ran the whole prefix, and on prefix-reuse chunks.
    pub llm_full_ms: Option<f64>,
    pub llm_reuse_ms: Option<f64>,
    pub action_ms: f64,
    /// Median over all measured Acts.
    pub total_ms: f64,
    /// The mean Act time over the refresh cycle: the median full-chunk Act and the median
    /// reuse-chunk Act weighted by how often each ran (the plain median is just the
    /// reuse chunk's time once reuse chunks are the majority, e.g. refresh every 4).
    pub cycle_ms: f64,
    /// Acts per second at `cycle_ms`.
    pub fps: f64,
    /// Full-chunk ViT GFLOP/s (analytic FLOPs over measured time).
    pub vit_gflops: f64,
    pub vit_reuse_gflops: Option<f64>,
    /// Whole-prefix GFLOP/s, and on prefix-reuse chunks.
    pub llm_gflops: f64,
    pub llm_reuse_gflops: Option<f64>,
    pub action_gflops: f64,
    /// Mean fraction of patch tokens recomputed per Act.
    pub tokens_recomputed: f64,
    /// Mean fraction of prefix tokens recomputed per Act.
    pub prefix_tokens_recomputed: f64,
    /// Mean relative L2 distance of the actions to the baseline's on the same frame.
    pub action_rel_l2: f64,
    /// Mean cosine of the ViT output tokens to a full recompute, over reuse chunks
    /// (1 when the row has none).
    pub vit_cosine: f64,
}

/// Runs the selected rows over `frames` (the first `args.warmup` warm up).
pub fn run(policy: &Policy, args: &BenchArgs, frames: &[Vec<Vec<u8>>]) -> anyhow::Result<Vec<Row>> {
    let cfg = policy.config();
    let (warm, measured) = frames.split_at(args.warmup.min(frames.len().saturating_sub(1)));
    for name in &args.rows {
        if !ROWS.iter().any(|r| r.name == name) {
            anyhow::bail!(
                "unknown bench row `{name}` (rows: {})",
                ROWS.iter().map(|r| r.name).collect::<Vec<_>>().join(", ")
            );
        }
    }
    let selected: Vec<&Config> = ROWS
        .iter()
        .filter(|c| {
            c.name == "baseline" || args.rows.is_empty() || args.rows.iter().any(|r| r == c.name)
        })
        .collect();
    let bar = progress(selected.len() * frames.len());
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
                llm: c.llm,
                // The ablation times fixed refresh periods; the drift rule has its own
                // study (`--drift-study`).
                drift: DriftPolicy::Off,
            }),
            seed: None,
            noise: None,
            rtc: None,
            warm: Default::default(),
        };
        let outs = run_stream(policy, args, (warm, measured), &opts, &bar)?;
        if c.name == "baseline" {
            baseline = outs
                .iter()
                .map(|o| (o.actions.clone(), o.image_tokens.clone()))
                .collect();
        }
        rows.push(summarise(cfg, c, args.rho, &outs, &baseline)?);
    }
    bar.finish_and_clear();
    Ok(rows)
}

/// Mean over rows of the cosine between corresponding rows of a and b ([tokens, width]).
fn mean_row_cosine(a: &Tensor, b: &Tensor) -> anyhow::Result<f64> {
    let w = a.dim(1)?;
    let f32_values = |t: &Tensor| {
        t.to_dtype(candle_core::DType::F32)?
            .flatten_all()?
            .to_vec1()
    };
    let (x, y): (Vec<f32>, Vec<f32>) = (f32_values(a)?, f32_values(b)?);
    let c = crate::model::layers::vit_cache::row_cosines(&x, &y, w);
    Ok(c.iter().map(|&v| v as f64).sum::<f64>() / c.len() as f64)
}

/// Relative L2 distance of two action chunks.
pub(crate) fn action_error(a: &[f32], b: &[f32]) -> anyhow::Result<f64> {
    let a = Tensor::new(a, &Device::Cpu)?;
    let b = Tensor::new(b, &Device::Cpu)?;
    Ok(relative_l2(&a, &b)? as f64)
}

fn summarise(
    cfg: &ModelConfig,
    c: &Config,
    rho: f32,
    outs: &[InferOutput],
    baseline: &[(Vec<f32>, Tensor)],
) -> anyhow::Result<Row> {
    let of = |f: &dyn Fn(&InferOutput) -> f64| outs.iter().map(f).collect::<Vec<f64>>();
    let vit_of = |k: ChunkKind| -> Vec<f64> {
        outs.iter()
            .filter(|o| o.reuse.kind == k)
            .map(|o| ms(o.timings.vit))
            .collect()
    };
    let partial = |o: &&InferOutput| o.reuse.prefix_tokens_recomputed < o.reuse.prefix_tokens_total;
    let llm_full: Vec<f64> = outs
        .iter()
        .filter(|o| !partial(o))
        .map(|o| ms(o.timings.llm))
        .collect();
    let llm_partial: Vec<&InferOutput> = outs.iter().filter(partial).collect();
    let cams = outs[0].reuse.tokens_total / cfg.vision.tokens_per_image();
    let per_image = ReuseConfig {
        rho,
        ..Default::default()
    }
    .tokens_to_update(cfg.vision.tokens_per_image());
    let out_w = cfg.vlm.width;
    let full_flops = flops::vit(&cfg.vision, out_w, cams, None);
    let reuse_flops = c
        .mode
        .map(|m| flops::vit(&cfg.vision, out_w, cams, Some((per_image, m))));
    let prefix_tokens = outs[0].reuse.prefix_tokens_total;
    let llm_flops = flops::prefix(cfg, prefix_tokens);
    // pi0's and SmolVLA's state token joins the context the actions attend to.
    let context = prefix_tokens + usize::from(cfg.variant != Variant::Pi05);
    let action_flops = c.sampler.velocity_evaluations() as f64 * flops::expert_step(cfg, context);

    let mut rel = Vec::new();
    let mut cos = Vec::new();
    for (o, (actions, tokens)) in outs.iter().zip(baseline) {
        rel.push(action_error(&o.actions, actions)?);
        if o.reuse.kind == ChunkKind::Reuse {
            cos.push(mean_row_cosine(
                &o.image_tokens.to_device(&Device::Cpu)?,
                &tokens.to_device(&Device::Cpu)?,
            )?);
        }
    }
    let total = median(&of(&|o| ms(o.timings.total))).unwrap();
    let cycle = cycle_ms(outs);
    let action = median(&of(&|o| ms(o.timings.action))).unwrap();
    let vit_full_ms = median(&vit_of(ChunkKind::Full));
    let vit_reuse_ms = median(&vit_of(ChunkKind::Reuse));
    let llm_full_ms = median(&llm_full);
    let llm_reuse_ms = median(
        &llm_partial
            .iter()
            .map(|o| ms(o.timings.llm))
            .collect::<Vec<_>>(),
    );
    let llm_reuse_flops = llm_partial.first().map(|o| {
        flops::prefix_rows(
            cfg,
            o.reuse.prefix_tokens_recomputed,
            o.reuse.prefix_tokens_total,
        )
    });
    Ok(Row {
        name: c.name.into(),
        reuse_mode: c.mode.map(|m| m.wire_name().to_string()),
        llm_reuse: c.llm,
        steps: c.sampler.velocity_evaluations(),
        vit_ms: median(&of(&|o| ms(o.timings.vit))).unwrap(),
        vit_full_ms,
        vit_reuse_ms,
        llm_ms: median(&of(&|o| ms(o.timings.llm))).unwrap(),
        llm_full_ms,
        llm_reuse_ms,
        action_ms: action,
        total_ms: total,
        cycle_ms: cycle,
        fps: 1e3 / cycle,
        vit_gflops: vit_full_ms.map_or(0.0, |t| full_flops / t / 1e6),
        vit_reuse_gflops: vit_reuse_ms.zip(reuse_flops).map(|(t, f)| f / t / 1e6),
        llm_gflops: llm_full_ms.map_or(0.0, |t| llm_flops / t / 1e6),
        llm_reuse_gflops: llm_reuse_ms.zip(llm_reuse_flops).map(|(t, f)| f / t / 1e6),
        action_gflops: action_flops / action / 1e6,
        tokens_recomputed: mean(&of(&|o| {
            o.reuse.tokens_recomputed as f64 / o.reuse.tokens_total as f64
        })),
        prefix_tokens_recomputed: mean(&of(&|o| {
            o.reuse.prefix_tokens_recomputed as f64 / o.reuse.prefix_tokens_total as f64
        })),
        action_rel_l2: mean(&rel),
        vit_cosine: if cos.is_empty() { 1.0 } else { mean(&cos) },
    })
}
