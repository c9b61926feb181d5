//! The `vla-serve` binary's subcommands, run as a user runs them, on the `tiny` preset.

use std::process::Command;

fn vla_serve() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vla-serve"))
}

#[test]
fn bench_writes_the_ablation_table_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let out = vla_serve()
        .args([
            "bench", "--model", "tiny", "--acts", "4", "--warmup", "1", "--json",
        ])
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    for row in [
        "baseline",
        "reuse-attention",
        "reuse-full",
        "two-step",
        "both-attention",
        "both-full",
    ] {
        assert!(
            stdout.contains(&format!("| {row} |")),
            "{row} missing:\n{stdout}"
        );
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(report["preset"], "tiny");
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 6);
    assert!(rows.iter().all(|r| r["total_ms"].as_f64().unwrap() > 0.0));
    assert!(rows[0]["vit_full_ms"].as_f64().is_some() && rows[0]["vit_reuse_ms"].is_null());
    assert!(rows[1]["vit_reuse_ms"].as_f64().is_some());
}

#[test]
fn calibrate_writes_an_adapter_that_bench_uses() {
    let dir = tempfile::tempdir().unwrap();
    let adapter = dir.path().join("adapter.safetensors");
    let out = vla_serve()
        .args([
            "calibrate",
            "--model",
            "tiny",
            "--samples",
            "12",
            "--holdout",
            "4",
            "--epochs",
            "20",
            "--out",
        ])
        .arg(&adapter)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(
        stdout.contains("two-step (fitted)") && stdout.contains("euler-4"),
        "{stdout}"
    );
    assert!(adapter.exists());

    let out = vla_serve()
        .args([
            "bench",
            "--model",
            "tiny",
            "--acts",
            "2",
            "--warmup",
            "0",
            "--rows",
            "two-step",
            "--adapter",
        ])
        .arg(&adapter)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8(out.stdout)
        .unwrap()
        .contains("adaptor fitted"));
}

#[test]
fn bad_model_and_options_fail_with_a_message() {
    let out = vla_serve()
        .args(["bench", "--model", "/no/such/model", "--acts", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("neither a preset"));
    let out = vla_serve()
        .args(["bench", "--model", "tiny", "--acts", "1", "--rho", "1.5"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("rho"));
}
