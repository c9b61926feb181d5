//! End-to-end tests of the policy on the seeded `tiny` preset.

use crate::model::config::ModelConfig;
use crate::model::config::Variant;
use crate::model::input::image::ImageView;
use crate::model::input::preprocess::Observation;
use crate::model::input::tokenizer::pi05_prompt;
use crate::model::input::tokenizer::PromptTokenizer;
use crate::model::layers::expert::ActionContext;
use crate::model::layers::tensors::seeded_weights;
use crate::model::policy::*;
use crate::model::reuse::ChunkKind;
use crate::model::reuse::FullReason;
use crate::model::reuse::ReuseConfig;
use crate::model::reuse::ReuseMode;
use crate::model::reuse::ReuseState;
use crate::model::sampling::sampler::Sampler;
use crate::model::sampling::schedule::MidTime;
use crate::model::test_util::max_rel_diff;
use crate::model::weights::VISION;
use candle_core::DType;
use candle_core::Device;
use candle_core::Tensor;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

pub(super) fn tiny() -> Policy {
    Policy::load("tiny", &LoadOptions::default(), &Device::Cpu).unwrap()
}

pub(super) fn frame(seed: u64, size: usize) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..size * size * 3).map(|_| rng.random()).collect()
}

/// A frame that differs from `base` in the top-left quarter only.
pub(super) fn moved(base: &[u8], size: usize, seed: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = base.to_vec();
    for y in 0..size / 2 {
        for x in 0..size / 2 {
            for c in 0..3 {
                out[(y * size + x) * 3 + c] = rng.random();
            }
        }
    }
    out
}

pub(super) fn obs<'a>(
    frames: &'a [Vec<u8>],
    size: usize,
    state: &'a [f32],
    prompt: &'a str,
) -> Observation<'a> {
    let names = ["base_0_rgb", "left_wrist_0_rgb"];
    Observation {
        images: frames
            .iter()
            .zip(names)
            .map(|(f, n)| (n, ImageView::new(size, size, f, n).unwrap()))
            .collect(),
        state,
        prompt,
    }
}

pub(super) fn euler10(reuse: Option<ReuseConfig>) -> InferOptions {
    InferOptions {
        sampler: Sampler::Euler { steps: 10 },
        reuse,
        seed: Some(7),
        noise: None,
        rtc: None,
        warm: Default::default(),
    }
}

pub(super) const STATE: [f32; 5] = [0.1, -0.2, 0.3, 0.0, 0.5];

#[test]
fn act_gives_finite_actions_reproducible_by_seed() {
    let p = tiny();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let o = obs(&frames, 32, &STATE, "pick up the cube");
    let a = p.infer(&mut ReuseState::new(), &o, &euler10(None)).unwrap();
    assert_eq!(a.actions.len(), 10 * 8);
    assert!(a.actions.iter().all(|x| x.is_finite()));
    let b = p.infer(&mut ReuseState::new(), &o, &euler10(None)).unwrap();
    assert_eq!(a.actions, b.actions);
    let c = p
        .infer(
            &mut ReuseState::new(),
            &o,
            &InferOptions {
                seed: Some(8),
                ..euler10(None)
            },
        )
        .unwrap();
    assert_ne!(a.actions, c.actions);
    assert_eq!(a.reuse.kind, ChunkKind::Full);
    assert_eq!(a.reuse.full_reason, Some(FullReason::ReuseDisabled));
    assert_eq!(a.prompt_tokens, 1 + "pick up the cube\n".len());
}

#[test]
fn rho_one_reproduces_the_full_forward_in_both_modes() {
    let p = tiny();
    let first = vec![frame(1, 32), frame(2, 32)];
    let second = vec![moved(&first[0], 32, 3), moved(&first[1], 32, 4)];
    for mode in [ReuseMode::Attention, ReuseMode::Layer] {
        let reuse = Some(ReuseConfig {
            rho: 1.0,
            mode,
            refresh_every: 2,
            ..Default::default()
        });
        let mut s = ReuseState::new();
        p.infer(&mut s, &obs(&first, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        let r = p
            .infer(&mut s, &obs(&second, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        assert_eq!(r.reuse.kind, ChunkKind::Reuse);
        assert_eq!(r.reuse.tokens_recomputed, 128);
        let full = p
            .infer(
                &mut ReuseState::new(),
                &obs(&second, 32, &STATE, "go"),
                &euler10(None),
            )
            .unwrap();
        let d = max_rel_diff(&r.image_tokens, &full.image_tokens);
        assert!(d < 1e-5, "{mode:?}: {d}");
    }
}

#[test]
fn reuse_of_an_unchanged_frame_matches_the_full_forward() {
    // Nothing moved, so the cached rows are exact whatever subset is recomputed.
    let p = tiny();
    let frames = vec![frame(1, 32), frame(2, 32)];
    for mode in [ReuseMode::Attention, ReuseMode::Layer] {
        let reuse = Some(ReuseConfig {
            rho: 0.1,
            mode,
            refresh_every: 2,
            ..Default::default()
        });
        let mut s = ReuseState::new();
        let full = p
            .infer(&mut s, &obs(&frames, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        let r = p
            .infer(&mut s, &obs(&frames, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        assert_eq!(
            r.reuse.tokens_recomputed,
            2 * 7,
            "ceil(0.1 * 64) per camera"
        );
        assert!(max_rel_diff(&r.image_tokens, &full.image_tokens) < 1e-5);
    }
}

#[test]
fn partial_reuse_stays_close_and_recomputes_changed_tokens() {
    let p = tiny();
    let first = vec![frame(1, 32), frame(2, 32)];
    let second = vec![moved(&first[0], 32, 3), first[1].clone()];
    let reuse = Some(ReuseConfig {
        rho: 0.4,
        mode: ReuseMode::Layer,
        refresh_every: 2,
        ..Default::default()
    });
    let mut s = ReuseState::new();
    let cached = p
        .infer(&mut s, &obs(&first, 32, &STATE, "go"), &euler10(reuse))
        .unwrap();
    let r = p
        .infer(&mut s, &obs(&second, 32, &STATE, "go"), &euler10(reuse))
        .unwrap();
    assert_eq!(r.reuse.tokens_recomputed, 2 * 26);
    let full = p
        .infer(
            &mut ReuseState::new(),
            &obs(&second, 32, &STATE, "go"),
            &euler10(None),
        )
        .unwrap();
    // In `layer` mode a token that is not recomputed keeps its cached output bit for bit,
    // so the tokens that differ from the first chunk's are exactly the recomputed ones:
    // 26 per camera, and on the first camera they include the 16 patches of the changed
    // quarter (an 8 x 8 grid of 4-pixel patches; the quarter is rows and columns 0..4).
    let rows = |t: &Tensor| t.flatten_to(0).unwrap().to_vec2::<f32>().unwrap();
    let (before, after) = (rows(&cached.image_tokens), rows(&r.image_tokens));
    let per_camera = before.len() / 2;
    let changed: Vec<Vec<usize>> = (0..2)
        .map(|cam| {
            (0..per_camera)
                .filter(|&i| before[cam * per_camera + i] != after[cam * per_camera + i])
                .collect()
        })
        .collect();
    assert_eq!(changed[0].len(), 26, "camera 0 recomputed {:?}", changed[0]);
    assert!(
        changed[1].len() <= 26,
        "camera 1 recomputed {:?}",
        changed[1]
    );
    for y in 0..4 {
        for x in 0..4 {
            assert!(
                changed[0].contains(&(y * 8 + x)),
                "changed patch ({y}, {x}) was reused"
            );
        }
    }
    // Against the full computation on the new frames, reuse is much closer than the
    // stale tokens of the first chunk (what skipping the ViT would give): it differs
    // only through the recomputed tokens' attention context.
    let l2 = |a: &Tensor, b: &Tensor| {
        let d = (a - b).unwrap().sqr().unwrap().sum_all().unwrap();
        d.to_scalar::<f32>().unwrap().sqrt()
    };
    let (reuse_err, stale_err) = (
        l2(&r.image_tokens, &full.image_tokens),
        l2(&cached.image_tokens, &full.image_tokens),
    );
    assert!(
        reuse_err < 0.5 * stale_err,
        "{reuse_err} vs stale {stale_err}"
    );
    let stale = p
        .infer(&mut s, &obs(&second, 32, &STATE, "go"), &euler10(reuse))
        .unwrap();
    assert_eq!(stale.reuse.kind, ChunkKind::Full);
}

#[test]
fn chunks_alternate_and_changes_force_a_full_chunk() {
    let p = tiny();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let reuse = Some(ReuseConfig::default());
    let mut s = ReuseState::new();
    let kinds: Vec<(ChunkKind, u64)> = (0..4)
        .map(|_| {
            let r = p
                .infer(&mut s, &obs(&frames, 32, &STATE, "go"), &euler10(reuse))
                .unwrap();
            (r.reuse.kind, r.chunk_index)
        })
        .collect();
    use ChunkKind::{Full, Reuse};
    assert_eq!(kinds, vec![(Full, 0), (Reuse, 1), (Full, 2), (Reuse, 3)]);
    assert!(s.size_bytes() > 0);

    let reason = |s: &mut ReuseState, o: &Observation| {
        let r = p.infer(s, o, &euler10(reuse)).unwrap();
        (r.reuse.kind, r.reuse.full_reason)
    };
    // Prompt change.
    assert_eq!(
        reason(&mut s, &obs(&frames, 32, &STATE, "stop")),
        (Full, Some(FullReason::PromptChanged))
    );
    assert_eq!(reason(&mut s, &obs(&frames, 32, &STATE, "stop")).0, Reuse);
    // Camera set change: the wrist camera goes missing (masked).
    let one = vec![frames[0].clone()];
    let r = p
        .infer(&mut s, &obs(&one, 32, &STATE, "stop"), &euler10(reuse))
        .unwrap();
    assert_eq!(r.reuse.full_reason, Some(FullReason::CamerasChanged));
    assert_eq!(r.reuse.tokens_total, 64);
    assert_eq!(reason(&mut s, &obs(&one, 32, &STATE, "stop")).0, Reuse);
    // Image size change (resized with padding to 32 x 32).
    let big = vec![frame(5, 48)];
    assert_eq!(
        reason(&mut s, &obs(&big, 48, &STATE, "stop")),
        (Full, Some(FullReason::ImageSizeChanged))
    );
    // Mode change.
    let other = Some(ReuseConfig {
        mode: ReuseMode::Layer,
        ..ReuseConfig::default()
    });
    let r = p
        .infer(&mut s, &obs(&big, 48, &STATE, "stop"), &euler10(other))
        .unwrap();
    assert_eq!(r.reuse.full_reason, Some(FullReason::ModeChanged));
}

#[test]
fn reuse_state_size_is_the_stored_tensors() {
    let p = tiny();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let mut s = ReuseState::new();
    p.infer(
        &mut s,
        &obs(&frames, 32, &STATE, "go"),
        &euler10(Some(ReuseConfig::default())),
    )
    .unwrap();
    // 2 layers x (K, V, attention output) x 2 cameras x 64 tokens x 32 wide x 4 bytes,
    // and the committed chunk.
    // The reuse key keeps the prompt's digest, the cameras and the image sizes.
    let committed = crate::model::test_util::tiny_committed_bytes();
    let key = crate::model::test_util::tiny_key_bytes();
    assert_eq!(s.size_bytes(), 2 * 3 * 2 * 64 * 32 * 4 + key + committed);
}

#[test]
fn saved_seeded_weights_load_to_identical_outputs() {
    let cfg = ModelConfig::preset("tiny").unwrap();
    let dir = tempfile::tempdir().unwrap();
    seeded_weights(&cfg, &Device::Cpu)
        .unwrap()
        .save(&dir.path().join("model.safetensors"))
        .unwrap();
    std::fs::write(dir.path().join("config.json"), cfg.to_json()).unwrap();
    let loaded = Policy::load(
        dir.path().to_str().unwrap(),
        &LoadOptions::default(),
        &Device::Cpu,
    )
    .unwrap();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let o = obs(&frames, 32, &STATE, "go");
    let a = tiny()
        .infer(&mut ReuseState::new(), &o, &euler10(None))
        .unwrap();
    let b = loaded
        .infer(&mut ReuseState::new(), &o, &euler10(None))
        .unwrap();
    assert_eq!(a.actions, b.actions);
}

#[test]
fn bad_weight_files_fail_naming_the_tensor() {
    let cfg = ModelConfig::preset("tiny").unwrap();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("config.json"), cfg.to_json()).unwrap();
    let mut w = seeded_weights(&cfg, &Device::Cpu).unwrap();
    let name = format!("{VISION}post_layernorm.weight");
    w.tensors_mut().insert(
        name.clone(),
        Tensor::zeros(7, DType::F32, &Device::Cpu).unwrap(),
    );
    w.save(&dir.path().join("model.safetensors")).unwrap();
    let path = dir.path().to_str().unwrap();
    let msg = Policy::load(path, &LoadOptions::default(), &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains(&name) && msg.contains("[7]") && msg.contains("[32]"),
        "{msg}"
    );
    w.tensors_mut().remove(&name);
    w.save(&dir.path().join("model.safetensors")).unwrap();
    let msg = Policy::load(path, &LoadOptions::default(), &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("missing tensor") && msg.contains(&name),
        "{msg}"
    );
    std::fs::write(
        dir.path().join("model.safetensors"),
        b"not a safetensors file",
    )
    .unwrap();
    assert!(Policy::load(path, &LoadOptions::default(), &Device::Cpu).is_err());
    let msg = Policy::load("/nonexistent/model", &LoadOptions::default(), &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("neither a preset"), "{msg}");
}

#[test]
fn bad_observations_name_the_field() {
    let p = tiny();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let err = |o: &Observation| {
        p.infer(&mut ReuseState::new(), o, &euler10(None))
            .err()
            .unwrap()
            .to_string()
    };
    let mut o = obs(&frames, 32, &STATE, "go");
    o.images[1].0 = "top_camera";
    assert!(err(&o).contains("images.top_camera"));
    let o = Observation {
        images: vec![],
        state: &STATE,
        prompt: "go",
    };
    assert!(err(&o).contains("invalid images"));
    let long = [0.0f32; 9];
    assert!(err(&obs(&frames, 32, &long, "go")).contains("invalid state"));
    let nan = [0.0, f32::NAN];
    assert!(err(&obs(&frames, 32, &nan, "go")).contains("state[1]"));
    let mut o = obs(&frames, 32, &STATE, "go");
    o.images[1].0 = "base_0_rgb";
    assert!(err(&o).contains("given twice"));
    let bad_reuse = InferOptions {
        reuse: Some(ReuseConfig {
            rho: 0.0,
            ..Default::default()
        }),
        ..euler10(None)
    };
    assert!(p
        .infer(
            &mut ReuseState::new(),
            &obs(&frames, 32, &STATE, "go"),
            &bad_reuse
        )
        .is_err());
    // Over-long prompts are truncated to the limit, and reported.
    let long_prompt = "x".repeat(100);
    let r = p
        .infer(
            &mut ReuseState::new(),
            &obs(&frames, 32, &STATE, &long_prompt),
            &euler10(None),
        )
        .unwrap();
    assert!(r.prompt_truncated && r.prompt_tokens == 32);
}

#[test]
fn attention_structure_of_prefix_and_suffix() {
    let p = tiny();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let ctx_for = |prompt: &str, state: &[f32]| {
        let prepared = p.prepare(&obs(&frames, 32, state, prompt)).unwrap();
        let tokens = p
            .vit()
            .forward_full(p.compute(), &prepared.patches, 2, None)
            .unwrap()
            .0;
        (p.action_context(&tokens, &prepared).unwrap(), prepared)
    };
    let (ctx, prepared) = ctx_for("go", &STATE);
    let prefix_len = 128 + prepared.token_ids.len();
    // pi0: the state token follows the prefix; the action tokens come after it.
    assert_eq!(ctx.kv.len(), prefix_len + 1);
    assert_eq!(ctx.first_position as usize, prefix_len + 1);

    // Bidirectional prefix: image tokens see the language tokens, so a new prompt changes
    // the image rows of layer 2's keys (layer 1's input already mixed the prompt in).
    let (other, _) = ctx_for("stop", &STATE);
    let img_k = |c: &ActionContext| c.kv.k[1].narrow(1, 0, 128).unwrap();
    assert!(max_rel_diff(&img_k(&ctx), &img_k(&other)) > 1e-4);
    // The prefix never sees the suffix: the state changes only the state token's K/V.
    let (moved_state, _) = ctx_for("go", &[0.9, 0.9]);
    let prefix_k = |c: &ActionContext| c.kv.k[1].narrow(1, 0, prefix_len).unwrap();
    assert_eq!(max_rel_diff(&prefix_k(&ctx), &prefix_k(&moved_state)), 0.0);
    let state_k = |c: &ActionContext| c.kv.k[1].narrow(1, prefix_len, 1).unwrap();
    assert!(max_rel_diff(&state_k(&ctx), &state_k(&moved_state)) > 1e-4);

    // Action tokens attend to each other: changing the last action row changes row 0's velocity.
    let x = p.noise(Some(1)).unwrap();
    let mut rows: Vec<Vec<f32>> = x.to_vec2().unwrap();
    rows[9] = vec![3.0; 8];
    let x2 = Tensor::new(rows, &Device::Cpu).unwrap();
    let v1 = p.velocity(&ctx, &x, 0.5).unwrap().get(0).unwrap();
    let v2 = p.velocity(&ctx, &x2, 0.5).unwrap().get(0).unwrap();
    assert!(max_rel_diff(&v1, &v2) > 1e-4);
    // And they see the state token.
    let v3 = p.velocity(&moved_state, &x, 0.5).unwrap().get(0).unwrap();
    assert!(max_rel_diff(&v1, &v3) > 1e-4);
}

#[test]
fn pi05_variant_runs_with_the_state_in_the_prompt() {
    let mut cfg = ModelConfig::preset("tiny").unwrap();
    cfg.variant = Variant::Pi05;
    cfg.max_prompt_tokens = 96;
    let mut w = seeded_weights(&cfg, &Device::Cpu).unwrap();
    let p = Policy::from_weights(cfg, &mut w, PromptTokenizer::Bytes, &Device::Cpu).unwrap();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let a = p
        .infer(
            &mut ReuseState::new(),
            &obs(&frames, 32, &STATE, "go"),
            &euler10(None),
        )
        .unwrap();
    assert!(a.actions.iter().all(|x| x.is_finite()));
    // The state as sent, before padding (openpi and LeRobot tokenize before they pad).
    let expected = pi05_prompt("go", &STATE);
    assert_eq!(a.prompt_tokens, 1 + expected.len());
    let other = [0.9f32; 5];
    let b = p
        .infer(
            &mut ReuseState::new(),
            &obs(&frames, 32, &other, "go"),
            &euler10(None),
        )
        .unwrap();
    assert_ne!(a.actions, b.actions);
    // The state lives in the prompt text, but the reuse key is the task: reuse still applies.
    let mut s = ReuseState::new();
    let reuse = Some(ReuseConfig::default());
    p.infer(&mut s, &obs(&frames, 32, &STATE, "go"), &euler10(reuse))
        .unwrap();
    let r = p
        .infer(&mut s, &obs(&frames, 32, &other, "go"), &euler10(reuse))
        .unwrap();
    assert_eq!(r.reuse.kind, ChunkKind::Reuse);
}

/// One seeded two-step chunk of `p` for a fixed two-frame observation.
fn two_step_chunk(p: &Policy) -> Vec<f32> {
    let frames = vec![frame(1, 32), frame(2, 32)];
    let o = obs(&frames, 32, &STATE, "go");
    let opts = InferOptions {
        sampler: Sampler::TwoStep,
        reuse: None,
        seed: Some(3),
        noise: None,
        rtc: None,
        warm: Default::default(),
    };
    p.infer(&mut ReuseState::new(), &o, &opts).unwrap().actions
}

#[test]
fn an_unfitted_adaptor_is_plain_two_step() {
    use crate::model::sampling::adaptor::Adaptor;
    let mut p = tiny();
    let plain = two_step_chunk(&p);
    p.set_adaptor(Some(
        Adaptor::new_unfitted(10, 8, 16, 0, MidTime::PAPER, &Device::Cpu).unwrap(),
    ));
    assert_eq!(
        plain,
        two_step_chunk(&p),
        "an unfitted adaptor is plain two-step"
    );
}

#[test]
fn model_directory_adaptor_is_loaded_unless_skipped() {
    use crate::model::sampling::adaptor::Adaptor;
    let cfg = ModelConfig::preset("tiny").unwrap();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("config.json"), cfg.to_json()).unwrap();
    let path = dir.path().to_str().unwrap();
    // No weights file: the directory's config gets seeded weights.
    let p = Policy::load(path, &LoadOptions::default(), &Device::Cpu).unwrap();
    assert!(p.adaptor().is_none() && p.weights_source().starts_with("seeded"));
    Adaptor::new_unfitted(10, 8, 4, 0, MidTime::PAPER, &Device::Cpu)
        .unwrap()
        .save(&dir.path().join("adaptor.safetensors"))
        .unwrap();
    assert!(Policy::load(path, &LoadOptions::default(), &Device::Cpu)
        .unwrap()
        .adaptor()
        .is_some());
    std::fs::write(dir.path().join("adaptor.safetensors"), b"corrupt").unwrap();
    assert!(Policy::load(path, &LoadOptions::default(), &Device::Cpu).is_err());
    let skip = LoadOptions {
        no_adaptor: true,
        ..Default::default()
    };
    assert!(Policy::load(path, &skip, &Device::Cpu)
        .unwrap()
        .adaptor()
        .is_none());
    let missing = LoadOptions {
        adaptor: Some(dir.path().join("nope.safetensors")),
        ..Default::default()
    };
    assert!(Policy::load(path, &missing, &Device::Cpu).is_err());
}

#[test]
fn the_two_step_mid_time_is_the_adaptors_or_the_one_asked_for() {
    use crate::model::sampling::adaptor::Adaptor;
    let cfg = ModelConfig::preset("tiny").unwrap();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("config.json"), cfg.to_json()).unwrap();
    let path = dir.path().to_str().unwrap();
    let half = MidTime::new(0.5).unwrap();
    let load = |opts: LoadOptions| Policy::load(path, &opts, &Device::Cpu);
    let two_step = two_step_chunk;

    // No adaptor: the paper's, or the one asked for, which changes the chunk.
    let paper = load(LoadOptions::default()).unwrap();
    assert_eq!(paper.two_step_mid(), MidTime::PAPER);
    let asked = LoadOptions {
        two_step_mid: Some(half),
        ..Default::default()
    };
    let at_half = load(asked.clone()).unwrap();
    assert_eq!(at_half.two_step_mid(), half);
    assert_eq!(at_half.metadata().two_step_mid_time, 0.5);
    assert_ne!(two_step(&paper), two_step(&at_half));

    // An adaptor fitted at 0.5 brings its mid time; asking for another is refused naming
    // both, asking for its own is fine, and without the adaptor the asked one holds.
    Adaptor::new_unfitted(10, 8, 4, 0, half, &Device::Cpu)
        .unwrap()
        .save(&dir.path().join("adaptor.safetensors"))
        .unwrap();
    let fitted = load(LoadOptions::default()).unwrap();
    assert_eq!(fitted.two_step_mid(), half);
    // An unfitted adaptor is plain two-step at its own mid time.
    assert_eq!(two_step(&fitted), two_step(&at_half));
    assert_eq!(load(asked).unwrap().two_step_mid(), half);
    let other = LoadOptions {
        two_step_mid: Some(MidTime::PAPER),
        ..Default::default()
    };
    let e = load(other.clone()).err().unwrap().to_string();
    assert!(e.contains("mid time 0.5") && e.contains("0.3"), "{e}");
    let plain = LoadOptions {
        no_adaptor: true,
        ..other
    };
    assert_eq!(load(plain).unwrap().two_step_mid(), MidTime::PAPER);
}

#[test]
fn policy_is_shared_across_threads_and_sessions_move_between_them() {
    fn shared<T: Send + Sync>() {}
    fn movable<T: Send>() {}
    shared::<Policy>();
    movable::<ReuseState>();
}

#[test]
fn a_given_noise_wins_over_the_seed_and_must_have_the_noise_shape() {
    let p = tiny();
    assert_eq!(p.noise_shape(), [10, 8]);
    let frames = vec![frame(1, 32), frame(2, 32)];
    let o = obs(&frames, 32, &STATE, "pick up the cube");
    let seeded = p.infer(&mut ReuseState::new(), &o, &euler10(None)).unwrap();
    let seven: Vec<f32> = p
        .noise(Some(7))
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let given = |noise: &[f32], seed| InferOptions {
        seed: Some(seed),
        noise: Some(noise.into()),
        ..euler10(None)
    };
    let act = |opts: &InferOptions| p.infer(&mut ReuseState::new(), &o, opts);
    // Seed 7's noise under seed 8 is seed 7's chunk, bit for bit.
    assert_eq!(act(&given(&seven, 8)).unwrap().actions, seeded.actions);
    let negated: Vec<f32> = seven.iter().map(|v| -v).collect();
    assert_ne!(act(&given(&negated, 7)).unwrap().actions, seeded.actions);

    let refused = |noise: &[f32]| {
        let mut session = ReuseState::new();
        let err = p.infer(&mut session, &o, &given(noise, 7)).err().unwrap();
        assert_eq!(session.chunks(), 0, "refused before any stage ran");
        err.to_string()
    };
    let e = refused(&seven[..79]);
    assert!(
        e.starts_with("invalid noise: expected 10 x 8 = 80 values") && e.ends_with("got 79"),
        "{e}"
    );
    assert!(refused(&[]).ends_with("got 0"));
    let mut nan = seven.clone();
    nan[13] = f32::NAN;
    let e = refused(&nan);
    assert!(e.contains("value 13 (row 1, column 5) is NaN"), "{e}");
}
