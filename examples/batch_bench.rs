//! Cross-session batching in process: `Policy::infer_batch` over B sessions' Acts at
//! once (B = 1, 2, 4, 8, 16 by default), each session its own observation, reuse off, the
//! model's default sampler; the median over the iterations of the batch's time, its time
//! per request and its stage times:
//!
//!     cargo run --release --example batch_bench -- [demo|small|DIR]   # BATCHES=1,8 ITERS=40
//!
//! It times the model alone (no transport, no load tester on the same cores), so it shows
//! what batching saves of the model's own work; `tests/reference/bench_batching.sh` measures
//! the server end to end.

use candle_core::Device;
use std::time::Instant;
use vla_serve::model::*;

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let model = std::env::args().nth(1).unwrap_or("demo".into());
    let p = Policy::load(&model, &LoadOptions::default(), &Device::Cpu).unwrap();
    let m = p.metadata();
    let size = m.image_size;
    let frame = |i: usize| -> Vec<u8> {
        (0..size * size * 3)
            .map(|j| ((j * 7 + i * 13) % 251) as u8)
            .collect()
    };
    let frames: Vec<Vec<u8>> = (0..256).map(frame).collect();
    let state = vec![0.1f32; m.state_dim.min(4)];
    let opts = InferOptions {
        reuse: None,
        seed: Some(1),
        ..Default::default()
    };
    let iters: usize = env("ITERS", 40);
    let batches: String = env("BATCHES", "1,2,4,8,16".to_string());
    println!(
        "{model}: {} px, {} cameras, sampler {:?}",
        size,
        m.cameras.len(),
        opts.sampler
    );
    for b in batches.split(',').map(|v| v.parse::<usize>().unwrap()) {
        let mut sessions: Vec<ReuseState> = (0..b).map(|_| ReuseState::new()).collect();
        let obs: Vec<Observation> = (0..b)
            .map(|i| Observation {
                images: m
                    .cameras
                    .iter()
                    .map(|c| {
                        (
                            c.as_str(),
                            ImageView::new(size, size, &frames[i % 256], c).unwrap(),
                        )
                    })
                    .collect(),
                state: &state,
                prompt: "pick up the red cube",
            })
            .collect();
        let mut runs = Vec::with_capacity(iters);
        for _ in 0..iters {
            let mut items: Vec<BatchItem> = sessions
                .iter_mut()
                .zip(&obs)
                .map(|(session, obs)| BatchItem {
                    session,
                    obs,
                    opts: &opts,
                })
                .collect();
            let t = Instant::now();
            let out = p.infer_batch(&mut items);
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let s = out[0].as_ref().unwrap().timings;
            let stage = |d: std::time::Duration| d.as_secs_f64() * 1e3;
            runs.push((ms, stage(s.vit), stage(s.llm), stage(s.action)));
        }
        runs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (ms, vit, llm, action) = runs[runs.len() / 2];
        println!(
            "batch {b:2}: {ms:8.2} ms, {:7.2} ms a request (first pass: vit {vit:.2}, prefix {llm:.2}, expert {action:.2} ms)",
            ms / b as f64
        );
    }
}
