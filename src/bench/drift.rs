//! `vla-serve bench --drift-study`: Act time and action error of reuse at several change
//! fractions and refresh periods, with and without the drift rule, and how well each
//! drift metric predicts the error a reuse chunk adds.
//!
//! The sampler is two-step with `full`-mode ViT reuse and prefix reuse (the fastest
//! configuration; `--rho` applies). Errors are relative L2 distances of the actions: to
//! the 10-step baseline on the same frame (what a user compares with), and to two-step
//! without any reuse on the same frame (the error reuse alone adds, which the drift metrics
//! are meant to predict).

use serde::Serialize;

use super::rows::action_error;
use super::{
    act, cycle_ms, make_frames, markdown::machine_line, progress, run_stream, BenchArgs, Machine,
};
use crate::model::reuse::{DriftPolicy, DriftRule, ReuseMode};
use crate::model::{ChunkKind, FullReason, InferOptions, Policy, ReuseConfig, ReuseState, Sampler};
use crate::stats::{mean, pearson, spearman};
use crate::transport::wire::WireName;

#[derive(Debug, Clone, Serialize)]
pub struct DriftRow {
    pub change_target: f32,
    pub change_measured: f32,
    pub refresh_every: u32,
    pub drift_rule: bool,
    /// The mean Act over the refresh cycle: per-kind medians weighted by their share.
    pub total_ms: f64,
    /// Fraction of the measured chunks that ran in full, and of those the drift rule's.
    pub full_share: f64,
    pub drift_full: usize,
    pub rel_l2_to_baseline: f64,
    pub rel_l2_to_baseline_max: f64,
    /// To two-step without reuse on the same frame: the error reuse adds.
    pub rel_l2_from_reuse: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Predictor {
    pub metric: &'static str,
    /// The change fraction whose reuse chunks these are; None: all of them.
    pub change: Option<f32>,
    pub pearson: Option<f64>,
    pub spearman: Option<f64>,
    pub samples: usize,
    /// The metric's mean and largest value over those chunks (to place a threshold).
    pub mean: f64,
    pub max: f64,
}

/// The drift rule of the "with drift" runs, as the report names it.
#[derive(Debug, Serialize)]
pub struct RuleReport {
    pub metric: &'static str,
    pub threshold: f32,
}

#[derive(Debug, Serialize)]
pub struct DriftReport {
    pub preset: String,
    pub acts: usize,
    pub rho: f32,
    pub rule: RuleReport,
    pub machine: Machine,
    pub rows: Vec<DriftRow>,
    /// Over every reuse chunk of the runs without the rule.
    pub predictors: Vec<Predictor>,
}

pub fn run(policy: &Policy, args: &BenchArgs) -> anyhow::Result<DriftReport> {
    let rule = DriftRule {
        metric: args.drift_metric,
        threshold: args.drift_threshold,
    };
    rule.validate().map_err(anyhow::Error::msg)?;
    let acts = args.acts.max(1);
    let runs = args.study_changes.len() * (2 + 2 * args.study_refresh.len());
    let bar = progress(runs * (acts + args.warmup));
    let mut rows = Vec::new();
    // (change fraction, key cosine drift, changed fraction, error reuse added) per reuse
    // chunk of the runs without the rule.
    let mut samples: Vec<(f32, f64, f64, f64)> = Vec::new();
    for &change in &args.study_changes {
        let frames = make_frames(policy, change, args.seed, acts + args.warmup);
        let (warm, measured) = frames.frames.split_at(args.warmup);
        let reference = |sampler: Sampler| -> anyhow::Result<Vec<Vec<f32>>> {
            let opts = InferOptions {
                sampler,
                reuse: None,
                seed: None,
                noise: None,
                rtc: None,
                warm: Default::default(),
            };
            bar.inc(warm.len() as u64);
            measured
                .iter()
                .enumerate()
                .map(|(i, f)| {
                    bar.inc(1);
                    let o = act(
                        policy,
                        &mut ReuseState::new(),
                        f,
                        warm.len() + i,
                        args,
                        &opts,
                    )?;
                    Ok(o.actions)
                })
                .collect()
        };
        bar.set_message(format!("{:.0} % references", change * 100.0));
        let baseline = reference(Sampler::Euler { steps: 10 })?;
        let two_step = reference(Sampler::TwoStep)?;
        for &refresh in &args.study_refresh {
            for with_rule in [false, true] {
                bar.set_message(format!(
                    "{:.0} % refresh {refresh}{}",
                    change * 100.0,
                    if with_rule { " drift" } else { "" }
                ));
                let opts = InferOptions {
                    sampler: Sampler::TwoStep,
                    reuse: Some(ReuseConfig {
                        rho: args.rho,
                        mode: ReuseMode::Layer,
                        refresh_every: refresh,
                        llm: true,
                        drift: if with_rule {
                            DriftPolicy::Always(rule)
                        } else {
                            DriftPolicy::Off
                        },
                    }),
                    seed: None,
                    noise: None,
                    rtc: None,
                    warm: Default::default(),
                };
                let outs = run_stream(policy, args, (warm, measured), &opts, &bar)?;
                let (mut to_base, mut from_reuse) = (vec![], vec![]);
                let (mut full, mut drift_full) = (0, 0);
                for (i, o) in outs.iter().enumerate() {
                    to_base.push(action_error(&o.actions, &baseline[i])?);
                    let added = action_error(&o.actions, &two_step[i])?;
                    from_reuse.push(added);
                    full += usize::from(o.reuse.kind == ChunkKind::Full);
                    drift_full += usize::from(o.reuse.full_reason == Some(FullReason::Drift));
                    if let (false, ChunkKind::Reuse, Some(d)) =
                        (with_rule, o.reuse.kind, o.reuse.drift)
                    {
                        samples.push((
                            change,
                            d.key_cosine as f64,
                            d.changed_fraction as f64,
                            added,
                        ));
                    }
                }
                rows.push(DriftRow {
                    change_target: change,
                    change_measured: frames.change,
                    refresh_every: refresh,
                    drift_rule: with_rule,
                    total_ms: cycle_ms(&outs),
                    full_share: full as f64 / measured.len() as f64,
                    drift_full,
                    rel_l2_to_baseline: mean(&to_base),
                    rel_l2_to_baseline_max: to_base.iter().copied().fold(0.0, f64::max),
                    rel_l2_from_reuse: mean(&from_reuse),
                });
            }
        }
    }
    bar.finish_and_clear();
    let scopes = std::iter::once(None).chain(args.study_changes.iter().map(|&c| Some(c)));
    let mut predictors = Vec::new();
    for scope in scopes {
        let picked: Vec<&(f32, f64, f64, f64)> = samples
            .iter()
            .filter(|s| scope.is_none_or(|c| s.0 == c))
            .collect();
        let error: Vec<f64> = picked.iter().map(|s| s.3).collect();
        for (metric, x) in [
            (
                "key-cosine",
                picked.iter().map(|s| s.1).collect::<Vec<f64>>(),
            ),
            ("changed-fraction", picked.iter().map(|s| s.2).collect()),
        ] {
            predictors.push(Predictor {
                metric,
                change: scope,
                pearson: pearson(&x, &error),
                spearman: spearman(&x, &error),
                samples: x.len(),
                mean: mean(&x),
                max: x.iter().copied().fold(0.0, f64::max),
            });
        }
    }
    Ok(DriftReport {
        preset: policy.config().name.clone(),
        acts,
        rho: args.rho,
        rule: RuleReport {
            metric: rule.metric.wire_name(),
            threshold: rule.threshold,
        },
        machine: Machine::of(policy),
        rows,
        predictors,
    })
}

fn corr(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.3}"))
}

pub fn markdown(r: &DriftReport) -> String {
    let mut s = format!(
        "## vla-serve bench --drift-study: preset `{}`, {} Acts per run, two-step + full-mode ViT reuse + prefix reuse, rho {}; drift rule: {} > {}\n\n",
        r.preset,
        r.acts,
        r.rho,
        r.rule.metric,
        r.rule.threshold
    );
    s += &machine_line(&r.machine);
    s += "\n| change (measured) | refresh every | drift rule | total ms | full chunks | of them by drift | action rel L2 to 10-step, mean / max | rel L2 added by reuse |\n";
    s += "|---|---|---|---|---|---|---|---|\n";
    for row in &r.rows {
        s += &format!(
            "| {:.0} % ({:.1} %) | {} | {} | {:.1} | {:.0} % | {} | {:.4} / {:.4} | {:.4} |\n",
            row.change_target * 100.0,
            row.change_measured * 100.0,
            row.refresh_every,
            if row.drift_rule { "on" } else { "off" },
            row.total_ms,
            row.full_share * 100.0,
            row.drift_full,
            row.rel_l2_to_baseline,
            row.rel_l2_to_baseline_max,
            row.rel_l2_from_reuse,
        );
    }
    s += "\nHow well each drift metric, measured on a reuse chunk, predicts the error that chunk's reuse adds (runs without the rule), over all reuse chunks and within each change fraction:\n\n";
    s += "| metric | chunks of | Pearson | Spearman | reuse chunks | metric mean / max |\n|---|---|---|---|---|---|\n";
    for p in &r.predictors {
        s += &format!(
            "| {} | {} | {} | {} | {} | {:.3} / {:.3} |\n",
            p.metric,
            p.change
                .map_or("all".into(), |c| format!("{:.0} %", c * 100.0)),
            corr(p.pearson),
            corr(p.spearman),
            p.samples,
            p.mean,
            p.max
        );
    }
    s
}
