//! Numerical parity with LeRobot 0.6.1's PyTorch SmolVLA, from the policy directory that
//! tests/reference/make_smolvla_fixtures.py writes with LeRobot's own `save_pretrained`
//! (`SmolVLAPolicy` built offline at small dimensions: grouped-query attention, a 2 x 2
//! pixel shuffle, 3 of 4 text layers kept, the expert cross-attending every other layer).
//! The directory is loaded as it is, by the normal loader, and must reproduce LeRobot's
//! whole inference path on a raw observation (two frames of other sizes than the model's,
//! a state in robot units, a task): the token ids, the normalised state, the image
//! embeddings after the connector, the prefix K/V (the state token last), the velocity,
//! the 10-step actions and the final actions in robot units.
//!
//! Tolerance as for pi0 (tests/lerobot_parity.rs): max |ours - reference| <= 1e-4 x
//! max |reference| per output, on both kernel routes.

mod common;

use candle_core::{Device, Tensor};
use common::model::{max_abs, vec1};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use vla_serve::model::kernels::Compute;
use vla_serve::model::{
    ImageView, InferOptions, LoadOptions, Observation, Policy, ReuseState, Sampler, Variant,
};

const TOLERANCE: f32 = 1e-4;

fn fixture() -> PathBuf {
    common::model::lerobot_fixtures().join("smolvla")
}

fn reference() -> HashMap<String, Tensor> {
    common::model::lerobot_reference("smolvla")
}

fn prompt(dir: &Path) -> String {
    let path = dir.join("reference.safetensors");
    let bytes = std::fs::read(path).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    meta.metadata().as_ref().unwrap()["prompt"].clone()
}

fn load_on(dir: &Path, compute: Compute) -> Policy {
    let opts = LoadOptions {
        compute,
        ..Default::default()
    };
    Policy::load(dir.to_str().unwrap(), &opts, &Device::Cpu).unwrap()
}

/// The raw frames and state the reference was computed from, under the cameras' short
/// names (`image.<camera>`).
struct Raw {
    frames: Vec<(String, usize, usize, Vec<u8>)>,
    state: Vec<f32>,
}

fn raw(r: &HashMap<String, Tensor>) -> Raw {
    let mut frames: Vec<_> = r
        .iter()
        .filter_map(|(k, t)| {
            let cam = k.strip_prefix("image.")?;
            let (h, w, _) = t.dims3().unwrap();
            Some((
                cam.to_string(),
                h,
                w,
                t.flatten_all().unwrap().to_vec1::<u8>().unwrap(),
            ))
        })
        .collect();
    frames.sort();
    Raw {
        frames,
        state: vec1(&r["state_raw"]),
    }
}

fn observation<'a>(raw: &'a Raw, prompt: &'a str) -> Observation<'a> {
    Observation {
        images: raw
            .frames
            .iter()
            .map(|(cam, h, w, data)| (cam.as_str(), ImageView::new(*h, *w, data, cam).unwrap()))
            .collect(),
        state: &raw.state,
        prompt,
    }
}

/// (output, max abs difference, reference scale) for every reference output.
fn compare(policy: &Policy, dir: &Path, r: &HashMap<String, Tensor>) -> Vec<(String, f32, f32)> {
    let (raw, prompt) = (raw(r), prompt(dir));
    let prepared = policy.prepare(&observation(&raw, &prompt)).unwrap();
    let ids: Vec<i64> = r["token_ids"].to_vec1().unwrap();
    let ids: Vec<u32> = ids.iter().map(|&i| i as u32).collect();
    assert_eq!(prepared.token_ids, ids, "the tokenizer gives LeRobot's ids");

    let dev = Device::Cpu;
    let (tokens, _) = policy
        .vit()
        .forward_full(policy.compute(), &prepared.patches, raw.frames.len(), None)
        .unwrap();
    let ctx = policy.action_context(&tokens, &prepared).unwrap();
    let noise = &r["noise"];
    let horizon = noise.dim(0).unwrap();
    let actions = policy
        .sample(&ctx, noise, Sampler::Euler { steps: 10 })
        .unwrap();
    let io = policy
        .robot_io()
        .expect("a LeRobot directory has robot I/O");
    let robot = io.robot_actions(&vec1(&actions), actions.dim(1).unwrap());
    // The reference's image embeddings in the model's camera order.
    let images: Vec<&Tensor> = policy
        .config()
        .cameras
        .iter()
        .map(|c| &r[&format!("image_emb.{}", c.trim_start_matches("observation.images."))])
        .collect();
    let images = Tensor::cat(&images, 0).unwrap();
    let ours = [
        (
            "state",
            Tensor::new(prepared.state.as_slice(), &dev).unwrap(),
        ),
        ("image_emb", tokens.clone()),
        // The first and last layers attend jointly (layer 0 always; the fixture's last is
        // layer 2): their context is the VLM's own K/V. smolvla_base's last (15)
        // cross-attends: its context is projected, so only layer 0 is compared there.
        ("prefix_k.first", ctx.kv.k[0].clone()),
        ("prefix_v.first", ctx.kv.v[0].clone()),
        ("prefix_k.last", ctx.kv.k.last().unwrap().clone()),
        ("prefix_v.last", ctx.kv.v.last().unwrap().clone()),
        ("velocity_t1", policy.velocity(&ctx, noise, 1.0).unwrap()),
        ("actions_model", actions),
        (
            "actions",
            Tensor::from_vec(robot, (horizon, io.action_dim), &dev).unwrap(),
        ),
    ];
    let last_joint = policy.config().vlm.depth % 2 == 1;
    ours.into_iter()
        .filter(|(name, _)| last_joint || !name.ends_with(".last"))
        .map(|(name, o)| {
            let reference = match name {
                "image_emb" => &images,
                _ => &r[name],
            };
            assert_eq!(o.dims(), reference.dims(), "{name}");
            let diff = max_abs(&(&o - reference).unwrap());
            (name.to_string(), diff, max_abs(reference))
        })
        .collect()
}

fn check(dir: &Path, routes: &[Compute]) {
    let r =
        candle_core::safetensors::load(dir.join("reference.safetensors"), &Device::Cpu).unwrap();
    for &route in routes {
        let policy = load_on(dir, route);
        for (name, diff, scale) in compare(&policy, dir, &r) {
            println!("smolvla {route:?} {name}: max abs diff {diff:.2e} of scale {scale:.3}");
            assert!(
                diff <= TOLERANCE * scale,
                "smolvla {route:?} {name}: {diff} > {TOLERANCE} x {scale}"
            );
        }
    }
}

#[test]
fn smolvla_matches_lerobot() {
    check(&fixture(), &[Compute::default(), Compute::Generic]);
}

/// LeRobot's other `attention_mode`, `self_attn`: every expert layer attends to the prefix
/// and the action tokens together (no cross-attention layer), on the same small dimensions.
#[test]
fn smolvla_with_self_attention_matches_lerobot() {
    let dir = common::model::lerobot_fixtures().join("smolvla-self");
    check(&dir, &[Compute::default(), Compute::Generic]);
}

/// The same at smolvla_base's dimensions, from the directory
/// `make_smolvla_fixtures.py --dims base --out DIR` writes (0.9 GB, not shipped):
/// `VLA_SMOLVLA_BASE=DIR cargo test --release --test smolvla_parity -- --ignored --nocapture`.
#[test]
#[ignore = "needs the smolvla_base-sized directory in VLA_SMOLVLA_BASE"]
fn smolvla_matches_lerobot_at_smolvla_base_dimensions() {
    let dir = std::env::var("VLA_SMOLVLA_BASE").expect("VLA_SMOLVLA_BASE names the directory");
    check(Path::new(&dir), &[Compute::default()]);
}

/// A whole Act from the same noise gives LeRobot's chunk in robot units, and the policy
/// says what it is.
#[test]
fn an_act_from_lerobot_s_noise_gives_lerobot_s_actions() {
    let r = reference();
    let policy = load_on(&fixture(), Compute::default());
    let m = policy.metadata();
    assert_eq!(m.variant, Variant::SmolVla);
    assert_eq!(
        m.cameras,
        ["observation.images.top", "observation.images.wrist"]
    );
    assert_eq!((m.state_dim, m.action_dim), (5, 6));
    assert_eq!((m.action_horizon, m.action_steps), (10, 5));
    let (raw, prompt) = (raw(&r), prompt(&fixture()));
    let opts = InferOptions {
        sampler: Sampler::Euler { steps: 10 },
        noise: Some(vec1(&r["noise"]).into()),
        ..Default::default()
    };
    let out = policy
        .infer(
            &mut ReuseState::default(),
            &observation(&raw, &prompt),
            &opts,
        )
        .unwrap();
    let want = vec1(&r["actions"]);
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    let diff = out
        .actions
        .iter()
        .zip(&want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(diff <= TOLERANCE * scale, "{diff} > {TOLERANCE} x {scale}");
}

/// A VLM config whose heads do not fit the weights is refused naming the tensor, before
/// anything is built.
#[test]
fn heads_that_do_not_fit_the_weights_are_refused_naming_the_tensor() {
    let tmp = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixture()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), tmp.path().join(entry.file_name())).unwrap();
    }
    let path = tmp.path().join("vlm_config.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    json["text_config"]["num_attention_heads"] = 8.into();
    std::fs::write(&path, json.to_string()).unwrap();
    let refusal = || {
        Policy::load(
            tmp.path().to_str().unwrap(),
            &LoadOptions::default(),
            &Device::Cpu,
        )
        .err()
        .expect("refused")
        .to_string()
    };
    let err = refusal();
    assert!(
        err.contains("self_attn.q_proj.weight") && err.contains("[128, 64]"),
        "{err}"
    );

    // Without the VLM's config, and naming a VLM it does not know, it says what to do.
    std::fs::remove_file(&path).unwrap();
    let cfg = tmp.path().join("config.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
    json["vlm_model_name"] = "someone/another-vlm".into();
    std::fs::write(&cfg, json.to_string()).unwrap();
    let err = refusal();
    assert!(err.contains("vlm_config.json"), "{err}");
}
