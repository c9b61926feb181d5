//! The paper's form of RTC guidance, a vector-Jacobian product through the action
//! expert: the differentiable route's forward against the normal one, its gradient
//! against finite differences, one guided step, whole chunks, and (ignored, a
//! measurement) the two forms compared.

use crate::model::config::ModelConfig;
use crate::model::config::Variant;
use crate::model::input::image::ImageView;
use crate::model::input::preprocess::Observation;
use crate::model::input::tokenizer::PromptTokenizer;
use crate::model::kernels::autodiff::Traced;
use crate::model::kernels::path::Compute;
use crate::model::layers::expert::ActionContext;
use crate::model::layers::tensors::seeded_weights;
use crate::model::policy::rtc_tests::{counts, opts, prefix_l2};
use crate::model::policy::tests::{frame, moved, tiny};
use crate::model::policy::*;
use crate::model::reuse::ReuseState;
use crate::model::sampling::rtc;
use crate::model::sampling::rtc::Committed;
use crate::model::sampling::rtc::Guide;
use crate::model::sampling::rtc::Resolution;
use crate::model::sampling::rtc::{GuidanceMode, RtcOptions, RtcStatus};
use crate::model::sampling::sampler::Sampler;
use crate::model::test_util::max_rel_diff;
use candle_core::DType;
use candle_core::Device;
use candle_core::Tensor;
use std::path::PathBuf;
use std::time::Instant;

fn tiny_pi05() -> Policy {
    let mut cfg = ModelConfig::preset("tiny").unwrap();
    cfg.variant = Variant::Pi05;
    cfg.max_prompt_tokens = 96;
    let mut w = seeded_weights(&cfg, &Device::Cpu).unwrap();
    Policy::from_weights(cfg, &mut w, PromptTokenizer::Bytes, &Device::Cpu).unwrap()
}

/// The LeRobot pi0 / pi0.5 test directories (real layouts and normalisation, seeded
/// small weights).
fn lerobot(dir: &str) -> Policy {
    let fixtures = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot");
    let opts = LoadOptions {
        tokenizer: Some(fixtures.join("tokenizer.json")),
        ..Default::default()
    };
    Policy::load(fixtures.join(dir).to_str().unwrap(), &opts, &Device::Cpu).unwrap()
}

fn models() -> Vec<(&'static str, Policy)> {
    vec![
        ("tiny", tiny()),
        ("tiny pi0.5", tiny_pi05()),
        ("lerobot pi0", lerobot("pi0")),
        ("lerobot pi0.5", lerobot("pi05")),
    ]
}

/// Frames seeded by `seed` for every camera of `p`; the state and prompt are fixed.
fn frames(p: &Policy, seed: u64) -> Vec<Vec<u8>> {
    let size = p.metadata().image_size;
    (0..p.metadata().cameras.len() as u64)
        .map(|c| frame(seed * 7 + c, size))
        .collect()
}

fn observation<'a>(p: &'a Policy, frames: &'a [Vec<u8>], state: &'a [f32]) -> Observation<'a> {
    let meta = p.metadata();
    let size = meta.image_size;
    let names = p.config().cameras.iter().map(String::as_str);
    Observation {
        images: frames
            .iter()
            .zip(names)
            .map(|(f, n)| (n, ImageView::new(size, size, f, n).unwrap()))
            .collect(),
        state,
        prompt: "pick up the cube",
    }
}

fn context(p: &Policy) -> ActionContext {
    let f = frames(p, 1);
    let state = vec![0.1; p.state_dim()];
    let prepared = p.prepare(&observation(p, &f, &state)).unwrap();
    let tokens = p
        .vit()
        .forward_full(p.compute(), &prepared.patches, prepared.cameras.len(), None)
        .unwrap()
        .0;
    p.action_context(&tokens, &prepared).unwrap()
}

fn dot(a: &Tensor, b: &Tensor) -> f64 {
    (a * b)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64
}

/// A fixed [H, D] tensor (no random state).
fn fixed(p: &Policy, phase: f32) -> Tensor {
    let (h, d) = (p.config().action_horizon, p.config().action_dim);
    let v: Vec<f32> = (0..h * d)
        .map(|i| (i as f32 * 0.37 + phase).sin())
        .collect();
    Tensor::from_vec(v, (h, d), &Device::Cpu).unwrap()
}

#[test]
fn the_differentiable_route_computes_the_normal_forward() {
    for (name, p) in models() {
        let ctx = context(&p);
        let x = p.noise(Some(3)).unwrap();
        for t in [1.0, 0.3] {
            let normal = p.velocity(&ctx, &x, t).unwrap();
            let traced = Traced::run(&x, |c, x| p.velocity_on(c, &ctx, x, t)).unwrap();
            let gap = max_rel_diff(&traced.value(), &normal);
            assert!(gap < 1e-5, "{name} t = {t}: relative gap {gap}");
            // The graph reaches the input.
            let g = traced.vjp(&fixed(&p, 0.5)).unwrap();
            let size = g
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(size.is_finite() && size > 0.0, "{name}: gradient {size}");
        }
    }
}

#[test]
fn every_stage_on_the_differentiable_route_matches_the_normal_path() {
    // The ViT's LayerNorms and the prefix too: a whole policy on the traced route, then a
    // whole sample, against the same weights on the fast kernels in the same process.
    let p = tiny();
    let opts = LoadOptions {
        compute: Compute::Traced,
        ..Default::default()
    };
    let traced = Policy::load("tiny", &opts, &Device::Cpu).unwrap();
    let f = frames(&p, 2);
    let state = vec![0.2; p.state_dim()];
    let o = observation(&p, &f, &state);
    let run = |p: &Policy| {
        let prepared = p.prepare(&o).unwrap();
        let tokens = p
            .vit()
            .forward_full(p.compute(), &prepared.patches, prepared.cameras.len(), None)
            .unwrap()
            .0;
        let ctx = p.action_context(&tokens, &prepared).unwrap();
        let noise = p.noise(Some(4)).unwrap();
        (tokens, p.sample(&ctx, &noise, Sampler::TwoStep).unwrap())
    };
    let (tokens, actions) = run(&p);
    let (tracked_tokens, tracked_actions) = run(&traced);
    for (what, a, b) in [
        ("image tokens", &tracked_tokens, &tokens),
        ("actions", &tracked_actions, &actions),
    ] {
        let gap = max_rel_diff(a, b);
        assert!(gap < 1e-5, "{what}: relative gap {gap}");
        assert!(
            gap > 0.0,
            "{what}: the traced route should take other kernels"
        );
    }
}

#[test]
fn the_vjp_matches_central_differences() {
    // <(∂v/∂x)ᵀ u, z> = <u, ∂v/∂x z> ≈ <u, (v(x + h z) - v(x - h z)) / 2h>.
    for (name, p) in models() {
        let ctx = context(&p);
        let x = p.noise(Some(5)).unwrap();
        let (u, z) = (fixed(&p, 0.1), fixed(&p, 2.0));
        for t in [1.0, 0.5] {
            let traced = Traced::run(&x, |c, x| p.velocity_on(c, &ctx, x, t)).unwrap();
            let analytic = dot(&traced.vjp(&u).unwrap(), &z);
            let h = 1e-2;
            let at = |s: f64| {
                p.velocity(&ctx, &(&x + (&z * s).unwrap()).unwrap(), t)
                    .unwrap()
            };
            let numeric = dot(&u, &((at(h) - at(-h)).unwrap() / (2.0 * h)).unwrap());
            let gap = (analytic - numeric).abs() / numeric.abs().max(1e-3);
            eprintln!("{name} t = {t}: vjp {analytic:.5}, differences {numeric:.5}");
            assert!(gap < 1e-2, "{name} t = {t}: {analytic} vs {numeric}");
        }
    }
}

/// A committed chunk of `p` (model units, the preset's own) from seed 1, and a plan of
/// e = 2, d = 3, s = 5 against it.
fn committed_and_plan(p: &Policy, ctx: &ActionContext) -> (Committed, rtc::Plan) {
    let (h, d) = (p.config().action_horizon, p.config().action_dim);
    let chunk = p
        .sample(
            ctx,
            &p.noise(Some(1)).unwrap(),
            Sampler::Euler { steps: 10 },
        )
        .unwrap();
    let model: Vec<f32> = chunk.flatten_all().unwrap().to_vec1().unwrap();
    let c = Committed {
        robot: model.clone(),
        robot_dim: d,
        model,
        model_dim: d,
        horizon: h,
        prompt: "go".into(),
        sent_at: Instant::now(),
    };
    let Resolution::Plan(plan) =
        rtc::resolve(&counts(2, 3, true), Some(&c), "go", h, Instant::now()).unwrap()
    else {
        panic!("cold")
    };
    (c, plan)
}

#[test]
fn one_guided_step_brings_the_clean_estimate_closer_to_the_committed_chunk() {
    // From points of the unguided path, one Euler step with each form against one
    // without guidance: ||W ⊙ (Y - x̂)|| after the step, x̂ = x' - t' v(x', t').
    for (name, p) in [("tiny", tiny()), ("tiny pi0.5", tiny_pi05())] {
        let ctx = context(&p);
        let (c, plan) = committed_and_plan(&p, &ctx);
        let h = c.horizon;
        let target = Tensor::from_vec(
            c.model[2 * c.model_dim..].to_vec(),
            (h - 2, c.model_dim),
            &Device::Cpu,
        )
        .unwrap()
        .pad_with_zeros(0, 0, 2)
        .unwrap();
        let w = Tensor::from_vec(plan.weights.clone(), (h, 1), &Device::Cpu).unwrap();
        let error = |x: &Tensor, t: f32| {
            let clean = (x - (p.velocity(&ctx, x, t).unwrap() * t as f64).unwrap()).unwrap();
            let e = (&target - clean).unwrap().broadcast_mul(&w).unwrap();
            dot(&e, &e).sqrt()
        };
        // (t, step): Euler-10's first and sixth steps, two-step's first.
        for (t, step) in [(1.0f32, 0.1f32), (0.5, 0.1), (1.0, 0.7)] {
            let noise = p.noise(Some(2)).unwrap();
            let x = if t < 1.0 {
                // The unguided path's point at t.
                let n = ((1.0 - t) / step).round() as usize;
                let mut x = noise.clone();
                let mut s = 1.0f32;
                for _ in 0..n {
                    x = (&x - (p.velocity(&ctx, &x, s).unwrap() * step as f64).unwrap()).unwrap();
                    s -= step;
                }
                x
            } else {
                noise
            };
            let after = |mode: Option<GuidanceMode>| {
                let v = match mode {
                    None => p.velocity(&ctx, &x, t).unwrap(),
                    Some(m) => Guide::new(&plan, &c, 5.0, &Device::Cpu)
                        .unwrap()
                        .with_mode(m)
                        .guided(&x, t, step, p.compute(), |c, x| {
                            p.velocity_on(c, &ctx, x, t)
                        })
                        .unwrap(),
                };
                error(&(&x - (v * step as f64).unwrap()).unwrap(), t - step)
            };
            let plain = after(None);
            let constant = after(Some(GuidanceMode::Constant));
            let vjp = after(Some(GuidanceMode::Vjp));
            eprintln!(
                "{name} t = {t} step {step}: ||W (Y - x̂)|| unguided {plain:.4}, constant \
                 {constant:.4}, vjp {vjp:.4}"
            );
            assert!(vjp < plain, "{name} t = {t}: vjp {vjp} vs unguided {plain}");
            assert!(
                constant < plain,
                "{name} t = {t}: constant {constant} vs {plain}"
            );
        }
    }
}

/// One chunk committed on a frame stream of `seed`, then the next one on a moved frame,
/// guided in `mode` (None: measured only): (committed, next).
fn next_chunk(
    p: &Policy,
    sampler: Sampler,
    seed: u64,
    (e, d): (usize, usize),
    mode: Option<GuidanceMode>,
) -> (Vec<f32>, InferOutput) {
    let size = p.metadata().image_size;
    let first = frames(p, seed);
    let mut next = first.clone();
    next[0] = moved(&first[0], size, seed + 1000);
    let state = vec![0.1; p.state_dim()];
    let mut s = ReuseState::new();
    let committed = p
        .infer(
            &mut s,
            &observation(p, &first, &state),
            &opts(sampler, seed, None),
        )
        .unwrap()
        .actions;
    let rtc = RtcOptions {
        executed: Some(e),
        delay: Some(d),
        guidance: mode.is_some(),
        mode: mode.unwrap_or_default(),
        ..RtcOptions::default()
    };
    let out = p
        .infer(
            &mut s,
            &observation(p, &next, &state),
            &opts(sampler, seed + 500, Some(rtc)),
        )
        .unwrap();
    (committed, out)
}

/// In bf16 the differentiable route keeps the dtype rule (norms and softmax in f32, the
/// sampler's state f32), and its guidance still pulls the prefix in.
#[test]
fn vjp_guidance_runs_in_half_precision() {
    let opts = LoadOptions {
        dtype: Some(DType::BF16),
        ..Default::default()
    };
    let p = Policy::load("tiny", &opts, &Device::Cpu).unwrap();
    let dim = p.config().action_dim;
    let (e, d) = (2, 3);
    let sampler = Sampler::Euler { steps: 10 };
    let (committed, off) = next_chunk(&p, sampler, 3, (e, d), None);
    let (_, vjp) = next_chunk(&p, sampler, 3, (e, d), Some(GuidanceMode::Vjp));
    assert_eq!(vjp.rtc.unwrap().status, RtcStatus::Guided);
    let near = prefix_l2(&vjp.actions, &committed, e, d, dim);
    let far = prefix_l2(&off.actions, &committed, e, d, dim);
    assert!(near < 0.1 * far, "bf16: {near} vs {far}");
}

#[test]
fn vjp_guided_chunks_follow_the_committed_chunk() {
    let p = tiny();
    let dim = p.config().action_dim;
    for sampler in [Sampler::Euler { steps: 10 }, Sampler::TwoStep] {
        let (e, d) = (2, 3);
        let (committed, off) = next_chunk(&p, sampler, 3, (e, d), None);
        let (_, vjp) = next_chunk(&p, sampler, 3, (e, d), Some(GuidanceMode::Vjp));
        let f = vjp.rtc.unwrap();
        assert_eq!(f.status, RtcStatus::Guided);
        let near = prefix_l2(&vjp.actions, &committed, e, d, dim);
        let far = prefix_l2(&off.actions, &committed, e, d, dim);
        let (jv, jo) = (
            f.boundary_jump.unwrap(),
            off.rtc.unwrap().boundary_jump.unwrap(),
        );
        eprintln!("{sampler:?}: prefix L2 vjp {near:.4} off {far:.4}; jump {jv:.4} vs {jo:.4}");
        assert!(
            far > 0.5,
            "{sampler:?}: the unguided chunk should differ: {far}"
        );
        // Two-step's first step spans 0.7 of the time, far for a linearisation: the
        // Jacobian's correction then lands short of the constant form's.
        let bound = match sampler {
            Sampler::TwoStep => 0.3,
            _ => 0.1,
        };
        assert!(near < bound * far, "{sampler:?}: {near} vs {far}");
        assert!(jv < bound * jo, "{sampler:?}: jump {jv} vs {jo}");
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Mean L2 over actions i < d between `new` and `committed[e + i]`.
fn prefix_mean_l2(new: &[f32], committed: &[f32], e: usize, d: usize, dim: usize) -> f64 {
    (0..d)
        .map(|i| prefix_l2(&new[i * dim..], &committed[i * dim..], e, 1, dim) as f64)
        .sum::<f64>()
        / d as f64
}

/// RTC's two forms of guidance against unguided sampling on seeded `tiny` and `small`,
/// over `VLA_RTC_COMPARE_OBSERVATIONS` (default 24) seeded observations, each a chunk
/// committed on one frame and the next on a moved frame (a measurement, not a check):
/// `cargo test --release --lib rtc_guidance_forms -- --ignored --nocapture`.
#[test]
#[ignore]
fn rtc_guidance_forms_compared() {
    let n: u64 = std::env::var("VLA_RTC_COMPARE_OBSERVATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(24);
    let presets = std::env::var("VLA_RTC_COMPARE_PRESETS").unwrap_or("tiny,small".into());
    let modes = [
        ("unguided", None),
        ("constant", Some(GuidanceMode::Constant)),
        ("vjp", Some(GuidanceMode::Vjp)),
    ];
    println!(
        "| preset | sampler | guidance | prefix L2 | jump p50 | jump mean | Act ms | \
         vs unguided | vs constant | sampling ms |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let mut notes = vec![];
    for preset in presets.split(',') {
        let p = Policy::load(preset, &LoadOptions::default(), &Device::Cpu).unwrap();
        let h = p.config().action_horizon;
        let dim = p.config().action_dim;
        // tiny as the policy tests run it; small: a fifth of the chunk executed, d = 5.
        let (e, d) = if h >= 50 { (h / 5, 5) } else { (2, 3) };
        // One velocity evaluation: the fast forward, the differentiable one, its backward.
        let ctx = context(&p);
        let x = p.noise(Some(9)).unwrap();
        let time = |f: &mut dyn FnMut()| {
            f();
            median(
                (0..15)
                    .map(|_| {
                        let t = Instant::now();
                        f();
                        t.elapsed().as_secs_f64() * 1e3
                    })
                    .collect(),
            )
        };
        let fast = time(&mut || drop(p.velocity(&ctx, &x, 0.5).unwrap()));
        let tracked =
            time(&mut || drop(Traced::run(&x, |c, x| p.velocity_on(c, &ctx, x, 0.5)).unwrap()));
        let traced = Traced::run(&x, |c, x| p.velocity_on(c, &ctx, x, 0.5)).unwrap();
        let u = fixed(&p, 0.3);
        let backward = time(&mut || drop(traced.vjp(&u).unwrap()));
        notes.push(format!(
            "{preset}: one velocity evaluation {fast:.2} ms; differentiable forward \
             {tracked:.2} ms + backward {backward:.2} ms"
        ));
        for sampler in [Sampler::TwoStep, Sampler::Euler { steps: 10 }] {
            next_chunk(&p, sampler, 0, (e, d), Some(GuidanceMode::Vjp)); // warm-up
                                                                         // Per mode: prefix L2, jumps, Act ms, sampling-stage ms.
            let mut rows = vec![(vec![], vec![], vec![], vec![]); modes.len()];
            // Interleaved, so the machine's load drifts over all three alike.
            for seed in 1..=n {
                for (row, (_, mode)) in rows.iter_mut().zip(modes) {
                    let (committed, out) = next_chunk(&p, sampler, seed, (e, d), mode);
                    let f = out.rtc.unwrap();
                    row.0
                        .push(prefix_mean_l2(&out.actions, &committed, e, d, dim));
                    row.1.push(f.boundary_jump.unwrap() as f64);
                    row.2.push(out.timings.total.as_secs_f64() * 1e3);
                    row.3.push(out.timings.action.as_secs_f64() * 1e3);
                }
            }
            let act: Vec<f64> = rows.iter().map(|r| median(r.2.clone())).collect();
            for (i, ((name, _), r)) in modes.iter().zip(&rows).enumerate() {
                let vs = |base: f64| {
                    format!(
                        "{:+.2} ms ({:+.1}%)",
                        act[i] - base,
                        100.0 * (act[i] - base) / base
                    )
                };
                println!(
                    "| {preset} | {sampler:?} | {name} | {:.4} | {:.4} | {:.4} | {:.2} | {} | {} | {:.2} |",
                    mean(&r.0),
                    median(r.1.clone()),
                    mean(&r.1),
                    act[i],
                    vs(act[0]),
                    vs(act[1]),
                    median(r.3.clone()),
                );
            }
        }
    }
    println!(
        "({n} observations per row; e = H / 5 and d = 5 on small, e = 2 and d = 3 on tiny; \
         prefix L2: mean over the first d actions of the L2 to the committed chunk; Act and \
         sampling ms: medians)"
    );
    for n in notes {
        println!("{n}");
    }
}
