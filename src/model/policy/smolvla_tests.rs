//! SmolVLA end to end on the seeded `smolvla-tiny` preset: the Act, both accelerations,
//! the two-step sampler, and the split layers against the whole-layer path. (Parity with
//! LeRobot is tests/smolvla_parity.rs.)

use crate::model::config::ModelConfig;
use crate::model::input::image::ImageView;
use crate::model::input::tokenizer::PromptTokenizer;
use crate::model::policy::tests::{frame, moved};
use crate::model::policy::*;
use crate::model::reuse::{ChunkKind, ReuseConfig, ReuseMode, ReuseState};
use crate::model::test_util::max_rel_diff;
use candle_core::Device;

const STATE: [f32; 6] = [0.3, -0.2, 0.1, 0.5, -0.4, 0.2];

fn smolvla() -> Policy {
    let cfg = ModelConfig::preset("smolvla-tiny").unwrap();
    let mut w = crate::model::layers::tensors::seeded_weights(&cfg, &Device::Cpu).unwrap();
    Policy::from_weights(cfg, &mut w, PromptTokenizer::Bytes, &Device::Cpu).unwrap()
}

fn obs<'a>(frames: &'a [Vec<u8>], state: &'a [f32], prompt: &'a str) -> Observation<'a> {
    Observation {
        images: frames
            .iter()
            .zip(["top", "wrist"])
            .map(|(f, n)| (n, ImageView::new(32, 32, f, n).unwrap()))
            .collect(),
        state,
        prompt,
    }
}

fn opts(reuse: Option<ReuseConfig>, sampler: Sampler) -> InferOptions {
    InferOptions {
        sampler,
        reuse,
        seed: Some(7),
        ..Default::default()
    }
}

fn rel_l2(a: &[f32], b: &[f32]) -> f32 {
    let num: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    let den: f32 = b.iter().map(|y| y * y).sum();
    (num / den).sqrt()
}

#[test]
fn an_act_gives_a_chunk_that_depends_on_images_state_and_prompt() {
    let p = smolvla();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let euler = Sampler::Euler { steps: 10 };
    let act = |frames: &[Vec<u8>], state: &[f32], prompt: &str| {
        p.infer(
            &mut ReuseState::new(),
            &obs(frames, state, prompt),
            &opts(None, euler),
        )
        .unwrap()
    };
    let a = act(&frames, &STATE, "pick up the cube");
    assert_eq!((a.horizon, a.action_dim), (10, 8));
    assert!(a.actions.iter().all(|x| x.is_finite()));
    // 16 prefix tokens a camera after the 2 x 2 pixel shuffle of 64 patches.
    assert_eq!(a.image_tokens.dims(), [32, 64]);
    assert_eq!(a.actions, act(&frames, &STATE, "pick up the cube").actions);
    let other_state = [0.0f32; 6];
    let other_frames = vec![frame(3, 32), frame(2, 32)];
    for b in [
        act(&frames, &other_state, "pick up the cube"),
        act(&other_frames, &STATE, "pick up the cube"),
        act(&frames, &STATE, "put it down"),
    ] {
        assert!(rel_l2(&b.actions, &a.actions) > 1e-4);
    }
    // One camera alone is served (the other masked out, as LeRobot leaves it out).
    let one = p
        .infer(
            &mut ReuseState::new(),
            &obs(&frames[..1], &STATE, "go"),
            &opts(None, euler),
        )
        .unwrap();
    assert_eq!(one.image_tokens.dims(), [16, 64]);
}

/// The image and language tokens do not attend to the state token, so reusing their K/V
/// at rho 1 under a new state is exactly the full prefix; at rho 0.4 only the prefix
/// tokens a recomputed patch is part of are recomputed.
#[test]
fn both_accelerations_run_on_smolvla() {
    let p = smolvla();
    let first = vec![frame(1, 32), frame(2, 32)];
    let second = vec![moved(&first[0], 32, 3), moved(&first[1], 32, 4)];
    let euler = Sampler::Euler { steps: 10 };
    for mode in [ReuseMode::Attention, ReuseMode::Layer] {
        let reuse = |rho| {
            Some(ReuseConfig {
                rho,
                mode,
                llm: true,
                ..Default::default()
            })
        };
        let mut s = ReuseState::new();
        p.infer(&mut s, &obs(&first, &STATE, "go"), &opts(reuse(1.0), euler))
            .unwrap();
        let new_state = [0.1f32, 0.1, -0.3, 0.2, 0.0, 0.4];
        let o = obs(&second, &new_state, "go");
        let r = p.infer(&mut s, &o, &opts(reuse(1.0), euler)).unwrap();
        assert_eq!(r.reuse.kind, ChunkKind::Reuse);
        let full = p
            .infer(&mut ReuseState::new(), &o, &opts(None, euler))
            .unwrap();
        let d = rel_l2(&r.actions, &full.actions);
        assert!(d < 1e-5, "{mode:?}: rho 1 reuse is the full chunk: {d}");

        let mut s = ReuseState::new();
        p.infer(&mut s, &obs(&first, &STATE, "go"), &opts(reuse(0.4), euler))
            .unwrap();
        let r = p.infer(&mut s, &o, &opts(reuse(0.4), euler)).unwrap();
        assert_eq!(r.reuse.kind, ChunkKind::Reuse);
        // 26 of 64 patches a camera recomputed; the prefix tokens they reach.
        assert_eq!((r.reuse.tokens_recomputed, r.reuse.tokens_total), (52, 128));
        let lang = r.prompt_tokens;
        let images = r.reuse.prefix_tokens_recomputed - lang;
        assert!(images > 0 && images <= 32, "{images} of 32 image tokens");
        assert_eq!(r.reuse.prefix_tokens_total, 32 + lang);
        let e = rel_l2(&r.actions, &full.actions);
        assert!(e > 0.0 && e < 0.5, "{mode:?}: reuse error {e}");
    }
}

#[test]
fn two_step_sampling_runs_and_ten_steps_converge() {
    let p = smolvla();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let o = obs(&frames, &STATE, "go");
    let run = |sampler| {
        p.infer(&mut ReuseState::new(), &o, &opts(None, sampler))
            .unwrap()
            .actions
    };
    let (ten, forty, two) = (
        run(Sampler::Euler { steps: 10 }),
        run(Sampler::Euler { steps: 40 }),
        run(Sampler::TwoStep),
    );
    assert!(two.iter().all(|x| x.is_finite()));
    assert!(rel_l2(&ten, &forty) < rel_l2(&two, &forty) + 1e-6);
}

/// The action expert's layers split over two threads (the fast path for a few tokens)
/// give the whole-layer path's velocity, causal mask and cross-attention included.
#[test]
fn split_layers_match_the_whole_layer_path() {
    let p = smolvla();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let prepared = p.prepare(&obs(&frames, &STATE, "go")).unwrap();
    let x = candle_core::Tensor::randn(0f32, 1.0, (10, 8), &Device::Cpu).unwrap();
    let pool = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
    };
    let run = |threads: usize| {
        pool(threads).install(|| {
            let (tokens, _) = p
                .vit()
                .forward_full(p.compute(), &prepared.patches, 2, None)
                .unwrap();
            let ctx = p.action_context(&tokens, &prepared).unwrap();
            p.velocity(&ctx, &x, 0.6).unwrap()
        })
    };
    let d = max_rel_diff(&run(2), &run(1));
    assert!(d < 1e-5, "{d}");
}

/// Real-time chunking on SmolVLA, both guidance modes (the vector-Jacobian product
/// differentiates through the causal, cross-attending expert): the guided chunk's prefix
/// holds to the committed chunk, the unguided one does not.
#[test]
fn rtc_guidance_holds_the_prefix_to_the_committed_chunk() {
    use crate::model::policy::rtc_tests::{counts, prefix_l2};
    use crate::model::sampling::rtc::{GuidanceMode, RtcStatus};
    let p = smolvla();
    let first = vec![frame(1, 32), frame(2, 32)];
    let next = vec![moved(&first[0], 32, 9), first[1].clone()];
    let (e, d) = (2, 3);
    for mode in [GuidanceMode::Constant, GuidanceMode::Vjp] {
        let chunk = |guidance| {
            let mut s = ReuseState::new();
            let euler = Sampler::Euler { steps: 10 };
            let c = p
                .infer(&mut s, &obs(&first, &STATE, "go"), &opts(None, euler))
                .unwrap();
            let mut rtc = counts(e, d, guidance);
            rtc.mode = mode;
            let o = InferOptions {
                seed: Some(2),
                rtc: Some(rtc),
                ..opts(None, euler)
            };
            (
                c.actions,
                p.infer(&mut s, &obs(&next, &STATE, "go"), &o).unwrap(),
            )
        };
        let (committed, guided) = chunk(true);
        let (_, off) = chunk(false);
        assert_eq!(guided.rtc.unwrap().status, RtcStatus::Guided);
        let near = prefix_l2(&guided.actions, &committed, e, d, 8);
        let far = prefix_l2(&off.actions, &committed, e, d, 8);
        assert!(
            near < 0.2 * far,
            "{mode:?}: prefix L2 {near} vs unguided {far}"
        );
    }
}
