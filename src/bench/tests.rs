use super::*;
use candle_core::Device;

fn args(rows: &[&str]) -> BenchArgs {
    BenchArgs {
        model: ModelArgs {
            name: "tiny".into(),
            tokenizer: None,
            cpu_isa: Default::default(),
            kernels: Default::default(),
            device: Default::default(),
            dtype: crate::model::load::precision::DtypeChoice::F32,
            allow_unnormalized: false,
            two_step_mid_time: None,
        },
        adaptor: Default::default(),
        acts: 4,
        warmup: 1,
        rho: 0.4,
        refresh_every: 2,
        change_fraction: 0.3,
        prompt: "go".into(),
        seed: 1,
        rows: rows.iter().map(|s| s.to_string()).collect(),
        json: None,
        drift_study: false,
        study_changes: vec![0.1, 0.6],
        study_refresh: vec![2, 4],
        drift_metric: DriftMetric::ChangedFraction,
        drift_threshold: 0.3,
    }
}

#[test]
fn bench_on_tiny_reports_every_row() {
    let policy = Policy::load("tiny", &Default::default(), &Device::Cpu).unwrap();
    let r = run_bench(&policy, &args(&[])).unwrap();
    assert_eq!(r.rows.len(), ROWS.len());
    let base = &r.rows[0];
    assert_eq!(base.action_rel_l2, 0.0);
    assert_eq!(base.tokens_recomputed, 1.0);
    assert_eq!(base.prefix_tokens_recomputed, 1.0);
    let row = |n: &str| r.rows.iter().find(|x| x.name == n).unwrap();
    let reuse = row("reuse-layer");
    // Alternating full / reuse at rho 0.4: (1 + 26/64) / 2 of the tokens.
    assert!((reuse.tokens_recomputed - (1.0 + 26.0 / 64.0) / 2.0).abs() < 1e-9);
    // Reuse changes the ViT output (the cosine is below 1) but keeps it close (0.997 on
    // this stream).
    assert!(reuse.vit_reuse_ms.is_some());
    assert!(
        reuse.vit_cosine > 0.99 && reuse.vit_cosine < 0.9999,
        "{}",
        reuse.vit_cosine
    );
    assert_eq!(reuse.prefix_tokens_recomputed, 1.0);
    assert!(reuse.llm_reuse_ms.is_none());
    // Prefix reuse: every other chunk recomputes 2 x 26 image tokens plus the prompt's.
    let llm = row("both-layer-llm");
    let prompt = 1 + "go\n".len();
    let partial = (52 + prompt) as f64 / (128 + prompt) as f64;
    assert!((llm.prefix_tokens_recomputed - (1.0 + partial) / 2.0).abs() < 1e-9);
    assert!(llm.llm_reuse_ms.is_some() && llm.llm_reuse_gflops.is_some());
    assert!(row("two-step").action_rel_l2 > 0.0);
    // The matmul references are the stages' largest shapes, each a finite rate, and the
    // headline figure is the ViT MLP's.
    let cfg = policy.config();
    let prefix_tokens = base_prefix_tokens(&policy);
    let shapes: Vec<_> = r.matmul.iter().map(|m| (m.shape, m.m, m.k, m.n)).collect();
    assert_eq!(
        shapes,
        matmul::shapes(cfg, cfg.cameras.len(), prefix_tokens)
    );
    assert!(r
        .matmul
        .iter()
        .all(|m| m.gflops.is_finite() && m.gflops > 0.0));
    assert_eq!(r.matmul_gflops, r.matmul[0].gflops);
    // Each stage's GFLOP/s is its analytic count over its own median time.
    let vit = crate::model::flops::vit(&cfg.vision, cfg.vlm.width, cfg.cameras.len(), None);
    let rate = vit / base.vit_full_ms.unwrap() / 1e6;
    assert!(
        (base.vit_gflops - rate).abs() <= 1e-9 * rate,
        "{} vs {rate}",
        base.vit_gflops
    );
    let llm = crate::model::flops::prefix(cfg, prefix_tokens);
    let rate = llm / base.llm_full_ms.unwrap() / 1e6;
    assert!(
        (base.llm_gflops - rate).abs() <= 1e-9 * rate,
        "{} vs {rate}",
        base.llm_gflops
    );
    assert_eq!(r.machine.kernels_isa, Isa::detected().to_string());
    assert_eq!((r.machine.device, r.machine.dtype), ("cpu", "f32"));
    let md = markdown(&r);
    assert!(
        md.contains("| both-attention | attention | - | 2 |"),
        "{md}"
    );
    assert!(md.contains("| both-layer-llm | layer | on | 2 |"), "{md}");
    assert!(md.contains("gemm kernel"));
    let json: serde_json::Value = serde_json::to_value(&r).unwrap();
    for key in [
        "name",
        "reuse_mode",
        "llm_reuse",
        "steps",
        "vit_ms",
        "llm_ms",
        "llm_reuse_ms",
        "action_ms",
        "total_ms",
        "fps",
        "vit_gflops",
        "tokens_recomputed",
        "prefix_tokens_recomputed",
        "action_rel_l2",
        "vit_cosine",
    ] {
        assert!(json["rows"][0].get(key).is_some(), "{key}");
    }
    assert!(json["machine"]["cpu"].is_string());
    assert_eq!(json["matmul_gflops"].as_f64().unwrap(), r.matmul_gflops);
}

/// Image plus prompt tokens of the bench's prefix on `policy` (`args`' prompt, "go").
fn base_prefix_tokens(policy: &Policy) -> usize {
    let cfg = policy.config();
    cfg.cameras.len() * cfg.vision.tokens_per_image() + 1 + "go\n".len()
}

#[test]
fn a_bf16_bench_names_its_dtype_and_the_generic_kernels() {
    let opts = crate::model::LoadOptions {
        dtype: Some(candle_core::DType::BF16),
        ..Default::default()
    };
    let policy = Policy::load("tiny", &opts, &Device::Cpu).unwrap();
    let r = run_bench(&policy, &args(&["baseline"])).unwrap();
    assert_eq!(
        (r.machine.dtype, r.machine.kernels, r.machine.device),
        ("bf16", "generic", "cpu")
    );
    assert_eq!(r.matmul.len(), 3);
    assert!(r
        .matmul
        .iter()
        .all(|m| m.gflops.is_finite() && m.gflops > 0.0));
    assert!(markdown(&r).contains("Device cpu, generic kernels, bf16."));
}

#[test]
fn unknown_rows_are_refused_and_a_selection_keeps_the_baseline() {
    let policy = Policy::load("tiny", &Default::default(), &Device::Cpu).unwrap();
    let err = run_bench(&policy, &args(&["both"]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("unknown bench row `both`"), "{err}");
    let r = run_bench(&policy, &args(&["both-layer"])).unwrap();
    let names: Vec<&str> = r.rows.iter().map(|x| x.name.as_str()).collect();
    assert_eq!(names, vec!["baseline", "both-layer"]);
}

#[test]
fn drift_study_sweeps_and_the_rule_refreshes_fast_scenes() {
    let policy = Policy::load("tiny", &Default::default(), &Device::Cpu).unwrap();
    let mut a = args(&[]);
    a.acts = 8;
    let r = drift::run(&policy, &a).unwrap();
    // 2 change fractions x 2 refresh periods x with / without the rule.
    assert_eq!(r.rows.len(), 8);
    for row in &r.rows {
        // Reuse moves the actions off the baseline's; a row's time is finite.
        assert!(row.total_ms.is_finite() && row.rel_l2_to_baseline > 0.0);
        if !row.drift_rule {
            assert_eq!(row.drift_full, 0);
        }
        assert!(row.full_share >= 1.0 / row.refresh_every as f64 - 1e-9);
    }
    // At 60 % change the changed fraction exceeds the 0.3 threshold: the rule refreshes.
    let fast = r
        .rows
        .iter()
        .find(|x| x.change_target == 0.6 && x.refresh_every == 4 && x.drift_rule)
        .unwrap();
    assert!(fast.drift_full > 0, "{fast:?}");
    // Both metrics over all chunks and within each of the two change fractions.
    assert_eq!(r.predictors.len(), 6);
    assert!(r.predictors.iter().all(|p| p.samples > 0));
    let md = drift::markdown(&r);
    assert!(md.contains("| metric | chunks of | Pearson | Spearman |"));
}

#[test]
fn the_vit_cosine_is_one_when_reuse_recomputes_every_token() {
    // At rho 1 in `layer` mode a reuse chunk recomputes every token with every other as
    // context: the same computation as a full chunk, so the cosine must be 1.
    let policy = Policy::load("tiny", &Default::default(), &Device::Cpu).unwrap();
    let r = run_bench(
        &policy,
        &BenchArgs {
            rho: 1.0,
            ..args(&["baseline", "reuse-layer"])
        },
    )
    .unwrap();
    let reuse = r.rows.iter().find(|x| x.name == "reuse-layer").unwrap();
    assert_eq!(reuse.tokens_recomputed, 1.0);
    assert!(
        (reuse.vit_cosine - 1.0).abs() < 1e-5,
        "{}",
        reuse.vit_cosine
    );
}
