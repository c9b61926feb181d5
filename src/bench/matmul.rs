//! The matmul reference: dense matmul throughput in the model's compute dtype at its own
//! layer shapes,
//! measured in the same run as the stages, so a stage's GFLOP/s reads as a fraction of
//! what the machine's matmul reaches right now.
//!
//! It runs through the model's own dense-layer path ([`linear`]: one gemm call on the CPU
//! fast path, candle's matmul elsewhere), not `Tensor::matmul`: on the CPU candle's matmul
//! works out its thread count on every call (reading /proc/cpuinfo where the machine has
//! no CPU capacity files), which at small shapes takes far longer than the product itself,
//! so the reference measured that instead and stages ran at many times "100 %" of it
//! (`tiny`'s expert MLP, 10 x 32 x 128: 2 GFLOP/s against 20 in the action stage).

use candle_core::{DType, Device, Tensor};
use serde::Serialize;
use std::time::Instant;

use crate::model::kernels::linear::linear;
use crate::model::kernels::path::Compute;
use crate::model::{ModelConfig, Policy};

#[derive(Debug, Clone, Serialize)]
pub struct MatmulRef {
    /// Which layer's shape: `vit_mlp`, `llm_mlp` or `expert_mlp`.
    pub shape: &'static str,
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub gflops: f64,
}

/// Best of `reps` runs of a [m, k] x [k, n] matmul, so a moment of load from elsewhere on
/// a shared machine does not lower the figure; on route `c`, as the stages run.
pub fn gflops(
    c: Compute,
    device: &Device,
    dtype: DType,
    (m, k, n): (usize, usize, usize),
    reps: usize,
) -> anyhow::Result<f64> {
    let a = Tensor::randn(0f32, 1.0, (m, k), device)?.to_dtype(dtype)?;
    let b = Tensor::randn(0f32, 1.0, (k, n), device)?.to_dtype(dtype)?;
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        let _ = linear(c, &a, &b, None, None)?;
        device.synchronize()?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (m * k * n) as f64 / best / 1e9)
}

/// The shapes of each stage's largest matmul: the ViT MLP's first layer over every image
/// token, the prefix LLM's fused gate/up projection over `prefix_tokens`, and the action
/// expert's over the horizon.
pub fn shapes(
    cfg: &ModelConfig,
    cameras: usize,
    prefix_tokens: usize,
) -> [(&'static str, usize, usize, usize); 3] {
    let v = &cfg.vision;
    [
        (
            "vit_mlp",
            cameras * v.tokens_per_image(),
            v.width,
            v.mlp_dim,
        ),
        ("llm_mlp", prefix_tokens, cfg.vlm.width, 2 * cfg.vlm.mlp_dim),
        (
            "expert_mlp",
            cfg.action_horizon,
            cfg.expert.width,
            2 * cfg.expert.mlp_dim,
        ),
    ]
}

/// Measures every shape on `policy`'s device and dtype; with `better_of`, keeps the
/// higher of the two runs per shape.
pub fn measure(
    policy: &Policy,
    cameras: usize,
    prefix_tokens: usize,
    better_of: Option<&[MatmulRef]>,
) -> anyhow::Result<Vec<MatmulRef>> {
    let (device, dtype) = (policy.device(), policy.dtype());
    // Half precision on the CPU has no fast matmul: fewer repetitions keep it short.
    let reps = if device.is_cpu() && dtype != DType::F32 {
        3
    } else {
        30
    };
    shapes(policy.config(), cameras, prefix_tokens)
        .into_iter()
        .enumerate()
        .map(|(i, (shape, m, k, n))| {
            let g = gflops(policy.compute(), device, dtype, (m, k, n), reps)?;
            let earlier = better_of.and_then(|b| b.get(i)).map_or(0.0, |r| r.gflops);
            Ok(MatmulRef {
                shape,
                m,
                k,
                n,
                gflops: g.max(earlier),
            })
        })
        .collect()
}

/// The reference of one shape (0 when it was not measured).
pub fn of(refs: &[MatmulRef], shape: &str) -> f64 {
    refs.iter()
        .find(|r| r.shape == shape)
        .map_or(0.0, |r| r.gflops)
}
