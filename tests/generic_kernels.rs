//! The device path on the CPU: every stage through candle's generic ops (`--kernels
//! generic`, the code a GPU runs) against the fast CPU kernels, on `tiny`, `small` and
//! the LeRobot pi0 / pi0.5 directories, for a full chunk then a reuse chunk on a changed
//! frame, in both reuse modes (with and without prefix-LLM reuse) and both samplers.
//!
//! Tolerance: max |generic - fast| <= 1e-4 x max |fast| for the actions and the image
//! tokens. Both paths are f32; they differ in summation order and the fast kernels'
//! exp / tanh approximations (relative error 2e-6), which the 10 Euler steps compound to
//! about 1e-5 at most here, while a wrong index or mask in either path is off by far more.
//!
//! The kernel choice is a value each policy holds: both run side by side in one process.

mod common;

use candle_core::Device;
use common::model::{configurations, relative_gap, two_chunks};
use std::path::PathBuf;
use vla_serve::model::kernels::Compute;
use vla_serve::model::{InferOptions, LoadOptions, Policy};

const TOLERANCE: f32 = 1e-4;

fn load(name: &str, compute: Compute) -> Policy {
    let fixtures = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot");
    let (model, tokenizer) = match name {
        "tiny" | "small" => (name.to_string(), None),
        dir => (
            fixtures.join(dir).to_str().unwrap().to_string(),
            Some(fixtures.join("tokenizer.json")),
        ),
    };
    let opts = LoadOptions {
        tokenizer,
        compute,
        ..Default::default()
    };
    Policy::load(&model, &opts, &Device::Cpu).unwrap()
}

#[test]
fn the_generic_path_matches_the_fast_cpu_kernels() {
    let configs = configurations();
    let mut worst = 0f32;
    for model in ["tiny", "pi0", "pi05", "small"] {
        let fast = load(model, Compute::default());
        let generic = load(model, Compute::Generic);
        assert_eq!(generic.compute(), Compute::Generic);
        // `small` is slow in a debug build: one configuration per sampler.
        let picked: Vec<_> = match model {
            "small" => vec![configs[1], configs[3]],
            _ => configs.to_vec(),
        };
        for (sampler, reuse) in picked {
            let opts = InferOptions {
                sampler,
                reuse,
                seed: Some(11),
                noise: None,
                rtc: None,
                warm: Default::default(),
            };
            let on_fast = two_chunks(&fast, &opts);
            let on_generic = two_chunks(&generic, &opts);
            for (chunk, (f, g)) in on_fast.iter().zip(&on_generic).enumerate() {
                let what = format!("{model} {sampler:?} {reuse:?} chunk {chunk}");
                let actions = relative_gap(&g.actions, &f.actions);
                let tokens = relative_gap(&g.tokens, &f.tokens);
                assert!(actions <= TOLERANCE, "{what}: actions off by {actions:e}");
                assert!(
                    tokens <= TOLERANCE,
                    "{what}: image tokens off by {tokens:e}"
                );
                worst = worst.max(actions).max(tokens);
            }
        }
    }
    eprintln!("largest relative gap, generic vs fast: {worst:e}");
}
