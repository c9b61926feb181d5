//! Real-time chunking end to end on the seeded `tiny` preset (horizon 10, 8 actions).

use crate::model::input::image::ImageView;
use crate::model::input::preprocess::Observation;
use crate::model::policy::tests::{frame, moved, obs, tiny, STATE};
use crate::model::policy::*;
use crate::model::reuse::ReuseState;
use crate::model::sampling::adaptor::Adaptor;
use crate::model::sampling::rtc;
use crate::model::sampling::rtc::Committed;
use crate::model::sampling::rtc::RtcOptions;
use crate::model::sampling::rtc::{ColdReason, Guide, Resolution, RtcStatus};
use crate::model::sampling::sampler::two_step;
use crate::model::sampling::sampler::Sampler;
use crate::model::sampling::schedule::MidTime;
use candle_core::DType;
use candle_core::Device;
use candle_core::Tensor;

const H: usize = 10;
const DIM: usize = 8;

pub(super) fn opts(sampler: Sampler, seed: u64, rtc: Option<RtcOptions>) -> InferOptions {
    InferOptions {
        sampler,
        reuse: None,
        seed: Some(seed),
        noise: None,
        rtc,
        warm: Default::default(),
    }
}

pub(super) fn counts(executed: usize, delay: usize, guidance: bool) -> RtcOptions {
    RtcOptions {
        executed: Some(executed),
        delay: Some(delay),
        horizon: Some(5),
        guidance,
        ..RtcOptions::default()
    }
}

/// Largest L2 over actions i < d between the new chunk and the committed chunk at the
/// same time (committed[e + i]), both [H, dim].
pub(super) fn prefix_l2(new: &[f32], committed: &[f32], e: usize, d: usize, dim: usize) -> f32 {
    (0..d)
        .map(|i| {
            let a = &new[i * dim..(i + 1) * dim];
            let b = &committed[(e + i) * dim..(e + i + 1) * dim];
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f32>()
                .sqrt()
        })
        .fold(0.0, f32::max)
}

/// Commits a chunk of seed 1 on one frame, then asks for the next on a moved frame with
/// another seed: (committed actions, guided output, unguided output).
fn two_chunks(sampler: Sampler, e: usize, d: usize) -> (Vec<f32>, InferOutput, InferOutput) {
    let p = tiny();
    let first = vec![frame(1, 32), frame(2, 32)];
    let next = vec![moved(&first[0], 32, 9), first[1].clone()];
    let chunk = |guidance| {
        let mut s = ReuseState::new();
        let c = p
            .infer(
                &mut s,
                &obs(&first, 32, &STATE, "go"),
                &opts(sampler, 1, None),
            )
            .unwrap();
        let o = obs(&next, 32, &STATE, "go");
        let out = p
            .infer(&mut s, &o, &opts(sampler, 2, Some(counts(e, d, guidance))))
            .unwrap();
        (c.actions, out)
    };
    let (committed, guided) = chunk(true);
    let (_, off) = chunk(false);
    (committed, guided, off)
}

#[test]
fn guidance_holds_the_prefix_to_the_committed_chunk_and_shrinks_the_jump() {
    for sampler in [Sampler::Euler { steps: 10 }, Sampler::TwoStep] {
        let (e, d) = (2, 3);
        let (committed, guided, off) = two_chunks(sampler, e, d);
        let g = guided.rtc.unwrap();
        let o = off.rtc.unwrap();
        assert_eq!(
            (g.status, o.status),
            (RtcStatus::Guided, RtcStatus::Measured)
        );
        assert_eq!((g.executed, g.delay, g.horizon), (e, d, 5));
        let near = prefix_l2(&guided.actions, &committed, e, d, DIM);
        let far = prefix_l2(&off.actions, &committed, e, d, DIM);
        let (jg, jo) = (g.boundary_jump.unwrap(), o.boundary_jump.unwrap());
        eprintln!("{sampler:?}: prefix L2 guided {near:.4} off {far:.4}; jump {jg:.4} vs {jo:.4}");
        // Each action of the seeded model is about unit scale; RTC off starts elsewhere.
        assert!(
            far > 0.5,
            "{sampler:?}: the unguided chunk should differ: {far}"
        );
        assert!(near < 0.25, "{sampler:?}: prefix L2 {near}");
        assert!(near < 0.1 * far, "{sampler:?}: {near} vs {far}");
        assert!(jg < 0.1 * jo, "{sampler:?}: jump {jg} vs {jo}");
        // The jump reported is at the arrival: new[d - 1] against committed[e + d - 1].
        let at = (d - 1) * DIM;
        let want = prefix_l2(&off.actions[at..], &committed[at..], e, 1, DIM);
        assert!((jo - want).abs() < 1e-5, "{jo} vs {want}");
    }
}

/// An adaptor with a large, known correction: plain alpha and beta and a bias of `shift` on
/// every action value (a fitted adaptor's corrections on `tiny` are about 0.1).
fn shifting_adaptor(shift: f32) -> Adaptor {
    use crate::model::sampling::adaptor::AdaptorWeights;
    let (hidden, m) = (4, 2 * DIM + H * DIM);
    let bias: Vec<f32> = (0..m)
        .map(|k| if k < 2 * DIM { 0.0 } else { shift })
        .collect();
    let dev = Device::Cpu;
    let weights = AdaptorWeights {
        fc1_weight: Tensor::ones((hidden, H * DIM), DType::F32, &dev).unwrap(),
        fc1_bias: Tensor::zeros(hidden, DType::F32, &dev).unwrap(),
        fc2_weight: Tensor::zeros((m, hidden), DType::F32, &dev).unwrap(),
        fc2_bias: Tensor::from_vec(bias, m, &dev).unwrap(),
    };
    Adaptor::from_weights(H, DIM, weights, 1.0, MidTime::PAPER).unwrap()
}

fn rows(t: &Tensor) -> Vec<Vec<f32>> {
    t.to_vec2::<f32>().unwrap()
}

/// With an adaptor loaded, a guided two-step chunk keeps plain two-step's first d actions
/// (W = 1 there: their distance to the committed actions is at most plain two-step's, in fact
/// equal) and from the execution horizon on (W = 0) is the adaptor's unfaded output exactly;
/// in between the correction is scaled by 1 - W. Unguided chunks (no RTC, or RTC with
/// guidance off) are the adaptor's combination bit for bit, as before the fade.
#[test]
fn guided_two_step_fades_the_adaptors_correction_over_the_prefix() {
    let (e, d, shift) = (2, 3, 1.0);
    let mut p = tiny();
    p.set_adaptor(Some(shifting_adaptor(shift)));
    let first = vec![frame(1, 32), frame(2, 32)];
    let next = vec![moved(&first[0], 32, 9), first[1].clone()];
    let o = obs(&next, 32, &STATE, "go");
    // The committed chunk is 10-step Euler's, which the adaptor does not touch.
    let mut s = ReuseState::new();
    let euler = opts(Sampler::Euler { steps: 10 }, 1, None);
    let committed = p
        .infer(&mut s, &obs(&first, 32, &STATE, "go"), &euler)
        .unwrap()
        .actions;
    let c = s.committed().unwrap().clone();
    let served = |rtc| {
        let mut s = ReuseState::new();
        let again = p.infer(&mut s, &obs(&first, 32, &STATE, "go"), &euler);
        assert_eq!(again.unwrap().actions, committed);
        p.infer(&mut s, &o, &opts(Sampler::TwoStep, 2, rtc))
            .unwrap()
            .actions
    };

    // The same chunk through the sampler's parts: the context, the guide and the noise.
    let prepared = p.prepare(&o).unwrap();
    let (tokens, _) = p
        .vit()
        .forward_full(p.compute(), &prepared.patches, prepared.cameras.len(), None)
        .unwrap();
    let ctx = p.action_context(&tokens, &prepared).unwrap();
    let noise = p.noise(Some(2)).unwrap();
    let Resolution::Plan(plan) = rtc::resolve(
        &counts(e, d, true),
        Some(&c),
        "go",
        H,
        std::time::Instant::now(),
    )
    .unwrap() else {
        panic!("cold")
    };
    let end = plan.weights.iter().position(|&w| w == 0.0).unwrap();
    assert_eq!((plan.horizon, end), (5, 5));
    let guide = Guide::new(&plan, &c, rtc::DEFAULT_MAX_GUIDANCE, &Device::Cpu).unwrap();
    let field = || p.velocity_field(&ctx, Sampler::TwoStep, Some(&guide));
    let plain = two_step(&noise, MidTime::PAPER, None, None, field()).unwrap();
    let unfaded = rows(
        &two_step(&noise, MidTime::PAPER, p.adaptor(), None, field())
            .unwrap()
            .x,
    );
    let faded = p
        .sample_guided(&ctx, &noise, Sampler::TwoStep, Some(&guide))
        .unwrap();
    let guided = served(Some(counts(e, d, true)));
    assert_eq!(
        guided,
        faded.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        "Act serves the faded chunk"
    );
    let (faded, plain_rows) = (rows(&faded), rows(&plain.x));
    for i in 0..H {
        let w = plan.weights[i];
        if i < d {
            assert_eq!(faded[i], plain_rows[i], "action {i}: plain two-step's");
        } else if i >= end {
            assert_eq!(faded[i], unfaded[i], "action {i}: the adaptor's own");
        } else {
            for j in 0..DIM {
                let want = plain_rows[i][j] + (1.0 - w) * shift;
                assert!((faded[i][j] - want).abs() < 1e-5, "action {i}: W = {w}");
            }
        }
    }
    let flat = |r: &[Vec<f32>]| r.concat();
    let near = prefix_l2(&guided, &committed, e, d, DIM);
    let reference = prefix_l2(&flat(&plain_rows), &committed, e, d, DIM);
    let undone = prefix_l2(&flat(&unfaded), &committed, e, d, DIM);
    eprintln!("prefix L2: faded {near:.4}, plain two-step {reference:.4}, unfaded {undone:.4}");
    assert!(near <= reference, "{near} vs plain two-step's {reference}");
    assert!(near < 0.25, "{near}");
    assert!(
        undone > 2.0,
        "the unfaded correction moves the prefix: {undone}"
    );

    // Unguided: the adaptor's combination of the unguided trace, as before the fade.
    let trace = two_step(
        &noise,
        MidTime::PAPER,
        None,
        None,
        p.velocity_field(&ctx, Sampler::TwoStep, None),
    )
    .unwrap();
    let before = p
        .adaptor()
        .unwrap()
        .coefficients(&trace.v0)
        .unwrap()
        .combine(&noise, &trace.v0, &trace.v_mid)
        .unwrap();
    let before = before.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(served(None), before);
    assert_eq!(served(Some(counts(e, d, false))), before);
}

#[test]
fn cold_chunks_and_bad_overlaps_get_clear_answers() {
    let p = tiny();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let go = obs(&frames, 32, &STATE, "go");
    let euler = Sampler::Euler { steps: 4 };
    let mut s = ReuseState::new();
    let rtc = Some(counts(1, 2, true));
    // No committed chunk yet: a cold chunk, reported as such, and then committed.
    let out = p.infer(&mut s, &go, &opts(euler, 1, rtc)).unwrap();
    let f = out.rtc.unwrap();
    assert_eq!(
        (f.status, f.cold_reason),
        (RtcStatus::Cold, Some(ColdReason::NoCommittedChunk))
    );
    assert_eq!(f.boundary_jump, None);
    let bytes = (H * DIM * 2) * 4 + crate::model::input::prompt_digest::PromptDigest::size_bytes();
    assert_eq!(
        s.size_bytes(),
        bytes,
        "the committed chunk counts for the byte cap"
    );
    // d = 6 > H - d = 4: an error naming the field; the committed chunk survives it.
    let bad = RtcOptions {
        delay: Some(6),
        ..counts(1, 2, true)
    };
    let msg = match p.infer(&mut s, &go, &opts(euler, 2, Some(bad))) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("d > H - d was accepted"),
    };
    assert!(
        msg.contains("rtc.delay") && msg.contains("H - d = 4"),
        "{msg}"
    );
    assert_eq!(s.committed().unwrap().prompt, "go".into());
    // Another prompt is another task: cold, not pulled toward the old plan.
    let stop = obs(&frames, 32, &STATE, "stop");
    let f = p
        .infer(&mut s, &stop, &opts(euler, 3, rtc))
        .unwrap()
        .rtc
        .unwrap();
    assert_eq!(f.cold_reason, Some(ColdReason::PromptChanged));
    // Same prompt again: guided.
    let f = p
        .infer(&mut s, &stop, &opts(euler, 4, rtc))
        .unwrap()
        .rtc
        .unwrap();
    assert_eq!(f.status, RtcStatus::Guided);
    // Without RTC the reply carries no facts.
    assert!(p
        .infer(&mut s, &stop, &opts(euler, 5, None))
        .unwrap()
        .rtc
        .is_none());
}

/// The extra cost of guidance per Act on `small` (a measurement, not a check): run with
/// `cargo test --release --lib guidance_cost -- --ignored --nocapture`.
#[test]
#[ignore]
fn guidance_cost_on_small() {
    let p = Policy::load("small", &LoadOptions::default(), &Device::Cpu).unwrap();
    let cfg = p.config().clone();
    let size = cfg.vision.image_size;
    let frames: Vec<Vec<u8>> = (0..cfg.cameras.len() as u64)
        .map(|i| frame(i, size))
        .collect();
    let state = vec![0.1; cfg.state_dim];
    let names: Vec<&str> = cfg.cameras.iter().map(String::as_str).collect();
    let o = Observation {
        images: frames
            .iter()
            .zip(&names)
            .map(|(f, n)| (*n, ImageView::new(size, size, f, n).unwrap()))
            .collect(),
        state: &state,
        prompt: "pick up the cube",
    };
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    // The guidance arithmetic alone, per velocity evaluation: the Act-level difference
    // below is within this shared machine's noise.
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let c = Committed {
        robot: vec![0.5; h * d],
        robot_dim: d,
        model: vec![0.5; h * d],
        model_dim: d,
        horizon: h,
        prompt: "go".into(),
        sent_at: std::time::Instant::now(),
    };
    let Resolution::Plan(plan) = rtc::resolve(
        &counts(1, 2, true),
        Some(&c),
        "go",
        h,
        std::time::Instant::now(),
    )
    .unwrap() else {
        panic!("cold")
    };
    let x = Tensor::randn(0f32, 1.0, (h, d), &Device::Cpu).unwrap();
    let v = Tensor::randn(0f32, 1.0, (h, d), &Device::Cpu).unwrap();
    let per_call = (0..5)
        .map(|_| {
            let t = std::time::Instant::now();
            for _ in 0..200 {
                let g = Guide::new(&plan, &c, 5.0, &Device::Cpu).unwrap();
                g.velocity(&x, 0.5, v.clone(), 0.1).unwrap();
            }
            t.elapsed().as_secs_f64() * 1e3 / 200.0
        })
        .collect();
    let per_call = median(per_call);
    eprintln!(
        "guide + one guided velocity on [{h}, {d}]: {:.1} us",
        per_call * 1e3
    );
    for sampler in [Sampler::TwoStep, Sampler::Euler { steps: 10 }] {
        let mut s = ReuseState::new();
        let rtc = Some(counts(1, 2, true));
        let (mut on, mut off, mut on_a, mut off_a) = (vec![], vec![], vec![], vec![]);
        for i in 0..24u64 {
            let guided = p.infer(&mut s, &o, &opts(sampler, i, rtc)).unwrap();
            assert_eq!(
                guided.rtc.unwrap().status,
                if i == 0 {
                    RtcStatus::Cold
                } else {
                    RtcStatus::Guided
                }
            );
            let plain = p.infer(&mut s, &o, &opts(sampler, i, None)).unwrap();
            if i >= 4 {
                on.push(guided.timings.total.as_secs_f64() * 1e3);
                on_a.push(guided.timings.action.as_secs_f64() * 1e3);
                off.push(plain.timings.total.as_secs_f64() * 1e3);
                off_a.push(plain.timings.action.as_secs_f64() * 1e3);
            }
        }
        let (on, off, on_a, off_a) = (median(on), median(off), median(on_a), median(off_a));
        let extra = per_call * sampler.velocity_evaluations() as f64;
        eprintln!(
            "small {sampler:?}: guidance arithmetic {extra:.3} ms per Act = {:.3}% of {off:.1} ms",
            100.0 * extra / off
        );
        eprintln!(
            "small {sampler:?}: Act {off:.2} ms -> {on:.2} ms guided (+{:.3} ms, {:+.2}%); \
             action stage {off_a:.3} -> {on_a:.3} ms",
            on - off,
            100.0 * (on - off) / off
        );
    }
}
