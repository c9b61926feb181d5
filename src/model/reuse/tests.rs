//! Unit tests of the reuse state: token selection, drift, the refresh policy and its bytes.

use crate::model::input::prompt_digest::PromptDigest;
use crate::model::layers::vit_cache::{row_cosines, row_cosines_on_device, LayerCache, VitCache};
use crate::model::reuse::*;
use candle_core::Tensor;
use candle_core::{DType, Device};

fn key() -> ReuseKey {
    ReuseKey {
        prompt: "pick".into(),
        cameras: vec!["base_0_rgb".into()],
        sizes: vec![(32, 32)],
        mode: ReuseMode::Attention,
    }
}

fn cache(rows: usize, width: usize) -> VitCache {
    let t = Tensor::zeros((rows, width), DType::F32, &Device::Cpu).unwrap();
    VitCache {
        layers: vec![
            LayerCache {
                k: t.clone(),
                v: t.clone(),
                inherited: t
            };
            2
        ],
    }
}

#[test]
fn device_cosines_match_the_host_ones() {
    let a: Vec<f32> = (0..40).map(|i| ((i * 7) % 11) as f32 - 5.0).collect();
    let b: Vec<f32> = (0..40).map(|i| ((i * 3) % 13) as f32 - 6.0).collect();
    let mut b_zero_row = b.clone();
    b_zero_row[..8].fill(0.0);
    let t = |v: &[f32]| Tensor::from_vec(v.to_vec(), (5, 8), &Device::Cpu).unwrap();
    for other in [&b, &b_zero_row] {
        let host = row_cosines(&a, other, 8);
        let device = row_cosines_on_device(&t(&a), &t(other)).unwrap();
        assert_eq!(host.len(), device.len());
        for (h, d) in host.iter().zip(&device) {
            assert!((h - d).abs() < 1e-6, "{host:?} vs {device:?}");
        }
    }
    // A zero row has cosine 0 on both, not NaN.
    assert_eq!(
        row_cosines_on_device(&t(&a), &t(&b_zero_row)).unwrap()[0],
        0.0
    );
}

#[test]
fn selection_takes_lowest_cosine_with_deterministic_ties() {
    let sims = [0.9, 0.1, 0.5, 0.1, 0.99, f32::NAN];
    assert_eq!(select_least_similar(&sims, 1), vec![5]);
    assert_eq!(select_least_similar(&sims, 2), vec![1, 5]);
    // Ties at 0.1: index 1 before index 3.
    assert_eq!(select_least_similar(&sims, 3), vec![1, 3, 5]);
    assert_eq!(select_least_similar(&sims, 4), vec![1, 2, 3, 5]);
    assert_eq!(select_least_similar(&sims, 99).len(), 6);
}

#[test]
fn update_count_is_ceil_of_rho_n() {
    let cfg = |rho| ReuseConfig {
        rho,
        ..Default::default()
    };
    assert_eq!(cfg(0.4).tokens_to_update(256), 103);
    assert_eq!(cfg(0.5).tokens_to_update(256), 128);
    assert_eq!(cfg(1.0).tokens_to_update(256), 256);
    assert_eq!(cfg(0.001).tokens_to_update(256), 1);
    assert!(cfg(0.0).validate().is_err() && cfg(1.5).validate().is_err());
}

#[test]
fn cosines_of_rows() {
    let a = [1.0, 0.0, 1.0, 1.0];
    let b = [2.0, 0.0, -1.0, -1.0];
    let c = row_cosines(&a, &b, 2);
    assert!((c[0] - 1.0).abs() < 1e-6 && (c[1] + 1.0).abs() < 1e-6);
    assert_eq!(row_cosines(&[0.0, 0.0], &[1.0, 0.0], 2), vec![0.0]);
}

#[test]
fn refresh_policy_alternates_and_invalidates_on_changes() {
    let cfg = ReuseConfig::default();
    let mut s = ReuseState::new();
    assert_eq!(
        s.plan(&key(), Some(&cfg)),
        ChunkPlan::Full(FullReason::Cold)
    );
    s.store_full(key(), Some(cache(4, 2)));
    assert_eq!(s.size_bytes(), 2 * 3 * 4 * 2 * 4 + key().size_bytes());
    // The key's prompt counts as its digest, however long the prompt: the cache
    // holds no copy of it outside the count.
    let mut long = key();
    long.prompt = PromptDigest::of(&"x".repeat(8 << 20));
    assert_eq!(long.size_bytes(), key().size_bytes());
    assert_eq!(s.plan(&key(), Some(&cfg)), ChunkPlan::Reuse);
    assert_eq!(
        s.plan(&key(), None),
        ChunkPlan::Full(FullReason::ReuseDisabled)
    );

    let mut k = key();
    k.prompt = "place".into();
    assert_eq!(
        s.plan(&k, Some(&cfg)),
        ChunkPlan::Full(FullReason::PromptChanged)
    );
    let mut k = key();
    k.cameras.push("left_wrist_0_rgb".into());
    k.sizes.push((32, 32));
    assert_eq!(
        s.plan(&k, Some(&cfg)),
        ChunkPlan::Full(FullReason::CamerasChanged)
    );
    let mut k = key();
    k.sizes[0] = (48, 64);
    assert_eq!(
        s.plan(&k, Some(&cfg)),
        ChunkPlan::Full(FullReason::ImageSizeChanged)
    );
    let mut k = key();
    k.mode = ReuseMode::Layer;
    assert_eq!(
        s.plan(&k, Some(&cfg)),
        ChunkPlan::Full(FullReason::ModeChanged)
    );

    let c = s.take_cache().unwrap();
    s.finish_reuse(c);
    assert_eq!(
        s.plan(&key(), Some(&cfg)),
        ChunkPlan::Full(FullReason::Periodic)
    );
    let every3 = ReuseConfig {
        refresh_every: 3,
        ..cfg
    };
    assert_eq!(s.plan(&key(), Some(&every3)), ChunkPlan::Reuse);
    assert_eq!(s.chunks(), 2);

    s.clear();
    assert_eq!(s.size_bytes(), 0);
    assert_eq!(
        s.plan(&key(), Some(&cfg)),
        ChunkPlan::Full(FullReason::Cold)
    );
}

#[test]
fn full_chunk_without_reuse_keeps_nothing() {
    let mut s = ReuseState::new();
    s.store_full(key(), None);
    assert_eq!(s.size_bytes(), 0);
    assert_eq!(
        s.plan(&key(), Some(&ReuseConfig::default())),
        ChunkPlan::Full(FullReason::Cold)
    );
}

#[test]
fn the_drift_rule_is_checked_by_its_policy_and_validated_in_every_scope() {
    let rule = DriftRule {
        metric: DriftMetric::KeyCosine,
        threshold: 0.1,
    };
    let with = |drift, llm| ReuseConfig {
        drift,
        llm,
        ..Default::default()
    };
    assert_eq!(ReuseConfig::default().drift_rule(), None);
    assert_eq!(
        with(DriftPolicy::default(), true).drift_rule(),
        Some(DriftPolicy::PREFIX_REUSE_RULE)
    );
    assert_eq!(
        with(DriftPolicy::Always(rule), false).drift_rule(),
        Some(rule)
    );
    assert_eq!(with(DriftPolicy::Off, true).drift_rule(), None);
    let bad = DriftRule {
        threshold: 3.0,
        ..rule
    };
    for drift in [DriftPolicy::Always(bad), DriftPolicy::WithPrefixReuse(bad)] {
        // Refused even where it would not apply yet (a request may turn prefix reuse on).
        let err = with(drift, false).validate().unwrap_err();
        assert!(err.contains("drift threshold"), "{err}");
    }
    assert!(with(DriftPolicy::Off, true).validate().is_ok());
}
