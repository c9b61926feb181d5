use super::*;
use crate::model::{LoadOptions, Policy};
use std::path::PathBuf;

fn fixture(variant: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(variant)
}

/// A copy of a fixture directory with one JSON file edited.
fn edited(
    variant: &str,
    file: &str,
    edit: impl FnOnce(&mut serde_json::Value),
) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixture(variant)).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
    }
    let path = dir.path().join(file);
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut json);
    std::fs::write(&path, json.to_string()).unwrap();
    dir
}

fn load_err(dir: &Path) -> String {
    load(dir, &[], false, &Device::Cpu)
        .err()
        .expect("loading fails")
        .to_string()
}

#[test]
fn fixtures_are_recognised_and_read() {
    assert!(is_lerobot_dir(&fixture("pi05")));
    let p = load(&fixture("pi05"), &[], false, &Device::Cpu).unwrap();
    assert_eq!(p.cfg.variant, crate::model::Variant::Pi05);
    // pi0.5 normalises with quantiles by default.
    assert_eq!(
        p.io.state.mode,
        crate::model::input::robot_io::NormMode::Quantiles
    );
    assert_eq!(
        p.tokenizer_name.as_deref(),
        Some("google/paligemma-3b-pt-224")
    );
    // The shrunken test model is not gemma_2b: said, not refused, and (at its own width,
    // built so on purpose) as information, not a warning.
    assert!(
        p.info
            .iter()
            .any(|n| n.contains("paligemma_variant is gemma_2b")),
        "{:?}",
        p.info
    );
    assert!(
        !p.notes.iter().any(|n| n.contains("_variant is")),
        "{:?}",
        p.notes
    );
}

#[test]
fn the_hub_tokenizer_must_be_given() {
    let err = Policy::load(
        fixture("pi0").to_str().unwrap(),
        &LoadOptions::default(),
        &Device::Cpu,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        err.contains("google/paligemma-3b-pt-224") && err.contains("--tokenizer"),
        "{err}"
    );
}

#[test]
fn unknown_keys_and_files_are_reported() {
    let dir = edited("pi0", "config.json", |j| j["use_lora_magic"] = true.into());
    std::fs::write(dir.path().join("notes.txt"), "x").unwrap();
    std::fs::write(dir.path().join("train_config.json"), "{}").unwrap();
    let p = load(dir.path(), &[], false, &Device::Cpu).unwrap();
    let all = p.notes.join("\n");
    assert!(all.contains("use_lora_magic"), "{all}");
    assert!(all.contains("notes.txt: not part of"), "{all}");
    assert!(all.contains("train_config.json: not needed"), "{all}");
    assert!(
        !all.contains("policy_preprocessor"),
        "the pipelines are understood: {all}"
    );
}

#[test]
fn steps_that_would_change_the_actions_are_refused() {
    let dir = edited("pi0", "policy_preprocessor.json", |j| {
        j["steps"]
            .as_array_mut()
            .unwrap()
            .push(serde_json::json!({"registry_name": "my_filter", "config": {}}));
    });
    let err = load_err(dir.path());
    assert!(
        err.contains("policy_preprocessor.json")
            && err.contains("my_filter")
            && err.contains("unknown processor step"),
        "{err}"
    );

    let dir = edited("pi0", "config.json", |j| {
        j["use_relative_actions"] = true.into()
    });
    assert!(load_err(dir.path()).contains("relative actions"));
}

#[test]
fn renamed_robot_keys_become_camera_names() {
    let dir = edited("pi0", "policy_preprocessor.json", |j| {
        for s in j["steps"].as_array_mut().unwrap() {
            if s["registry_name"] == "rename_observations_processor" {
                s["config"]["rename_map"] = serde_json::json!({
                    "observation.images.cam_high": "observation.images.top",
                    "observation.joints": "observation.state",
                    "observation.images.extra": "observation.images.nowhere",
                });
            }
        }
    });
    let p = load(dir.path(), &[], false, &Device::Cpu).unwrap();
    assert_eq!(
        p.io.camera_aliases,
        [(
            "observation.images.cam_high".to_string(),
            "observation.images.top".to_string()
        )]
    );
    assert!(
        p.notes
            .iter()
            .any(|n| n.contains("observation.images.nowhere")),
        "{:?}",
        p.notes
    );
    // The alias reaches the camera through the policy, by its full or short name.
    let tokenizer = fixture("").join("tokenizer.json");
    let opts = LoadOptions {
        tokenizer: Some(tokenizer),
        ..Default::default()
    };
    let policy = Policy::load(dir.path().to_str().unwrap(), &opts, &Device::Cpu).unwrap();
    let img = vec![0u8; 32 * 32 * 3];
    for name in ["observation.images.cam_high", "cam_high"] {
        let obs = crate::model::Observation {
            images: vec![(
                name,
                crate::model::ImageView::new(32, 32, &img, "i").unwrap(),
            )],
            state: &[0.0; 6],
            prompt: "go",
        };
        assert_eq!(
            policy.prepare(&obs).unwrap().cameras,
            ["observation.images.top"]
        );
    }
}

#[test]
fn features_and_statistics_must_agree() {
    // observation.state grows to 7 values; the saved statistics have 6.
    let dir = edited("pi0", "config.json", |j| {
        j["input_features"]["observation.state"]["shape"] = serde_json::json!([7])
    });
    let err = load_err(dir.path());
    assert!(
        err.contains("observation.state") && err.contains("6 values") && err.contains("has 7"),
        "{err}"
    );

    let dir = edited("pi0", "config.json", |j| {
        j["image_resolution"] = serde_json::json!([64, 64])
    });
    assert!(load_err(dir.path()).contains("image_resolution"));

    let dir = edited("pi0", "config.json", |j| {
        j["paligemma_variant"] = "gemma_7b".into()
    });
    assert!(load_err(dir.path()).contains("gemma_7b"));
    // The model config's limits, under LeRobot's names, before anything is made of them.
    for (key, expected) in [
        (
            "chunk_size",
            "chunk_size 1000000000 is over the limit of 1024",
        ),
        (
            "empty_cameras",
            "empty_cameras 1000000000 is over the limit of 16",
        ),
    ] {
        let dir = edited("pi0", "config.json", |j| j[key] = 1_000_000_000.into());
        let err = load_err(dir.path());
        assert!(err.contains(expected), "{err}");
    }
}

/// A copy of the pi0 fixture without the files `drop` picks.
fn without(drop: impl Fn(&str) -> bool) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixture("pi0")).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_str().unwrap().to_string();
        if !drop(&name) {
            std::fs::copy(&path, dir.path().join(name)).unwrap();
        }
    }
    dir
}

#[test]
fn missing_normaliser_statistics_are_refused_unless_allowed() {
    // No processor files at all: both pipelines are named, and the flag.
    let dir = without(|n| n.starts_with("policy_"));
    let err = load_err(dir.path());
    for says in [
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "--allow-unnormalized",
        "VLA_ALLOW_UNNORMALIZED",
    ] {
        assert!(err.contains(says), "{says} missing: {err}");
    }
    let p = load(dir.path(), &[], true, &Device::Cpu).unwrap();
    assert_eq!(
        p.io.action.mode,
        crate::model::input::robot_io::NormMode::Identity
    );
    assert!(
        p.notes.iter().any(|n| n.contains("un-normalised")),
        "{:?}",
        p.notes
    );

    // The pipelines without the statistics files they name: those files are named.
    let dir = without(|n| n.starts_with("policy_") && n.ends_with(".safetensors"));
    let err = load_err(dir.path());
    for says in [
        "policy_preprocessor_step_6_normalizer_processor.safetensors, not found",
        "observation.state.mean",
        "policy_postprocessor_step_0_unnormalizer_processor.safetensors, not found",
        "action.mean",
    ] {
        assert!(err.contains(says), "{says} missing: {err}");
    }
    assert!(load(dir.path(), &[], true, &Device::Cpu).is_ok());

    // Only the postprocessor gone: only the actions are named.
    let dir = without(|n| n.starts_with("policy_postprocessor"));
    let err = load_err(dir.path());
    assert!(
        err.contains("policy_postprocessor.json") && !err.contains("policy_preprocessor"),
        "{err}"
    );

    // A policy trained without normalisation needs no statistics.
    let dir = without(|n| n.starts_with("policy_"));
    let config = dir.path().join("config.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&config).unwrap()).unwrap();
    json["normalization_mapping"] =
        serde_json::json!({"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ACTION": "IDENTITY"});
    std::fs::write(&config, json.to_string()).unwrap();
    assert!(load(dir.path(), &[], false, &Device::Cpu).is_ok());
}

#[test]
fn camera_order_follows_the_file() {
    let dir = edited("pi0", "config.json", |_| {});
    // Swap the two cameras' places in the file's text.
    let path = dir.path().join("config.json");
    let text = std::fs::read_to_string(fixture("pi0").join("config.json")).unwrap();
    let swapped = text
        .replace("observation.images.top", "observation.images.TMP")
        .replace("observation.images.wrist", "observation.images.top")
        .replace("observation.images.TMP", "observation.images.wrist");
    std::fs::write(&path, swapped).unwrap();
    let p = load(dir.path(), &[], false, &Device::Cpu).unwrap();
    assert_eq!(
        p.cfg.cameras,
        ["observation.images.wrist", "observation.images.top"]
    );
    let p = load(&fixture("pi0"), &[], false, &Device::Cpu).unwrap();
    assert_eq!(
        p.cfg.cameras,
        ["observation.images.top", "observation.images.wrist"]
    );
}
