//! Unit tests of RTC's resolution, weights and guided velocity.

use crate::model::error::Result;
use crate::model::kernels::path::Compute;
use crate::model::sampling::rtc::*;
use candle_core::{Device, Tensor};
use std::time::{Duration, Instant};

fn committed(h: usize, prompt: &str) -> Committed {
    Committed {
        robot: (0..h * 2).map(|i| i as f32).collect(),
        robot_dim: 2,
        model: (0..h * 3).map(|i| i as f32 * 0.1).collect(),
        model_dim: 3,
        horizon: h,
        prompt: prompt.into(),
        sent_at: Instant::now(),
    }
}

fn given(executed: usize, delay: usize, horizon: Option<usize>) -> RtcOptions {
    RtcOptions {
        executed: Some(executed),
        delay: Some(delay),
        horizon,
        ..RtcOptions::default()
    }
}

fn plan(r: Resolution) -> Plan {
    match r {
        Resolution::Plan(p) => p,
        Resolution::Cold(why) => panic!("cold: {why:?}"),
    }
}

#[test]
fn weights_are_one_then_decay_then_zero() {
    let w = prefix_weights(3, 8, 10);
    assert_eq!(&w[..3], &[1.0; 3]);
    assert!(
        w[3] < 1.0 && w[3] > w[4] && w[6] > w[7] && w[7] > 0.0,
        "{w:?}"
    );
    assert_eq!(&w[8..], &[0.0; 2]);
    // c_i = (8 - i) / 6 at i = 3: 5/6 (e^(5/6) - 1) / (e - 1).
    let c: f64 = 5.0 / 6.0;
    let want = c * c.exp_m1() / std::f64::consts::E.exp_m1();
    assert!((w[3] as f64 - want).abs() < 1e-6);
}

#[test]
fn explicit_counts_resolve_and_the_overlap_is_enforced() {
    let c = committed(10, "go");
    let p = plan(resolve(&given(2, 3, Some(6)), Some(&c), "go", 10, Instant::now()).unwrap());
    assert_eq!((p.executed, p.delay, p.horizon), (2, 3, 6));
    assert_eq!(p.executed_source, Source::Request);
    // The default horizon is H / 2 within [d, H - d].
    let p = plan(resolve(&given(0, 4, None), Some(&c), "go", 10, Instant::now()).unwrap());
    assert_eq!(p.horizon, 5);
    // Guidance ends where the committed chunk does: 10 - 8 actions remain.
    let p = plan(resolve(&given(8, 1, Some(6)), Some(&c), "go", 10, Instant::now()).unwrap());
    assert_eq!(p.weights[2..], [0.0; 8]);

    let err = |o: RtcOptions| {
        resolve(&o, Some(&c), "go", 10, Instant::now())
            .unwrap_err()
            .to_string()
    };
    let e = err(given(0, 6, None));
    assert!(
        e.contains("rtc.delay") && e.contains("exceeds H - d = 4"),
        "{e}"
    );
    let e = err(given(0, 3, Some(8)));
    assert!(e.contains("rtc.horizon") && e.contains("[3, 7]"), "{e}");
    let e = err(given(0, 3, Some(2)));
    assert!(e.contains("rtc.horizon"), "{e}");
    let e = err(given(11, 1, None));
    assert!(e.contains("rtc.executed"), "{e}");
    // The bad delay is refused even before the session has a chunk.
    assert!(resolve(&given(0, 6, None), None, "go", 10, Instant::now()).is_err());
}

#[test]
fn cold_chunks_say_why() {
    let c = committed(10, "go");
    let cold = |r| match r {
        Resolution::Cold(why) => why,
        Resolution::Plan(_) => panic!("guided"),
    };
    let o = given(1, 2, None);
    let now = Instant::now();
    let why = |c, p| cold(resolve(&o, c, p, 10, now).unwrap());
    assert_eq!(why(None, "go"), ColdReason::NoCommittedChunk);
    assert_eq!(why(Some(&c), "stop"), ColdReason::PromptChanged);
    let done = given(10, 2, None);
    let r = resolve(&done, Some(&c), "go", 10, now).unwrap();
    assert_eq!(cold(r), ColdReason::CommittedChunkExhausted);
}

#[test]
fn estimates_use_the_time_since_sent_and_the_latency_at_the_rate() {
    let mut c = committed(50, "go");
    let now = Instant::now();
    c.sent_at = now - Duration::from_millis(105);
    let o = RtcOptions {
        hz: Some(50.0),
        latency: Some(Duration::from_millis(70)),
        ..RtcOptions::default()
    };
    let p = plan(resolve(&o, Some(&c), "go", 50, now).unwrap());
    // 105 ms at 50 Hz: 5.25 actions, the sixth started; 70 ms: 3.5 -> 4.
    assert_eq!((p.executed, p.executed_source), (6, Source::Estimated));
    assert_eq!((p.delay, p.delay_source), (4, Source::Estimated));
    // The robot's own count wins over the clock.
    let counted = RtcOptions {
        executed: Some(2),
        ..o
    };
    assert_eq!(
        plan(resolve(&counted, Some(&c), "go", 50, now).unwrap()).executed,
        2
    );
    // Without a rate nothing can be estimated, and the error says what to send.
    let e = resolve(&RtcOptions::default(), Some(&c), "go", 50, now)
        .unwrap_err()
        .to_string();
    assert!(e.contains("rtc.hz") && e.contains("rtc.executed"), "{e}");
    let bad = RtcOptions { hz: Some(0.0), ..o };
    assert!(resolve(&bad, Some(&c), "go", 50, now).is_err());
}

#[test]
fn an_estimate_never_turns_a_request_into_an_error() {
    // A robot that sends its count and rate, while the session's latency is long
    // (others' load on the queue): 150 ms at 50 Hz is 8 actions, more than a 10-action
    // chunk can overlap (d <= H - d), so d is clamped to H / 2 and the reply says so.
    let c = committed(10, "go");
    let now = Instant::now();
    let o = RtcOptions {
        executed: Some(2),
        hz: Some(50.0),
        latency: Some(Duration::from_millis(150)),
        ..RtcOptions::default()
    };
    let p = plan(resolve(&o, Some(&c), "go", 10, now).unwrap());
    assert_eq!((p.delay, p.delay_source), (5, Source::Clamped));
    assert_eq!(p.horizon, 5);
    // With a requested horizon s, d fits under min(s, H - s).
    let with_s = RtcOptions {
        horizon: Some(3),
        ..o
    };
    let p = plan(resolve(&with_s, Some(&c), "go", 10, now).unwrap());
    assert_eq!(
        (p.delay, p.delay_source, p.horizon),
        (3, Source::Clamped, 3)
    );
    let with_s = RtcOptions {
        horizon: Some(8),
        ..o
    };
    let p = plan(resolve(&with_s, Some(&c), "go", 10, now).unwrap());
    assert_eq!((p.delay, p.horizon), (2, 8));
    // An estimate that fits is used as it is.
    let short = RtcOptions {
        latency: Some(Duration::from_millis(30)),
        ..o
    };
    let p = plan(resolve(&short, Some(&c), "go", 10, now).unwrap());
    assert_eq!((p.delay, p.delay_source), (2, Source::Estimated));
    // The same delay sent by the client is the client's error.
    let sent = RtcOptions {
        delay: Some(8),
        ..o
    };
    let e = resolve(&sent, Some(&c), "go", 10, now)
        .unwrap_err()
        .to_string();
    assert!(e.contains("rtc.delay"), "{e}");
}

#[test]
fn no_guided_chunk_without_an_overlap_or_a_horizon() {
    let c = committed(10, "go");
    let now = Instant::now();
    // e + d > H: the committed chunk is used up before the new one arrives.
    for (e, d) in [(6, 5), (9, 2), (8, 4)] {
        match resolve(&given(e, d, None), Some(&c), "go", 10, now).unwrap() {
            Resolution::Cold(why) => assert_eq!(why, ColdReason::CommittedChunkExhausted),
            Resolution::Plan(p) => panic!("guided with e = {e}, d = {d}: {p:?}"),
        }
    }
    // e + d = H still overlaps on the last committed action.
    let p = plan(resolve(&given(6, 4, None), Some(&c), "go", 10, now).unwrap());
    assert!(p.weights[..4].iter().all(|&w| w == 1.0), "{:?}", p.weights);
    // An estimated d past the committed chunk's end is clamped to it (e = 9 of 10 here,
    // and 60 ms at 50 Hz would be 3 actions), not an error and not cold.
    let mut old = committed(10, "go");
    old.sent_at = now - Duration::from_millis(170);
    let o = RtcOptions {
        hz: Some(50.0),
        latency: Some(Duration::from_millis(60)),
        ..RtcOptions::default()
    };
    let p = plan(resolve(&o, Some(&old), "go", 10, now).unwrap());
    assert_eq!(
        (p.executed, p.delay, p.delay_source),
        (9, 1, Source::Clamped)
    );
    // A zero horizon would weigh nothing and be reported guided: refused, as is one past
    // the chunk, even on a session's first (cold) chunk.
    for (s, d) in [(0, 0), (0, 2), (11, 0)] {
        let e = resolve(&given(0, d, Some(s)), None, "go", 10, now)
            .unwrap_err()
            .to_string();
        assert!(e.contains("rtc.horizon"), "{e}");
    }
}

#[test]
fn the_weight_follows_the_paper_and_is_capped() {
    // t = 0.5 (τ = 0.5): (0.25 + 0.25) / 0.25 = 2.
    assert!((guidance_weight(0.5, 10.0, 0.1) - 2.0).abs() < 1e-6);
    // Noise end: infinite, so the cap β decides; a long step caps it lower still.
    assert_eq!(guidance_weight(1.0, 5.0, 0.1), 5.0);
    assert!((guidance_weight(1.0, 5.0, 0.7) - 1.0 / 0.7).abs() < 1e-6);
    assert_eq!(guidance_weight(0.5, 0.0, 0.1), 0.0);
}

#[test]
fn a_guided_step_moves_the_clean_estimate_toward_the_target() {
    // pi0: dt < 0 and x̂ = x - t v. One guided Euler step must bring x̂ closer to Y
    // where the weight is 1 and leave it where the weight is 0; the wrong sign would
    // push it away.
    let dev = Device::Cpu;
    let c = committed(4, "go");
    let p = plan(resolve(&given(0, 1, Some(2)), Some(&c), "go", 4, Instant::now()).unwrap());
    assert_eq!(
        p.weights,
        vec![
            1.0,
            (0.5 * 0.5f64.exp_m1() / std::f64::consts::E.exp_m1()) as f32,
            0.0,
            0.0
        ]
    );
    let g = Guide::new(&p, &c, 5.0, &dev).unwrap();
    let x = Tensor::randn(0f32, 1.0, (4, 3), &dev).unwrap();
    let v = Tensor::randn(0f32, 1.0, (4, 3), &dev).unwrap();
    let (t, dt) = (0.6f32, 0.2f32);
    let target = Tensor::from_vec(c.model.clone(), (4, 3), &dev).unwrap();
    let clean = |x: &Tensor, v: &Tensor, t: f32| (x - (v * t as f64).unwrap()).unwrap();
    let dist = |a: &Tensor, row: usize| -> f32 {
        let d = (a.get(row).unwrap() - target.get(row).unwrap()).unwrap();
        d.sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            .sqrt()
    };
    let guided = g.velocity(&x, t, v.clone(), dt).unwrap();
    let x_plain = (&x - (&v * dt as f64).unwrap()).unwrap();
    let x_guided = (&x - (&guided * dt as f64).unwrap()).unwrap();
    // Under constant velocity, x̂ after the step is x' - (t - dt) v.
    let before = clean(&x_plain, &v, t - dt);
    let after = clean(&x_guided, &v, t - dt);
    assert!(dist(&after, 0) < 0.99 * dist(&before, 0));
    assert!(dist(&after, 1) < dist(&before, 1));
    let row3 = (after.get(3).unwrap() - before.get(3).unwrap()).unwrap();
    assert_eq!(
        row3.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        0.0
    );
    // The fraction of the way is |dt| w: w(0.6) = (0.36 + 0.16) / 0.24.
    let w = (0.36 + 0.16) / 0.24;
    let moved = 1.0 - dist(&after, 0) / dist(&before, 0);
    assert!((moved - dt * w).abs() < 1e-4, "{moved} vs {}", dt * w);
}

#[test]
fn the_boundary_jump_compares_the_switch_action() {
    let c = committed(5, "go");
    let p = plan(resolve(&given(1, 2, None), Some(&c), "go", 5, Instant::now()).unwrap());
    // The new chunk arrives while the robot is on committed[1 + 2 - 1] = (4, 5); the new
    // chunk's action for that step is new[1].
    let mut new = vec![0f32; 10];
    new[2] = 7.0;
    new[3] = 9.0;
    assert!((boundary_jump(&new, &c, &p) - 5.0).abs() < 1e-6);
    // d = 0: the robot switches at once, from committed[e].
    let p = plan(resolve(&given(3, 0, None), Some(&c), "go", 5, Instant::now()).unwrap());
    new[0] = 6.0;
    new[1] = 7.0;
    assert_eq!(boundary_jump(&new, &c, &p), 0.0);
}

/// A [rows, cols] tensor of fixed values (no random state): sin of a scaled index.
fn fixed(rows: usize, cols: usize, scale: f32, phase: f32) -> Tensor {
    let v: Vec<f32> = (0..rows * cols)
        .map(|i| scale * (i as f32 * 0.7 + phase).sin())
        .collect();
    Tensor::from_vec(v, (rows, cols), &Device::Cpu).unwrap()
}

/// Σ W (Y - x̂)² for x̂ = x - t v(x): what the paper's guidance is the descent direction of.
fn weighted_sq_error(
    x: &Tensor,
    t: f32,
    field: &dyn Fn(&Tensor) -> Result<Tensor>,
    target: &Tensor,
    weights: &[f32],
) -> f32 {
    let clean = (x - (field(x).unwrap() * t as f64).unwrap()).unwrap();
    let w = Tensor::from_vec(weights.to_vec(), (weights.len(), 1), &Device::Cpu).unwrap();
    (target - clean)
        .unwrap()
        .sqr()
        .unwrap()
        .broadcast_mul(&w)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}

#[test]
fn the_vjp_of_a_linear_field_is_the_closed_form() {
    // v(x) = x M + b: ∂x̂/∂x applied to a row is (I - t M) on the right, so
    // g = e (I - t M)ᵀ = e - t e Mᵀ with e = W ⊙ (Y - x̂), and v' = v - w g.
    let dev = Device::Cpu;
    let c = committed(4, "go");
    let p = plan(resolve(&given(0, 1, Some(2)), Some(&c), "go", 4, Instant::now()).unwrap());
    let g = Guide::new(&p, &c, 5.0, &dev)
        .unwrap()
        .with_mode(GuidanceMode::Vjp);
    assert_eq!(g.mode(), GuidanceMode::Vjp);
    let m = fixed(3, 3, 0.8, 0.3);
    let b = fixed(1, 3, 0.5, 1.1);
    let field = |x: &Tensor| -> Result<Tensor> { Ok(x.matmul(&m)?.broadcast_add(&b)?) };
    let x = fixed(4, 3, 1.0, 0.0);
    let (t, dt) = (0.6f32, 0.2f32);
    let got = g
        .guided(&x, t, dt, Compute::default(), |_, x| field(x))
        .unwrap();
    let v = field(&x).unwrap();
    let target = Tensor::from_vec(c.model.clone(), (4, 3), &dev).unwrap();
    let w_rows = Tensor::from_vec(p.weights.clone(), (4, 1), &dev).unwrap();
    let e = (&target - (&x - (&v * t as f64).unwrap()).unwrap())
        .unwrap()
        .broadcast_mul(&w_rows)
        .unwrap();
    let grad = (&e - (e.matmul(&m.t().unwrap()).unwrap() * t as f64).unwrap()).unwrap();
    let w = guidance_weight(t, 5.0, dt) as f64;
    let want = (&v - (grad * w).unwrap()).unwrap();
    let gap = crate::model::test_util::max_abs_diff(&got, &want);
    assert!(gap < 1e-5, "{gap}");
    // Rows of weight 0 are not guided, as in the constant form.
    let rows = |a: &Tensor| a.narrow(0, 2, 2).unwrap();
    assert_eq!(
        crate::model::test_util::max_abs_diff(&rows(&got), &rows(&v)),
        0.0
    );
    // A field constant in x: the Jacobian is 0 and both forms agree.
    let constant = |_: &Tensor| -> Result<Tensor> { Ok(b.broadcast_as((4, 3))?.contiguous()?) };
    let vjp = g
        .guided(&x, t, dt, Compute::default(), |_, x| constant(x))
        .unwrap();
    let plain = g.velocity(&x, t, constant(&x).unwrap(), dt).unwrap();
    assert!(crate::model::test_util::max_abs_diff(&vjp, &plain) < 1e-6);
}

#[test]
fn the_vjp_step_descends_the_weighted_error_where_the_constant_form_climbs() {
    // v = 4 x at t = 0.5: x̂ = x - t v = -x, so the constant form (∂x̂/∂x taken as I)
    // moves x̂ away from Y and the Jacobian's sign is what brings it back. A guided
    // Euler step adds |dt| w g to the unguided step; at fixed t, g is minus the gradient
    // of Σ W (Y - x̂)², so a small enough step lowers it.
    let dev = Device::Cpu;
    let c = committed(4, "go");
    let p = plan(resolve(&given(0, 2, Some(2)), Some(&c), "go", 4, Instant::now()).unwrap());
    let field = |x: &Tensor| -> Result<Tensor> { Ok((x * 4.0)?) };
    let x = fixed(4, 3, 0.3, 0.5);
    let target = Tensor::from_vec(c.model.clone(), (4, 3), &dev).unwrap();
    let t = 0.5f32;
    let correction = |mode| {
        let g = Guide::new(&p, &c, 5.0, &dev).unwrap().with_mode(mode);
        // v - v' = w g; with a tiny step the cap 1/|dt| is not reached.
        let guided = g
            .guided(&x, t, 1e-3, Compute::default(), |_, x| field(x))
            .unwrap();
        (field(&x).unwrap() - guided).unwrap()
    };
    let error = |x: &Tensor| weighted_sq_error(x, t, &field, &target, &p.weights);
    let before = error(&x);
    let eps = 1e-3;
    let after = |mode| error(&(&x + (correction(mode) * eps).unwrap()).unwrap());
    let (vjp, constant) = (after(GuidanceMode::Vjp), after(GuidanceMode::Constant));
    assert!(vjp < before, "vjp: {vjp} >= {before}");
    assert!(constant > before, "constant: {constant} <= {before}");
    // First order: the error falls by 2 eps |w g|² / w (g is minus half its gradient).
    let g = correction(GuidanceMode::Vjp);
    let w = guidance_weight(t, 5.0, 1e-3);
    let g2: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
    let predicted = 2.0 * eps as f32 * g2 / w;
    assert!(
        ((before - vjp) / predicted - 1.0).abs() < 0.05,
        "{} vs {predicted}",
        before - vjp
    );
}
