//! Prefix-LLM token reuse and the drift rule, end to end on the seeded `tiny` preset.

use crate::model::config::ModelConfig;
use crate::model::config::Variant;
use crate::model::policy::tests::{euler10, frame, moved, obs, tiny, STATE};
use crate::model::policy::*;
use crate::model::reuse::ChunkKind;
use crate::model::reuse::FullReason;
use crate::model::reuse::ReuseConfig;
use crate::model::reuse::ReuseState;
use crate::model::reuse::{DriftMetric, DriftPolicy, DriftRule, ReuseMode};
use crate::model::test_util::{max_rel_diff, tiny_committed_bytes as committed, tiny_key_bytes};
use candle_core::Device;
use candle_core::Tensor;

fn llm(rho: f32, mode: ReuseMode) -> Option<ReuseConfig> {
    Some(ReuseConfig {
        rho,
        mode,
        llm: true,
        ..Default::default()
    })
}

fn pi05() -> Policy {
    let mut cfg = ModelConfig::preset("tiny").unwrap();
    cfg.variant = Variant::Pi05;
    cfg.max_prompt_tokens = 96;
    let mut w = crate::model::layers::tensors::seeded_weights(&cfg, &Device::Cpu).unwrap();
    Policy::from_weights(
        cfg,
        &mut w,
        crate::model::input::tokenizer::PromptTokenizer::Bytes,
        &Device::Cpu,
    )
    .unwrap()
}

/// The session's kept prefix K/V, per layer, flattened (K then V).
fn kept_prefix(s: &mut ReuseState) -> Vec<Tensor> {
    let kv = s.take_prefix().expect("a prefix cache is kept");
    let out = kv.k.iter().chain(&kv.v).cloned().collect();
    s.store_prefix(Some(kv));
    out
}

fn rel_l2(a: &[f32], b: &[f32]) -> f32 {
    let num: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    let den: f32 = b.iter().map(|y| y * y).sum();
    (num / den).sqrt()
}

#[test]
fn prefix_reuse_at_rho_one_reproduces_the_full_prefix() {
    for p in [tiny(), pi05()] {
        let first = vec![frame(1, 32), frame(2, 32)];
        let second = vec![moved(&first[0], 32, 3), moved(&first[1], 32, 4)];
        for mode in [ReuseMode::Attention, ReuseMode::Layer] {
            let mut s = ReuseState::new();
            p.infer(
                &mut s,
                &obs(&first, 32, &STATE, "go"),
                &euler10(llm(1.0, mode)),
            )
            .unwrap();
            // pi0.5 writes the state into the prompt: a new state, new language tokens.
            let state = [0.4f32, 0.1, -0.3, 0.2, 0.0];
            let o = obs(&second, 32, &state, "go");
            let r = p.infer(&mut s, &o, &euler10(llm(1.0, mode))).unwrap();
            assert_eq!(r.reuse.kind, ChunkKind::Reuse);
            assert_eq!(
                r.reuse.prefix_tokens_recomputed,
                r.reuse.prefix_tokens_total
            );

            let mut fresh = ReuseState::new();
            let full = p.infer(&mut fresh, &o, &euler10(llm(1.0, mode))).unwrap();
            assert_eq!(full.reuse.kind, ChunkKind::Full);
            for (a, b) in kept_prefix(&mut s).iter().zip(kept_prefix(&mut fresh)) {
                let d = max_rel_diff(a, &b);
                assert!(d < 1e-5, "{mode:?}: prefix K/V gap {d}");
            }
            let d = rel_l2(&r.actions, &full.actions);
            assert!(d < 1e-5, "{mode:?}: actions gap {d}");
        }
    }
}

#[test]
fn prefix_reuse_on_a_scene_change_recomputes_less_and_stays_bounded() {
    let p = tiny();
    let first = vec![frame(1, 32), frame(2, 32)];
    let second = vec![moved(&first[0], 32, 3), first[1].clone()];
    let o2 = obs(&second, 32, &STATE, "go");
    let full = p
        .infer(&mut ReuseState::new(), &o2, &euler10(None))
        .unwrap()
        .actions;
    let run = |reuse: Option<ReuseConfig>| {
        let mut s = ReuseState::new();
        p.infer(&mut s, &obs(&first, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        p.infer(&mut s, &o2, &euler10(reuse)).unwrap()
    };
    let vit_only = run(Some(ReuseConfig {
        mode: ReuseMode::Layer,
        ..Default::default()
    }));
    let with_llm = run(llm(0.4, ReuseMode::Layer));
    assert_eq!(with_llm.reuse.kind, ChunkKind::Reuse);
    // 26 image tokens per camera and every language token.
    let lang = with_llm.prompt_tokens;
    assert_eq!(with_llm.reuse.prefix_tokens_recomputed, 2 * 26 + lang);
    assert_eq!(with_llm.reuse.prefix_tokens_total, 128 + lang);
    assert_eq!(vit_only.reuse.prefix_tokens_recomputed, 128 + lang);
    // The changed quarter is recomputed; the prefix's stale rows are the ones whose
    // ViT output was inherited too, so the error stays of the ViT reuse's order.
    let e_vit = rel_l2(&vit_only.actions, &full);
    let e_llm = rel_l2(&with_llm.actions, &full);
    assert!(e_llm > 0.0 && e_llm < 0.5, "prefix reuse error {e_llm}");
    assert!(e_llm < 4.0 * e_vit.max(1e-3), "{e_llm} vs ViT-only {e_vit}");
    assert_ne!(with_llm.actions, vit_only.actions);
}

#[test]
fn prefix_cache_follows_every_refresh_and_is_counted() {
    let p = tiny();
    let frames = vec![frame(1, 32), frame(2, 32)];
    let reuse = llm(0.4, ReuseMode::Attention);
    let mut s = ReuseState::new();
    let a = p
        .infer(&mut s, &obs(&frames, 32, &STATE, "go"), &euler10(reuse))
        .unwrap();
    assert_eq!(
        a.reuse.prefix_tokens_recomputed,
        a.reuse.prefix_tokens_total
    );
    // The ViT cache plus 2 prefix layers x (K, V) x 1 kv head x 128 image tokens x 32,
    // and the committed chunk.
    let vit = 2 * 3 * 2 * 64 * 32 * 4;
    assert_eq!(
        s.size_bytes(),
        vit + tiny_key_bytes() + 2 * 2 * 128 * 32 * 4 + committed()
    );
    let step = |s: &mut ReuseState, prompt: &str, reuse: Option<ReuseConfig>| {
        let r = p
            .infer(s, &obs(&frames, 32, &STATE, prompt), &euler10(reuse))
            .unwrap();
        (
            r.reuse.kind,
            r.reuse.full_reason,
            r.reuse.prefix_tokens_recomputed < r.reuse.prefix_tokens_total,
        )
    };
    use ChunkKind::{Full, Reuse};
    assert_eq!(step(&mut s, "go", reuse), (Reuse, None, true));
    // Every ViT refresh reason refreshes the prefix too.
    assert_eq!(
        step(&mut s, "go", reuse),
        (Full, Some(FullReason::Periodic), false)
    );
    assert_eq!(step(&mut s, "go", reuse), (Reuse, None, true));
    assert_eq!(
        step(&mut s, "stop", reuse),
        (Full, Some(FullReason::PromptChanged), false)
    );
    assert_eq!(step(&mut s, "stop", reuse), (Reuse, None, true));
    // A camera dropped: a full chunk whose prefix (64 image tokens now) runs whole.
    let one = vec![frames[0].clone()];
    let r = p
        .infer(&mut s, &obs(&one, 32, &STATE, "stop"), &euler10(reuse))
        .unwrap();
    assert_eq!(r.reuse.full_reason, Some(FullReason::CamerasChanged));
    assert_eq!(
        r.reuse.prefix_tokens_recomputed,
        r.reuse.prefix_tokens_total
    );
    assert_eq!(r.reuse.prefix_tokens_total, 64 + r.prompt_tokens);
    let r = p
        .infer(&mut s, &obs(&one, 32, &STATE, "stop"), &euler10(reuse))
        .unwrap();
    assert_eq!(r.reuse.prefix_tokens_recomputed, 26 + r.prompt_tokens);
    // Back to two cameras: full again.
    assert_eq!(
        step(&mut s, "stop", reuse),
        (Full, Some(FullReason::CamerasChanged), false)
    );
    // Prefix reuse switched off for a chunk: nothing of the prefix is kept.
    let off = Some(ReuseConfig::default());
    assert_eq!(step(&mut s, "stop", off), (Reuse, None, false));
    assert_eq!(
        step(&mut s, "stop", off),
        (Full, Some(FullReason::Periodic), false)
    );
    assert_eq!(s.size_bytes(), vit + tiny_key_bytes() + committed());
    assert_eq!(step(&mut s, "stop", reuse).0, Reuse);
    // With no prefix kept, this reuse chunk ran the whole prefix and kept it.
    assert_eq!(
        s.size_bytes(),
        vit + tiny_key_bytes() + 2 * 2 * 128 * 32 * 4 + committed()
    );
    assert_eq!(
        step(&mut s, "stop", None),
        (Full, Some(FullReason::ReuseDisabled), false)
    );
    // No cache without reuse; the committed chunk stays for real-time chunking.
    assert_eq!(s.size_bytes(), committed());
}

#[test]
fn drift_rule_turns_a_scene_cut_into_a_full_chunk() {
    let p = tiny();
    let first = vec![frame(1, 32), frame(2, 32)];
    let cut = vec![frame(11, 32), frame(12, 32)];
    for metric in [DriftMetric::ChangedFraction, DriftMetric::KeyCosine] {
        let rule = DriftRule {
            metric,
            threshold: 0.5,
        };
        let reuse = Some(ReuseConfig {
            refresh_every: 8,
            drift: DriftPolicy::Always(rule),
            llm: true,
            ..Default::default()
        });
        let mut s = ReuseState::new();
        p.infer(&mut s, &obs(&first, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        // The same scene: no drift, a reuse chunk.
        let same = p
            .infer(&mut s, &obs(&first, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        assert_eq!(same.reuse.kind, ChunkKind::Reuse, "{metric:?}");
        let d = same.reuse.drift.unwrap();
        assert!(d.changed_fraction == 0.0 && d.key_cosine < 1e-5, "{d:?}");
        // A scene cut: every token changed.
        let r = p
            .infer(&mut s, &obs(&cut, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        assert_eq!(r.reuse.full_reason, Some(FullReason::Drift), "{metric:?}");
        assert!(r.reuse.drift.unwrap().value(metric) > 0.5);
        assert_eq!(r.reuse.tokens_recomputed, r.reuse.tokens_total);
        assert_eq!(
            r.reuse.prefix_tokens_recomputed,
            r.reuse.prefix_tokens_total
        );
        // The refreshed cache holds the new scene: the next chunk reuses again.
        let next = p
            .infer(&mut s, &obs(&cut, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        assert_eq!(next.reuse.kind, ChunkKind::Reuse);
    }
    // The default policy checks prefix-reuse chunks only; without a rule the cut is a
    // (badly stale) reuse chunk.
    for (drift, llm, expected) in [
        (DriftPolicy::default(), true, Some(FullReason::Drift)),
        (DriftPolicy::default(), false, None),
        (DriftPolicy::Off, true, None),
        (DriftPolicy::Off, false, None),
    ] {
        let reuse = Some(ReuseConfig {
            refresh_every: 8,
            drift,
            llm,
            ..Default::default()
        });
        let mut s = ReuseState::new();
        p.infer(&mut s, &obs(&first, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        let r = p
            .infer(&mut s, &obs(&cut, 32, &STATE, "go"), &euler10(reuse))
            .unwrap();
        assert_eq!(r.reuse.full_reason, expected, "{drift:?}, llm {llm}");
        // The drift is measured on every planned reuse chunk, rule or not.
        assert!(r.reuse.drift.unwrap().changed_fraction > 0.8, "{drift:?}");
    }
}
