//! The f32 linear kernel at the demo policy's layer shapes and growing row counts (what
//! a batch of requests gives a matmul), in GFLOP/s: the matmul reference for the batching
//! figures in `docs/performance.md`.
//!
//!     cargo run --release --example gemm_rows

use candle_core::{Device, Tensor};
use std::time::Instant;
use vla_serve::model::kernels::linear::linear;
use vla_serve::model::kernels::path::Compute;
fn main() {
    let dev = Device::Cpu;
    for (k, n) in [
        (144usize, 432usize),
        (144, 288),
        (288, 144),
        (768, 144),
        (128, 512),
    ] {
        let w = Tensor::randn(0f32, 1.0, (k, n), &dev).unwrap();
        for m in [32usize, 64, 128, 256, 512, 2048] {
            let x = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
            let c = Compute::default();
            for _ in 0..20 {
                linear(c, &x, &w, None, None).unwrap();
            }
            let iters = (2_000_000_000 / (m * k * n)).max(10);
            let t = Instant::now();
            for _ in 0..iters {
                linear(c, &x, &w, None, None).unwrap();
            }
            let s = t.elapsed().as_secs_f64() / iters as f64;
            println!(
                "{m:5}x{k}x{n}: {:8.1} us  {:6.1} GFLOP/s",
                s * 1e6,
                2.0 * (m * k * n) as f64 / s / 1e9
            );
        }
    }
}
