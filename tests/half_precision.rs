//! `--dtype bf16 | f16` on the CPU: the same seeded weights stored and multiplied in half
//! precision against f32, on `tiny` and the LeRobot pi0 / pi0.5 directories, for a full
//! chunk then a reuse chunk in both reuse modes and both samplers; the LeRobot fixtures
//! in bf16 against LeRobot's own f32 outputs; and the caches' bytes.
//!
//! Tolerances, as max |half - f32| / max |f32| per output:
//! - bf16 keeps 8 significant bits, a relative rounding of up to 2^-9 = 2e-3 per stored
//!   value. Every weight and every activation between layers is rounded once, and the
//!   ViT (2 layers), the prefix (2 layers) and the expert (2 layers, 10 steps) each add
//!   their own, so a few times 2^-9 per stage: 3e-2 is the bound (observed: 1.2e-2).
//!   A wrong or missing weight is off by far more, and a missing conversion is an error.
//! - f16 keeps 11 bits (2^-12 = 2.4e-4 per value): 8x tighter, 4e-3 (observed 1.8e-3).
//! - Against LeRobot's f32 reference, bf16 is held to the same 3e-2 (observed 1.8e-2,
//!   pi0.5's velocity).
//!
//! A norm computed in bf16 would pass too (candle's norm kernels accumulate their
//! statistics in f32 either way), so the f32 boundaries are asserted where they show:
//! the caches' bytes and the sampler's f32 output.
//!
//! The reuse chunk recomputes exactly the changed quarter of the tokens, so both dtypes
//! pick the same tokens (near-ties among unchanged ones could order differently).

mod common;

use candle_core::{DType, Device};
use common::model::{
    configurations, lerobot_fixtures, lerobot_observation, lerobot_reference, relative_gap,
    two_chunks,
};
use std::collections::HashMap;
use vla_serve::model::{InferOptions, LoadOptions, Policy, Sampler};

const BF16_TOLERANCE: f32 = 3e-2;
const F16_TOLERANCE: f32 = 4e-3;

fn load(name: &str, dtype: DType) -> Policy {
    let (model, tokenizer) = match name {
        "tiny" => (name.to_string(), None),
        dir => (
            lerobot_fixtures().join(dir).to_str().unwrap().to_string(),
            Some(lerobot_fixtures().join("tokenizer.json")),
        ),
    };
    let opts = LoadOptions {
        tokenizer,
        dtype: Some(dtype),
        ..Default::default()
    };
    Policy::load(&model, &opts, &Device::Cpu).unwrap()
}

#[test]
fn half_precision_follows_f32_within_its_rounding() {
    let configs = configurations();
    let mut worst: HashMap<&str, f32> = HashMap::new();
    for model in ["tiny", "pi0", "pi05"] {
        let full = load(model, DType::F32);
        for (dtype, name, tolerance) in [
            (DType::BF16, "bf16", BF16_TOLERANCE),
            (DType::F16, "f16", F16_TOLERANCE),
        ] {
            let half = load(model, dtype);
            assert_eq!(half.metadata().dtype, name);
            for (sampler, reuse) in configs {
                let opts = InferOptions {
                    sampler,
                    reuse,
                    seed: Some(5),
                    noise: None,
                    rtc: None,
                    warm: Default::default(),
                };
                let (a, b) = (two_chunks(&full, &opts), two_chunks(&half, &opts));
                for (chunk, (f, h)) in a.iter().zip(&b).enumerate() {
                    let what = format!("{model} {name} {sampler:?} {reuse:?} chunk {chunk}");
                    let actions = relative_gap(&h.actions, &f.actions);
                    let tokens = relative_gap(&h.tokens, &f.tokens);
                    assert!(actions <= tolerance, "{what}: actions off by {actions:e}");
                    assert!(
                        tokens <= tolerance,
                        "{what}: image tokens off by {tokens:e}"
                    );
                    // The caches are in the compute dtype.
                    assert!(
                        f.cache_bytes > 0,
                        "{what}: a reuse session keeps its caches"
                    );
                    assert_eq!(
                        h.cache_bytes,
                        f.cache_bytes / 2,
                        "{what}: half-precision caches take half the bytes"
                    );
                    let w = worst.entry(name).or_default();
                    *w = w.max(actions).max(tokens);
                }
            }
        }
    }
    eprintln!("largest relative gap to f32: {worst:?}");
}

/// The LeRobot fixtures in bf16 against LeRobot's f32 outputs: image embeddings, the
/// velocity at t = 1 and the 10-step actions from the reference's noise.
#[test]
fn lerobot_fixtures_in_bf16_stay_near_lerobot() {
    for variant in ["pi0", "pi05"] {
        let policy = load(variant, DType::BF16);
        let r = lerobot_reference(variant);
        let obs = lerobot_observation(&r, "pick up the cube");
        let prepared = policy.prepare(&obs.view().unwrap()).unwrap();
        let (tokens, _) = policy
            .vit()
            .forward_full(policy.compute(), &prepared.patches, 2, None)
            .unwrap();
        let ctx = policy.action_context(&tokens, &prepared).unwrap();
        let noise = &r["noise"];
        let ours = [
            ("image_embeddings", tokens.to_dtype(DType::F32).unwrap()),
            ("velocity_t1", policy.velocity(&ctx, noise, 1.0).unwrap()),
            (
                "actions_10",
                policy
                    .sample(&ctx, noise, Sampler::Euler { steps: 10 })
                    .unwrap(),
            ),
        ];
        for (name, o) in ours {
            // The sampler's output stays f32 in every dtype.
            if name != "image_embeddings" {
                assert_eq!(o.dtype(), DType::F32, "{variant} {name}");
            }
            let gap = relative_gap(&o, &r[name]);
            println!("{variant} {name} in bf16: relative gap {gap:.2e}");
            assert!(
                gap <= BF16_TOLERANCE,
                "{variant} {name}: {gap} > {BF16_TOLERANCE}"
            );
        }
    }
}
