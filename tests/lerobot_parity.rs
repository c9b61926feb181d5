//! Numerical parity with LeRobot's PyTorch pi0 and pi0.5, from the fixtures that
//! tests/reference/make_fixtures.py writes with LeRobot 0.6.1: its weights under its own
//! names, loaded by the normal loader, must give its image embeddings, prefix K/V, velocity
//! and 10-step actions.
//!
//! Tolerance: max |ours - reference| <= 1e-4 x max |reference| per output. Both sides
//! are f32; the observed gaps are about 1e-6 relative for single passes and 3e-5 for the
//! 10-step actions (summation order and the tanh-GELU / exp approximations), so 1e-4
//! leaves margin while a corrupted weight lands orders of magnitude above it.

use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::PathBuf;
use vla_serve::model::tokenizer::PromptTokenizer;
use vla_serve::model::weights::Weights;
use vla_serve::model::{ImageView, ModelConfig, Observation, Policy, Sampler};

const TOLERANCE: f32 = 1e-4;

fn fixture(variant: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(variant)
}

/// (output, max abs difference, reference scale) for every reference output.
fn compare(policy: &Policy, r: &HashMap<String, Tensor>) -> Vec<(String, f32, f32)> {
    let rgb = |k: &str| -> Vec<u8> { r[k].flatten_all().unwrap().to_vec1().unwrap() };
    let (img0, img1) = (rgb("image_0"), rgb("image_1"));
    let state: Vec<f32> = r["state"].to_vec1().unwrap();
    let obs = Observation {
        images: vec![
            (
                "base_0_rgb",
                ImageView::new(32, 32, &img0, "image_0").unwrap(),
            ),
            (
                "left_wrist_0_rgb",
                ImageView::new(32, 32, &img1, "image_1").unwrap(),
            ),
        ],
        state: &state,
        prompt: "pick up the cube",
    };
    let mut prepared = policy.prepare(&obs).unwrap();
    // The model is compared on the reference's token ids (its tokenizer is not ours).
    let ids: Vec<i64> = r["token_ids"].to_vec1().unwrap();
    prepared.token_ids = ids.iter().map(|&i| i as u32).collect();
    let (tokens, _) = policy
        .vit()
        .forward_full(&prepared.patches, 2, None)
        .unwrap();
    let ctx = policy.action_context(&tokens, &prepared).unwrap();
    let prefix = r["prefix_k_first"].dim(1).unwrap();
    // Our cache holds the pi0 state token after the prefix; compare the prefix rows.
    let kv = |t: &Tensor| t.narrow(1, 0, prefix).unwrap();
    let noise = &r["noise"];
    let ours = [
        ("image_embeddings", tokens.clone()),
        ("prefix_k_first", kv(&ctx.kv.k[0])),
        ("prefix_v_first", kv(&ctx.kv.v[0])),
        ("prefix_k_last", kv(ctx.kv.k.last().unwrap())),
        ("prefix_v_last", kv(ctx.kv.v.last().unwrap())),
        ("velocity_t1", policy.velocity(&ctx, noise, 1.0).unwrap()),
        (
            "actions_10",
            policy
                .sample(&ctx, noise, Sampler::Euler { steps: 10 })
                .unwrap(),
        ),
    ];
    let max = |t: Tensor| {
        t.abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    ours.into_iter()
        .map(|(name, o)| {
            let reference = &r[name];
            assert_eq!(o.dims(), reference.dims(), "{name}");
            (
                name.to_string(),
                max((&o - reference).unwrap()),
                max(reference.clone()),
            )
        })
        .collect()
}

fn reference(variant: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture(variant).join("reference.safetensors"), &Device::Cpu)
        .unwrap()
}

fn check(variant: &str) {
    let policy = Policy::load(
        fixture(variant).to_str().unwrap(),
        &Default::default(),
        &Device::Cpu,
    )
    .unwrap();
    for (name, diff, scale) in compare(&policy, &reference(variant)) {
        println!("{variant} {name}: max abs diff {diff:.2e} of scale {scale:.3}");
        assert!(
            diff <= TOLERANCE * scale,
            "{variant} {name}: {diff} > {TOLERANCE} x {scale}"
        );
    }
}

#[test]
fn pi0_matches_lerobot() {
    check("pi0");
}

#[test]
fn pi05_matches_lerobot() {
    check("pi05");
}

#[test]
fn a_corrupted_weight_breaks_parity() {
    let dir = fixture("pi0");
    let cfg = ModelConfig::from_json_file(&dir.join("config.json")).unwrap();
    let mut w = Weights::from_safetensors(&dir.join("model.safetensors"), &Device::Cpu).unwrap();
    let name = "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.down_proj.weight";
    let t = w
        .tensors_mut()
        .get_mut(name)
        .expect("the tensor exists under its stripped name");
    // One element off by 0.05 (the weights are of order 0.2).
    let mut v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
    v[7] += 0.05;
    *t = Tensor::from_vec(v, t.dims(), &Device::Cpu).unwrap();
    let policy = Policy::from_weights(cfg, &w, PromptTokenizer::Bytes, &Device::Cpu).unwrap();
    let broken: Vec<_> = compare(&policy, &reference("pi0"))
        .into_iter()
        .filter(|(_, diff, scale)| *diff > TOLERANCE * scale)
        .map(|(name, ..)| name)
        .collect();
    assert!(broken.contains(&"actions_10".to_string()), "{broken:?}");
    assert!(broken.contains(&"prefix_k_last".to_string()), "{broken:?}");
    assert!(
        !broken.contains(&"image_embeddings".to_string()),
        "the ViT does not read that weight"
    );
}
