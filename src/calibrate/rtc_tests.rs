//! `--rtc` calibration on the seeded `tiny` preset (horizon 10, 8 action dims).

use super::*;
use crate::calibrate::rtc_collect::{collect_rtc, draw_counts};
use crate::calibrate::rtc_table::RtcRow;
use crate::calibrate::synthetic::synthetic_observations;
use crate::model::sampling::rtc::DEFAULT_MAX_GUIDANCE;
use crate::model::LoadOptions;
use crate::stats::relative_l2;
use candle_core::{Device, Tensor};

fn tiny() -> Policy {
    Policy::load("tiny", &LoadOptions::default(), &Device::Cpu).unwrap()
}

fn observations(policy: &Policy, n: usize, seed: u64) -> Vec<OwnedObservation> {
    synthetic_observations(
        policy.config(),
        policy.state_dim(),
        n,
        "pick it up",
        0.3,
        seed,
    )
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn drawn_counts_are_valid_plans_and_seeded() {
    for h in [2, 3, 4, 10, 50] {
        for i in 0..200 {
            let (e, d, s) = draw_counts(h, 7, i);
            assert!(
                d >= 1 && d <= s && s <= h - d && e + d == s,
                "H {h}: {e} {d} {s}"
            );
        }
    }
    assert_eq!(draw_counts(50, 7, 3), draw_counts(50, 7, 3));
    let spread: std::collections::HashSet<_> = (0..50).map(|i| draw_counts(50, 7, i)).collect();
    assert!(spread.len() > 10, "{spread:?}");
}

#[test]
fn guided_collection_continues_the_committed_chunk() {
    let policy = tiny();
    let obs = observations(&policy, 6, 5);
    let runs = collect_rtc(&policy, &obs, 4, 5, DEFAULT_MAX_GUIDANCE, || {}).unwrap();
    assert_eq!(runs.len(), 6);
    for (i, r) in runs.iter().enumerate() {
        let (e, d, s) = draw_counts(10, 5, i);
        assert_eq!((r.plan.executed, r.plan.delay, r.plan.horizon), (e, d, s));
        // Same noise both ways; only the field differs.
        assert_eq!(
            flat(&r.unguided.sample.x_start),
            flat(&r.guided.sample.x_start)
        );
        assert_ne!(
            flat(&r.unguided.sample.target),
            flat(&r.guided.sample.target)
        );
        assert_eq!(r.guided.euler4.is_some(), i >= 4);
        assert_eq!(r.unguided.euler4.is_some(), i >= 4);
        // The committed chunk is the guided teacher's for the previous frame.
        if i > 0 {
            let previous = runs[i - 1].guided.sample.target.narrow(0, e, d).unwrap();
            assert_eq!(flat(&previous), flat(&r.prefix_target));
        }
        // Guidance holds the teacher's first d actions to the committed ones.
        let prefix =
            |t: &Tensor| relative_l2(&t.narrow(0, 0, d).unwrap(), &r.prefix_target).unwrap();
        let (guided, unguided) = (
            prefix(&r.guided.sample.target),
            prefix(&r.unguided.sample.target),
        );
        assert!(
            guided < 0.5 * unguided,
            "sample {i}: guided {guided} vs unguided {unguided}"
        );
    }
}

fn fit_options(seed: u64) -> FitOptions {
    FitOptions {
        hidden: 16,
        epochs: 40,
        seed,
        ..FitOptions::default()
    }
}

/// A fit on 48 samples of `seed` (16 held out) and its table.
fn fitted_table(policy: &Policy, seed: u64) -> (Vec<OwnedObservation>, Adaptor, RtcTable) {
    let obs = observations(policy, 48, seed);
    let (adaptor, table) = calibrate_rtc(
        policy,
        &obs,
        16,
        seed,
        &fit_options(seed),
        DEFAULT_MAX_GUIDANCE,
        None,
        false,
    )
    .unwrap();
    eprintln!("{}", table.to_markdown());
    (
        obs,
        adaptor.expect("a fit returns the guided adaptor"),
        table,
    )
}

const ROWS: [&str; 7] = [
    "two-step (plain)",
    "two-step (fit unguided)",
    "two-step (fit unguided, no fade)",
    "two-step (fit guided)",
    "two-step (fit guided, no fade)",
    "euler-4",
    "euler-10 (teacher)",
];

/// Held-out figures of seed 3 (48 samples, 16 held out), debug build:
///
/// | sampler | unguided | guided | guided first d to committed |
/// |---|---:|---:|---:|
/// | two-step (plain) | 0.2320 | 0.2221 | 0.0336 |
/// | two-step (fit unguided) | 0.1277 | 0.1314 | 0.0336 |
/// | two-step (fit unguided, no fade) | 0.1277 | 0.2231 | 0.4535 |
/// | two-step (fit guided) | 0.1615 | 0.1568 | 0.0336 |
/// | two-step (fit guided, no fade) | 0.1615 | 0.1747 | 0.1831 |
///
/// Without the fade, over seeds 0-5 the guided fit's guided error was 0.76-0.80 of the
/// unguided fit's and the unguided fit's unguided error 0.79-0.93 of the guided fit's. The
/// guided fit beat plain two-step on guided samples by as little as 1 % (seed 0), so that is
/// not asserted. Both fits pull the first d actions away from the committed chunk that plain
/// two-step reaches: their corrections are learned over the whole chunk, and the adaptor does
/// not see the plan (the fade's rows are checked by the next test).
#[test]
fn each_fit_is_best_on_its_own_kind_of_held_out_samples() {
    let policy = tiny();
    let (obs, adaptor, table) = fitted_table(&policy, 3);
    assert_eq!((table.train_samples, table.held_out_samples), (32, 16));
    let names: Vec<&str> = table.rows.iter().map(|r| r.sampler.as_str()).collect();
    assert_eq!(names, ROWS);
    let [plain, unguided_faded, unguided_fit, guided_faded, guided_fit, _, teacher] =
        &table.rows[..]
    else {
        unreachable!()
    };
    assert!(guided_fit.guided_mean < 0.9 * unguided_fit.guided_mean);
    assert!(unguided_fit.unguided_mean < 0.95 * guided_fit.unguided_mean);
    assert!(guided_fit.unguided_mean < plain.unguided_mean);
    // The fade touches guided results only.
    assert_eq!(unguided_faded.unguided_mean, unguided_fit.unguided_mean);
    assert_eq!(guided_faded.unguided_median, guided_fit.unguided_median);
    // Guidance reaches the committed chunk; the unguided fit's corrections undo it most.
    assert!(plain.guided_prefix_mean < 0.1 * table.unguided_teacher_prefix_mean);
    assert!(teacher.guided_prefix_mean < 0.1 * table.unguided_teacher_prefix_mean);
    assert!(guided_fit.guided_prefix_mean < 0.6 * unguided_fit.guided_prefix_mean);
    assert_eq!((teacher.guided_mean, teacher.unguided_mean), (0.0, 0.0));

    // Validating the written adaptor on the same samples reproduces its rows.
    let (none, again) = calibrate_rtc(
        &policy,
        &obs,
        16,
        3,
        &fit_options(3),
        DEFAULT_MAX_GUIDANCE,
        Some(&adaptor),
        false,
    )
    .unwrap();
    assert!(none.is_none());
    let scores = |r: &RtcRow| (r.unguided_mean, r.guided_mean, r.guided_prefix_mean);
    let names: Vec<&str> = again.rows.iter().map(|r| r.sampler.as_str()).collect();
    assert_eq!(
        names,
        [
            "two-step (plain)",
            "two-step (given adaptor)",
            "two-step (given adaptor, no fade)",
            "euler-4",
            "euler-10 (teacher)"
        ]
    );
    // The fit written is the one with the lower sum of both means (as served, faded):
    // here the unguided one.
    let sum = |r: &RtcRow| r.unguided_mean + r.guided_mean;
    assert!(sum(unguided_faded) < sum(guided_faded));
    assert_eq!(table.written.as_deref(), Some("fit unguided"));
    assert!(again.written.is_none());
    assert_eq!(scores(&again.rows[1]), scores(unguided_faded));
    assert_eq!(scores(&again.rows[2]), scores(unguided_fit));
}

/// With the fade (what serving does), a fitted adaptor's guided first d actions are plain
/// two-step's, so their distance to the committed ones is plain two-step's exactly (W = 1
/// there and the blend is exact at its ends), and the adaptor's correction still counts after
/// the prefix. Over seeds 0-5 (48 samples, 16 held out), faded / unfaded prefix distance was
/// 0.06-0.10 for the unguided fit and 0.17-0.24 for the guided fit; the faded guided error was
/// 0.59-0.95 of plain two-step's (unguided fit) and 0.66-0.91 (guided fit), and 0.59-0.75 /
/// 0.90-0.94 of the unfaded one. Seed 4:
///
/// | sampler | guided | guided first d to committed |
/// |---|---:|---:|
/// | two-step (plain) | 0.2338 | 0.0417 |
/// | two-step (fit unguided) | 0.1685 | 0.0417 |
/// | two-step (fit unguided, no fade) | 0.2492 | 0.5085 |
/// | two-step (fit guided) | 0.1752 | 0.0417 |
/// | two-step (fit guided, no fade) | 0.1884 | 0.1963 |
#[test]
fn the_fade_keeps_plain_two_steps_prefix_and_the_adaptors_gain() {
    let policy = tiny();
    let (_, _, table) = fitted_table(&policy, 4);
    let names: Vec<&str> = table.rows.iter().map(|r| r.sampler.as_str()).collect();
    assert_eq!(names, ROWS);
    let plain = &table.rows[0];
    for pair in [&table.rows[1..3], &table.rows[3..5]] {
        let [faded, whole] = pair else { unreachable!() };
        let what = &faded.sampler;
        assert_eq!(
            faded.guided_prefix_mean, plain.guided_prefix_mean,
            "{what}: the first d actions are plain two-step's"
        );
        assert!(
            faded.guided_prefix_mean < 0.4 * whole.guided_prefix_mean,
            "{what}: {} vs unfaded {}",
            faded.guided_prefix_mean,
            whole.guided_prefix_mean
        );
        assert!(
            faded.guided_mean < 0.97 * whole.guided_mean,
            "{what}: guided {} vs unfaded {}",
            faded.guided_mean,
            whole.guided_mean
        );
        assert!(
            faded.guided_mean < 0.9 * plain.guided_mean,
            "{what}: guided {} vs plain {}",
            faded.guided_mean,
            plain.guided_mean
        );
    }
}

#[test]
fn the_table_renders_both_ways() {
    let row = |sampler: &str, evals, x: f32| RtcRow {
        sampler: sampler.into(),
        velocity_evaluations: evals,
        unguided_mean: x,
        unguided_median: x / 2.0,
        guided_mean: 2.0 * x,
        guided_median: x,
        guided_prefix_mean: x / 4.0,
    };
    let table = RtcTable {
        train_samples: 16,
        held_out_samples: 8,
        max_guidance: 5.0,
        delay_range: [1, 2],
        horizon_range: [2, 7],
        unguided_teacher_prefix_mean: 1.25,
        rows: vec![row("two-step (plain)", 2, 0.2), row("euler-4", 4, 0.1)],
        written: Some("fit guided".into()),
    };
    let expected = "\
| sampler | velocity evals | unguided mean rel. L2 | unguided median | guided mean rel. L2 | guided median | guided first d to committed |
|---|---:|---:|---:|---:|---:|---:|
| two-step (plain) | 2 | 0.2000 | 0.1000 | 0.4000 | 0.2000 | 0.0500 |
| euler-4 | 4 | 0.1000 | 0.0500 | 0.2000 | 0.1000 | 0.0250 |

relative L2 error to 10-step Euler from the same noise, unguided and with RTC guidance (max guidance 5, d in [1, 2], s in [2, 7], e = s - d) toward the guided teacher's chunk for the previous frame; last column: the guided result's first d actions to the committed ones (the unguided teacher's: 1.2500); guided two-step with an adaptor fades its correction out over the prefix weights, as served (`no fade`: the adaptor's output unchanged); 16 train / 8 held-out samples

written: fit guided (the lower sum of the unguided and guided means)
";
    assert_eq!(table.to_markdown(), expected);
    let json = serde_json::to_value(&table).unwrap();
    assert_eq!(json["rows"][1]["guided_mean"].as_f64(), Some(0.2f32 as f64));
    assert_eq!(json["delay_range"], serde_json::json!([1, 2]));
    assert_eq!(json["written"], "fit guided");
}
