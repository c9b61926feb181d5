//! `--rtc` calibration on the seeded `tiny` preset (horizon 10, 8 action dims).

use super::*;
use crate::calibrate::rtc_table::RtcRow;
use crate::calibrate::synthetic::synthetic_observations;
use crate::model::rtc::DEFAULT_MAX_GUIDANCE;
use crate::model::LoadOptions;
use crate::stats::relative_l2;
use candle_core::Device;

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

/// Held-out figures of seed 3 (48 samples, 16 held out), debug build:
///
/// | sampler | unguided | guided | guided first d to committed |
/// |---|---:|---:|---:|
/// | two-step (plain) | 0.2320 | 0.2221 | 0.0336 |
/// | two-step (fit unguided) | 0.1277 | 0.2231 | 0.4535 |
/// | two-step (fit guided) | 0.1615 | 0.1747 | 0.1831 |
///
/// Over seeds 0-5 the guided fit's guided error was 0.76-0.80 of the unguided fit's and the
/// unguided fit's unguided error 0.79-0.93 of the guided fit's. The guided fit beat plain
/// two-step on guided samples by as little as 1 % (seed 0), so that is not asserted. Both fits
/// pull the first d actions away from the committed chunk that plain two-step reaches: their
/// corrections are learned over the whole chunk, and the adaptor does not see the plan.
#[test]
fn each_fit_is_best_on_its_own_kind_of_held_out_samples() {
    let policy = tiny();
    let obs = observations(&policy, 48, 3);
    let opts = FitOptions {
        hidden: 16,
        epochs: 40,
        seed: 3,
        ..FitOptions::default()
    };
    let (adaptor, table) = calibrate_rtc(
        &policy,
        &obs,
        16,
        3,
        &opts,
        DEFAULT_MAX_GUIDANCE,
        None,
        false,
    )
    .unwrap();
    let adaptor = adaptor.expect("a fit returns the guided adaptor");
    assert_eq!((table.train_samples, table.held_out_samples), (32, 16));
    let names: Vec<&str> = table.rows.iter().map(|r| r.sampler.as_str()).collect();
    assert_eq!(
        names,
        [
            "two-step (plain)",
            "two-step (fit unguided)",
            "two-step (fit guided)",
            "euler-4",
            "euler-10 (teacher)"
        ]
    );
    let [plain, unguided_fit, guided_fit, _, teacher] = &table.rows[..] else {
        unreachable!()
    };
    eprintln!("{}", table.to_markdown());
    assert!(guided_fit.guided_mean < 0.9 * unguided_fit.guided_mean);
    assert!(unguided_fit.unguided_mean < 0.95 * guided_fit.unguided_mean);
    assert!(guided_fit.unguided_mean < plain.unguided_mean);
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
        &opts,
        DEFAULT_MAX_GUIDANCE,
        Some(&adaptor),
        false,
    )
    .unwrap();
    assert!(none.is_none());
    let given = &again.rows[1];
    assert_eq!(given.sampler, "two-step (given adaptor)");
    assert_eq!(
        (
            given.unguided_mean,
            given.guided_mean,
            given.guided_prefix_mean
        ),
        (
            guided_fit.unguided_mean,
            guided_fit.guided_mean,
            guided_fit.guided_prefix_mean
        )
    );
    assert_eq!(again.rows.len(), 4);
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
    };
    let expected = "\
| sampler | velocity evals | unguided mean rel. L2 | unguided median | guided mean rel. L2 | guided median | guided first d to committed |
|---|---:|---:|---:|---:|---:|---:|
| two-step (plain) | 2 | 0.2000 | 0.1000 | 0.4000 | 0.2000 | 0.0500 |
| euler-4 | 4 | 0.1000 | 0.0500 | 0.2000 | 0.1000 | 0.0250 |

relative L2 error to 10-step Euler from the same noise, unguided and with RTC guidance (max guidance 5, d in [1, 2], s in [2, 7], e = s - d) toward the guided teacher's chunk for the previous frame; last column: the guided result's first d actions to the committed ones (the unguided teacher's: 1.2500); 16 train / 8 held-out samples
";
    assert_eq!(table.to_markdown(), expected);
    let json = serde_json::to_value(&table).unwrap();
    assert_eq!(json["rows"][1]["guided_mean"].as_f64(), Some(0.2f32 as f64));
    assert_eq!(json["delay_range"], serde_json::json!([1, 2]));
}
