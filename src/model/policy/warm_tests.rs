//! Warm-start sampling end to end on the seeded `tiny` preset (horizon 10, 8 actions).

use crate::model::policy::rtc_tests::counts;
use crate::model::policy::tests::{frame, moved, obs, tiny, STATE};
use crate::model::policy::*;
use crate::model::reuse::{DriftMetric, DriftPolicy, DriftRule, ReuseConfig, ReuseState};
use crate::model::sampling::sampler::Sampler;
use crate::model::sampling::warm::{self, ColdReason, WarmStart};

const H: usize = 10;
const DIM: usize = 8;

fn opts(sampler: Sampler, seed: u64, executed: Option<usize>, tau: f32) -> InferOptions {
    InferOptions {
        sampler,
        reuse: None,
        seed: Some(seed),
        noise: None,
        rtc: None,
        warm: WarmStart {
            start_time: tau,
            executed,
        },
    }
}

const WARM1: Sampler = Sampler::Warm { steps: 1 };

fn l2(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

#[test]
fn a_first_chunk_is_cold_and_two_step_then_the_next_starts_from_it() {
    let p = tiny();
    let first = vec![frame(1, 32), frame(2, 32)];
    let next = vec![moved(&first[0], 32, 9), first[1].clone()];
    let mut s = ReuseState::new();
    let cold = p
        .infer(
            &mut s,
            &obs(&first, 32, &STATE, "go"),
            &opts(WARM1, 1, Some(0), 0.5),
        )
        .unwrap();
    let w = cold.warm.unwrap();
    assert!(!w.warm);
    assert_eq!(w.cold_reason, Some(ColdReason::NoPreviousChunk));
    assert_eq!((w.evaluations, w.start_time, w.executed), (2, 1.0, 0));
    // Exactly the two-step chunk from the same noise.
    let two = p
        .infer(
            &mut ReuseState::new(),
            &obs(&first, 32, &STATE, "go"),
            &opts(Sampler::TwoStep, 1, None, 0.5),
        )
        .unwrap();
    assert_eq!(cold.actions, two.actions);
    assert!(two.warm.is_none(), "only the warm-start sampler reports it");

    let o = obs(&next, 32, &STATE, "go");
    // A session that has returned the cold chunk above, asked for its next.
    let after_first = || {
        let mut s = ReuseState::new();
        p.infer(
            &mut s,
            &obs(&first, 32, &STATE, "go"),
            &opts(WARM1, 1, Some(0), 0.5),
        )
        .unwrap();
        s
    };
    let warm_chunk = |e, tau| p.infer(&mut after_first(), &o, &opts(WARM1, 2, Some(e), tau));
    let out = p.infer(&mut s, &o, &opts(WARM1, 2, Some(2), 0.5)).unwrap();
    let w = out.warm.unwrap();
    assert!(w.warm && w.cold_reason.is_none());
    assert_eq!((w.executed, w.start_time, w.evaluations), (2, 0.5, 1));
    // The same request again is the same chunk; another shift is another.
    assert_eq!(warm_chunk(2, 0.5).unwrap().actions, out.actions);
    assert!(l2(&warm_chunk(4, 0.5).unwrap().actions, &out.actions) > 1e-4);

    // Near t = 0 the start is almost the shifted last chunk and one small step keeps it
    // there; from pure noise (two-step) the chunk lands elsewhere.
    assert!(p.robot_io().is_none(), "replies are in model units here");
    let shifted = warm::shift(&cold.actions, H, DIM, 2);
    let near = warm_chunk(2, 0.01).unwrap();
    let fresh = p
        .infer(
            &mut ReuseState::new(),
            &o,
            &opts(Sampler::TwoStep, 2, None, 0.5),
        )
        .unwrap();
    let (d_near, d_fresh) = (l2(&near.actions, &shifted), l2(&fresh.actions, &shifted));
    assert!(d_near < 0.2 * d_fresh, "{d_near} vs {d_fresh}");
}

#[test]
fn the_warm_chunk_is_the_euler_step_from_the_noised_shifted_chunk() {
    // The reply's chunk against the formula worked out here from the last chunk, the
    // noise and one velocity evaluation through the public pieces.
    let p = tiny();
    let first = vec![frame(3, 32), frame(4, 32)];
    let mut s = ReuseState::new();
    let o = obs(&first, 32, &STATE, "go");
    let last = p.infer(&mut s, &o, &opts(WARM1, 5, Some(0), 0.5)).unwrap();
    let out = p
        .infer(
            &mut s,
            &o,
            &opts(Sampler::Warm { steps: 2 }, 6, Some(3), 0.4),
        )
        .unwrap();
    assert_eq!(out.warm.unwrap().evaluations, 2);
    let prepared = p.prepare(&o).unwrap();
    let tokens = p
        .vit()
        .forward_full(p.compute(), &prepared.patches, 2, None)
        .unwrap()
        .0;
    let ctx = p.action_context(&tokens, &prepared).unwrap();
    let noise = p.noise(Some(6)).unwrap();
    let dev = candle_core::Device::Cpu;
    let x = warm::noised_start(&noise, &warm::shift(&last.actions, H, DIM, 3), 0.4, &dev).unwrap();
    let want: Vec<f32> = p
        .sample_warm(&ctx, &x, 0.4, 2, None)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(l2(&want, &out.actions) < 1e-5 * l2(&want, &vec![0.0; want.len()]).max(1.0));
}

#[test]
fn nothing_sound_to_continue_starts_cold_and_says_why() {
    let p = tiny();
    let first = vec![frame(1, 32), frame(2, 32)];
    let start = |s: &mut ReuseState| {
        p.infer(
            s,
            &obs(&first, 32, &STATE, "go"),
            &opts(WARM1, 1, Some(0), 0.5),
        )
        .unwrap();
    };
    let reason = |o: &InferOutput| o.warm.unwrap().cold_reason;
    // Another instruction: another task's plan.
    let mut s = ReuseState::new();
    start(&mut s);
    let o = p
        .infer(
            &mut s,
            &obs(&first, 32, &STATE, "stop"),
            &opts(WARM1, 2, Some(2), 0.5),
        )
        .unwrap();
    assert_eq!(reason(&o), Some(ColdReason::PromptChanged));
    // The whole last chunk executed.
    let mut s = ReuseState::new();
    start(&mut s);
    let o = p
        .infer(
            &mut s,
            &obs(&first, 32, &STATE, "go"),
            &opts(WARM1, 2, Some(H), 0.5),
        )
        .unwrap();
    assert_eq!(reason(&o), Some(ColdReason::PreviousChunkExhausted));
    // A scene cut the drift rule sees.
    let reuse = Some(ReuseConfig {
        refresh_every: 8,
        drift: DriftPolicy::Always(DriftRule {
            metric: DriftMetric::ChangedFraction,
            threshold: 0.5,
        }),
        ..Default::default()
    });
    let with_reuse = |seed, e| InferOptions {
        reuse,
        ..opts(WARM1, seed, Some(e), 0.5)
    };
    let mut s = ReuseState::new();
    p.infer(&mut s, &obs(&first, 32, &STATE, "go"), &with_reuse(1, 0))
        .unwrap();
    let same = p
        .infer(&mut s, &obs(&first, 32, &STATE, "go"), &with_reuse(2, 2))
        .unwrap();
    assert!(same.warm.unwrap().warm, "the same scene continues");
    let cut = vec![frame(11, 32), frame(12, 32)];
    let o = p
        .infer(&mut s, &obs(&cut, 32, &STATE, "go"), &with_reuse(3, 2))
        .unwrap();
    assert_eq!(reason(&o), Some(ColdReason::SceneCut));
    // With RTC options and no `executed`, RTC's count shifts the chunk, and RTC's reason
    // for having nothing to follow is warm start's.
    let mut s = ReuseState::new();
    let rtc = |seed| InferOptions {
        rtc: Some(counts(3, 1, false)),
        ..opts(WARM1, seed, None, 0.5)
    };
    let o = p
        .infer(&mut s, &obs(&first, 32, &STATE, "go"), &rtc(1))
        .unwrap();
    assert_eq!(reason(&o), Some(ColdReason::NoPreviousChunk));
    let o = p
        .infer(&mut s, &obs(&first, 32, &STATE, "go"), &rtc(2))
        .unwrap();
    let w = o.warm.unwrap();
    assert!(w.warm);
    assert_eq!(w.executed, 3);
}

#[test]
fn a_warm_request_without_its_settings_is_refused_naming_the_field() {
    let p = tiny();
    let first = vec![frame(1, 32), frame(2, 32)];
    let o = obs(&first, 32, &STATE, "go");
    let err = |opts: InferOptions| match p.infer(&mut ReuseState::new(), &o, &opts) {
        Ok(_) => panic!("accepted {opts:?}"),
        Err(e) => e.to_string(),
    };
    let e = err(opts(WARM1, 1, None, 0.5));
    assert!(
        e.contains("executed") && e.contains("--warm-executed"),
        "{e}"
    );
    let e = err(opts(WARM1, 1, Some(H + 1), 0.5));
    assert!(
        e.contains("executed") && e.contains(&format!("{}", H + 1)),
        "{e}"
    );
    let e = err(opts(WARM1, 1, Some(1), 1.0));
    assert!(e.contains("warm_start_time"), "{e}");
    for steps in [0, warm::MAX_WARM_STEPS + 1] {
        let e = err(opts(Sampler::Warm { steps }, 1, Some(1), 0.5));
        assert!(e.contains("sampler") && e.contains("steps"), "{e}");
    }
}
