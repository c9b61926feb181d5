//! Numerical parity with LeRobot's PyTorch pi0 and pi0.5, from the policy directories
//! that tests/reference/make_fixtures.py writes with LeRobot 0.6.1's own
//! `save_pretrained`. Each directory is loaded as it is, by the normal loader, and must
//! reproduce LeRobot's whole inference path on a raw observation: the normalised state,
//! the token ids, image embeddings, prefix K/V, velocity, 10-step actions and the final
//! actions in robot units.
//!
//! Tolerance: max |ours - reference| <= 1e-4 x max |reference| per output. Both sides
//! are f32; the observed gaps are about 1e-6 relative for single passes and 3e-5 for the
//! 10-step actions (summation order and the tanh-GELU / exp approximations), so 1e-4
//! leaves margin while a corrupted weight lands orders of magnitude above it.
//!
//! The parity and resize checks run on both kernel routes, the fast CPU kernels and
//! candle's generic ops (the code a GPU runs), each a policy of its own.

mod common;

use candle_core::{Device, Tensor};
use common::model::{lerobot_fixtures, lerobot_observation, lerobot_reference, max_abs, vec1};
use std::collections::HashMap;
use std::path::Path;
use vla_serve::model::kernels::Compute;
use vla_serve::model::{
    ImageView, InferOptions, LoadOptions, Observation, Policy, ReuseState, Sampler,
};

const TOLERANCE: f32 = 1e-4;
const PROMPT: &str = "pick up the cube";

/// Both kernel routes a policy can be loaded on.
fn routes() -> [Compute; 2] {
    [Compute::default(), Compute::Generic]
}

fn load(dir: &Path) -> Policy {
    load_on(dir, Compute::default())
}

fn load_on(dir: &Path, compute: Compute) -> Policy {
    let opts = LoadOptions {
        tokenizer: Some(lerobot_fixtures().join("tokenizer.json")),
        compute,
        ..Default::default()
    };
    Policy::load(dir.to_str().unwrap(), &opts, &Device::Cpu).unwrap()
}

/// (output, max abs difference, reference scale) for every reference output.
fn compare(policy: &Policy, r: &HashMap<String, Tensor>) -> Vec<(String, f32, f32)> {
    let prepared = policy
        .prepare(&lerobot_observation(r, PROMPT).view().unwrap())
        .unwrap();
    let ids: Vec<i64> = r["token_ids"].to_vec1().unwrap();
    let ids: Vec<u32> = ids.iter().map(|&i| i as u32).collect();
    assert_eq!(prepared.token_ids, ids, "the tokenizer gives LeRobot's ids");

    let dev = Device::Cpu;
    let (tokens, _) = policy
        .vit()
        .forward_full(policy.compute(), &prepared.patches, 2, None)
        .unwrap();
    let ctx = policy.action_context(&tokens, &prepared).unwrap();
    let rows = r["prefix_k_first"].dim(1).unwrap();
    // Our cache holds pi0's state token after the prefix; compare the prefix rows.
    let kv = |t: &Tensor| t.narrow(1, 0, rows).unwrap();
    let noise = &r["noise"];
    let actions = policy
        .sample(&ctx, noise, Sampler::Euler { steps: 10 })
        .unwrap();
    let io = policy
        .robot_io()
        .expect("a LeRobot directory has robot I/O");
    let robot = io.robot_actions(&vec1(&actions), actions.dim(1).unwrap());
    let state_dim = io.state_dim;
    let ours = [
        (
            "state_normalized",
            Tensor::new(&prepared.state[..state_dim], &dev).unwrap(),
        ),
        ("image_embeddings", tokens.clone()),
        ("prefix_k_first", kv(&ctx.kv.k[0])),
        ("prefix_v_first", kv(&ctx.kv.v[0])),
        ("prefix_k_last", kv(ctx.kv.k.last().unwrap())),
        ("prefix_v_last", kv(ctx.kv.v.last().unwrap())),
        ("velocity_t1", policy.velocity(&ctx, noise, 1.0).unwrap()),
        ("actions_10", actions),
        (
            "actions_robot",
            Tensor::from_vec(robot, (10, io.action_dim), &dev).unwrap(),
        ),
    ];
    ours.into_iter()
        .map(|(name, o)| {
            let reference = &r[name];
            assert_eq!(o.dims(), reference.dims(), "{name}");
            let diff = max_abs(&(&o - reference).unwrap());
            (name.to_string(), diff, max_abs(reference))
        })
        .collect()
}

fn check(variant: &str) {
    let reference = lerobot_reference(variant);
    for route in routes() {
        let policy = load_on(&lerobot_fixtures().join(variant), route);
        for (name, diff, scale) in compare(&policy, &reference) {
            println!("{variant} {route:?} {name}: max abs diff {diff:.2e} of scale {scale:.3}");
            assert!(
                diff <= TOLERANCE * scale,
                "{variant} {route:?} {name}: {diff} > {TOLERANCE} x {scale}"
            );
        }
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

/// Frames not at the model's resolution go through LeRobot's resize-with-pad (bilinear
/// without antialiasing, sizes rounded down), not openpi's.
fn resized_frames_match(variant: &str, route: Compute) {
    let policy = load_on(&lerobot_fixtures().join(variant), route);
    let r = lerobot_reference(variant);
    let rgb = |k: &str| -> (usize, usize, Vec<u8>) {
        let (h, w, _) = r[k].dims3().unwrap();
        (h, w, r[k].flatten_all().unwrap().to_vec1().unwrap())
    };
    let ((h0, w0, img0), (h1, w1, img1)) = (rgb("image_odd_0"), rgb("image_odd_1"));
    let state = vec1(&r["state_raw"]);
    let obs = Observation {
        images: vec![
            ("top", ImageView::new(h0, w0, &img0, "a").unwrap()),
            ("wrist", ImageView::new(h1, w1, &img1, "b").unwrap()),
        ],
        state: &state,
        prompt: PROMPT,
    };
    let prepared = policy.prepare(&obs).unwrap();
    let (tokens, _) = policy
        .vit()
        .forward_full(policy.compute(), &prepared.patches, 2, None)
        .unwrap();
    let reference = &r["image_embeddings_resized"];
    let (diff, scale) = (max_abs(&(&tokens - reference).unwrap()), max_abs(reference));
    println!("{variant} {route:?} resized frames: max abs diff {diff:.2e} of scale {scale:.3}");
    assert!(diff <= TOLERANCE * scale, "{diff} > {TOLERANCE} x {scale}");
}

#[test]
fn frames_of_other_sizes_are_resized_as_lerobot_does() {
    for route in routes() {
        resized_frames_match("pi0", route);
        resized_frames_match("pi05", route);
    }
}

#[test]
fn the_directory_is_read_as_lerobot_wrote_it() {
    let policy = load(&lerobot_fixtures().join("pi0"));
    let m = policy.metadata();
    assert_eq!(
        m.cameras,
        ["observation.images.top", "observation.images.wrist"]
    );
    // Robot units: observation.state has 6 values, action 7 (the model pads to 8).
    assert_eq!((m.state_dim, m.action_dim), (6, 7));
    assert_eq!((m.action_horizon, m.action_steps), (10, 5));
    assert_eq!(m.max_prompt_tokens, 48);
    // The fixture's reference outputs are not part of a LeRobot policy: reported.
    assert!(
        policy
            .load_notes()
            .iter()
            .any(|n| n.contains("reference.safetensors")),
        "{:?}",
        policy.load_notes()
    );
}

#[test]
fn act_returns_actions_in_robot_units() {
    let policy = load(&lerobot_fixtures().join("pi05"));
    let r = lerobot_reference("pi05");
    let rgb = |k: &str| -> Vec<u8> { r[k].flatten_all().unwrap().to_vec1().unwrap() };
    let (img0, img1) = (rgb("image_0"), rgb("image_1"));
    let state = vec1(&r["state_raw"]);
    let obs = Observation {
        images: vec![
            (
                "observation.images.top",
                ImageView::new(32, 32, &img0, "a").unwrap(),
            ),
            ("wrist", ImageView::new(32, 32, &img1, "b").unwrap()),
        ],
        state: &state,
        prompt: PROMPT,
    };
    let opts = InferOptions {
        sampler: Sampler::Euler { steps: 10 },
        reuse: None,
        seed: Some(9),
        noise: None,
        rtc: None,
        warm: Default::default(),
    };
    let out = policy.infer(&mut ReuseState::new(), &obs, &opts).unwrap();
    assert_eq!((out.horizon, out.action_dim), (10, 7));
    // The same chunk by hand: model actions from the same noise, trimmed, un-normalised.
    let prepared = policy.prepare(&obs).unwrap();
    let (tokens, _) = policy
        .vit()
        .forward_full(policy.compute(), &prepared.patches, 2, None)
        .unwrap();
    let ctx = policy.action_context(&tokens, &prepared).unwrap();
    let model = policy
        .sample(
            &ctx,
            &policy.noise(Some(9)).unwrap(),
            Sampler::Euler { steps: 10 },
        )
        .unwrap();
    let io = policy.robot_io().unwrap();
    let expected = io.robot_actions(&vec1(&model), 8);
    let gap = out
        .actions
        .iter()
        .zip(&expected)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(gap < 1e-5, "{gap}");
    // Un-normalisation moved them off the model's scale.
    assert_ne!(out.actions[..7], vec1(&model)[..7]);

    let short = [0.0f32; 5];
    let bad = Observation {
        state: &short,
        ..obs
    };
    let err = policy
        .infer(&mut ReuseState::new(), &bad, &opts)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("state") && err.contains("observation.state has 6"),
        "{err}"
    );
}

#[test]
fn a_corrupted_weight_breaks_parity() {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(lerobot_fixtures().join("pi0")).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
    }
    let weights = dir.path().join("model.safetensors");
    let mut w = candle_core::safetensors::load(&weights, &Device::Cpu).unwrap();
    let name =
        "model.paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.down_proj.weight";
    let t = w.get_mut(name).expect("LeRobot's name for the tensor");
    // One element off by 0.05 (the weights are of order 0.2).
    let mut v = vec1(t);
    v[7] += 0.05;
    *t = Tensor::from_vec(v, t.dims(), &Device::Cpu).unwrap();
    candle_core::safetensors::save(&w, &weights).unwrap();

    let policy = load(dir.path());
    let broken: Vec<_> = compare(&policy, &lerobot_reference("pi0"))
        .into_iter()
        .filter(|(_, diff, scale)| *diff > TOLERANCE * scale)
        .map(|(name, ..)| name)
        .collect();
    assert!(broken.contains(&"actions_robot".to_string()), "{broken:?}");
    assert!(broken.contains(&"prefix_k_last".to_string()), "{broken:?}");
    assert!(
        !broken.contains(&"image_embeddings".to_string()),
        "the ViT does not read that weight"
    );
}
