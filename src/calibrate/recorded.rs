//! Recorded calibration observations (`--observations FILE`).
//!
//! A safetensors file holding
//! - `images.<camera>`: u8 `[S, H, W, 3]` RGB8 HWC frames, one tensor per camera present; camera
//!   names are the model's (`config().cameras`), at least one must be present, any size is fine
//!   (frames are resized with padding as at serving time);
//! - `state`: f32 `[S, k]` with `k <= state_dim` (zero-padded like a request's state);
//! - optionally the instruction, either as `__metadata__` entry `prompt` (a string) or as a tensor
//!   `prompt`: u8 `[len]` with its UTF-8 bytes (the tensor wins if both are given); without one,
//!   `--prompt` is used;
//! - or one instruction per frame: `__metadata__` entry `prompts`, a JSON array of `S`
//!   strings (it wins over `prompt`), as a task with several instructions records them
//!   (`python -m vla_serve.record_observations`).
//!
//! The first `min(S, --samples)` frames are used, in order.

use std::path::Path;

use anyhow::{bail, ensure, Context};
use candle_core::{DType, Device};
use safetensors::SafeTensors;

use crate::model::{ModelConfig, OwnedObservation};

/// Reads up to `max` recorded observations (format in the module docs). Errors name the tensor.
pub fn load_recorded(
    path: &Path,
    cfg: &ModelConfig,
    max: usize,
    fallback_prompt: &str,
) -> anyhow::Result<Vec<OwnedObservation>> {
    let p = path.display();
    let unreadable = || format!("{p}: cannot read observations");
    // The file's bytes live only in this block, so at most two copies of the frames exist at once.
    let (tensors, metadata_prompt, metadata_prompts) = {
        let bytes = std::fs::read(path).with_context(unreadable)?;
        // candle's loader drops `__metadata__`, so the header is read once more for the prompt.
        // Its values are strings by the format: a non-string entry fails here as unreadable.
        let (_, header) = SafeTensors::read_metadata(&bytes).with_context(unreadable)?;
        let entry = |key: &str| header.metadata().as_ref().and_then(|m| m.get(key)).cloned();
        let tensors =
            candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).with_context(unreadable)?;
        (tensors, entry("prompt"), entry("prompts"))
    };
    let sd = cfg.state_dim;
    let state = tensors
        .get("state")
        .with_context(|| format!("{p}: missing tensor `state` (f32 [S, <= {sd}])"))?;
    let (s, k) = match state.dims() {
        [s, k] if *k <= sd && state.dtype() == DType::F32 => (*s, *k),
        d => bail!(
            "{p}: tensor `state` is {:?} {d:?}, expected f32 [S, <= {sd}]",
            state.dtype()
        ),
    };
    let state: Vec<f32> = state.flatten_all()?.to_vec1()?;

    let mut cameras = Vec::new();
    for (name, t) in &tensors {
        let Some(cam) = name.strip_prefix("images.") else {
            continue;
        };
        ensure!(
            cfg.cameras.iter().any(|c| c == cam),
            "{p}: tensor `{name}`: unknown camera (the model's cameras are {})",
            cfg.cameras.join(", ")
        );
        match t.dims() {
            [n, h, w, 3] if *n == s && t.dtype() == DType::U8 => {
                cameras.push((cam.to_string(), *h, *w, t.flatten_all()?.to_vec1::<u8>()?))
            }
            d => bail!(
                "{p}: tensor `{name}` is {:?} {d:?}, expected u8 [{s}, H, W, 3] (S from `state`)",
                t.dtype()
            ),
        }
    }
    ensure!(
        !cameras.is_empty(),
        "{p}: no `images.<camera>` tensor (cameras: {})",
        cfg.cameras.join(", ")
    );
    // Model camera order, so the file's tensor order cannot change what the ViT sees.
    cameras.sort_by_key(|(c, ..)| cfg.cameras.iter().position(|m| m == c));

    let prompt = match tensors.get("prompt") {
        Some(t) if t.dtype() == DType::U8 && t.rank() == 1 => String::from_utf8(t.to_vec1()?)
            .with_context(|| format!("{p}: tensor `prompt` is not UTF-8"))?,
        Some(t) => bail!(
            "{p}: tensor `prompt` is {:?} {:?}, expected u8 [len] (UTF-8)",
            t.dtype(),
            t.dims()
        ),
        None => metadata_prompt.unwrap_or_else(|| fallback_prompt.to_string()),
    };
    let prompts: Vec<String> = match metadata_prompts {
        Some(json) => {
            let list: Vec<String> = serde_json::from_str(&json).with_context(|| {
                format!("{p}: metadata `prompts` is not a JSON array of strings")
            })?;
            ensure!(
                list.len() == s,
                "{p}: metadata `prompts` has {} entries for {s} frames",
                list.len()
            );
            list
        }
        None => vec![prompt; s],
    };
    Ok((0..s.min(max))
        .map(|i| OwnedObservation {
            images: cameras
                .iter()
                .map(|(c, h, w, d)| {
                    (
                        c.clone(),
                        *h,
                        *w,
                        d[i * h * w * 3..(i + 1) * h * w * 3].to_vec(),
                    )
                })
                .collect(),
            state: state[i * k..(i + 1) * k].to_vec(),
            prompt: prompts[i].clone(),
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::collect::collect_samples;
    use crate::model::Policy;
    use candle_core::Tensor;
    use std::collections::HashMap;

    fn tiny() -> Policy {
        Policy::load("tiny", &crate::model::LoadOptions::default(), &Device::Cpu).unwrap()
    }

    #[test]
    fn recorded_observations_load_and_errors_name_the_tensor() {
        let policy = tiny();
        let cfg = policy.config().clone();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("obs.safetensors");
        let dev = Device::Cpu;
        let (s, h, w) = (5, 20, 30);
        let pixels: Vec<u8> = (0..s * h * w * 3).map(|i| (i * 7 % 251) as u8).collect();
        let images = Tensor::from_vec(pixels, (s, h, w, 3), &dev).unwrap();
        let state = Tensor::from_vec(
            (0..s * 5).map(|i| i as f32 * 0.01).collect::<Vec<_>>(),
            (s, 5),
            &dev,
        )
        .unwrap();
        let prompt = Tensor::new("stack the cups".as_bytes(), &dev).unwrap();
        let mut t: HashMap<String, Tensor> = HashMap::from([
            ("images.left_wrist_0_rgb".into(), images),
            ("state".into(), state),
            ("prompt".into(), prompt),
        ]);
        candle_core::safetensors::save(&t, &path).unwrap();

        let obs = load_recorded(&path, &cfg, 4, "fallback").unwrap();
        assert_eq!(obs.len(), 4);
        assert_eq!(
            (obs[1].prompt.as_str(), obs[1].state.len(), obs[1].state[0]),
            ("stack the cups", 5, 5.0 * 0.01)
        );
        assert_eq!(obs[0].images[0].0, "left_wrist_0_rgb");
        let collected = collect_samples(&policy, &obs, 3, 0, || {}).unwrap();
        assert_eq!(
            collected[0].sample.target.dims(),
            [cfg.action_horizon, cfg.action_dim]
        );

        // The prompt from the metadata instead of a tensor.
        t.remove("prompt");
        candle_core::safetensors::save(&t, &path).unwrap();
        assert_eq!(
            load_recorded(&path, &cfg, 9, "fallback").unwrap()[0].prompt,
            "fallback"
        );
        let metadata = HashMap::from([("prompt".to_string(), "open the drawer".to_string())]);
        safetensors::serialize_to_file(&t, Some(metadata.clone()), &path).unwrap();
        assert_eq!(
            load_recorded(&path, &cfg, 9, "fallback").unwrap()[4].prompt,
            "open the drawer"
        );
        // Both given: the tensor wins.
        let mut both = t.clone();
        both.insert(
            "prompt".into(),
            Tensor::new("wipe".as_bytes(), &dev).unwrap(),
        );
        safetensors::serialize_to_file(&both, Some(metadata), &path).unwrap();
        assert_eq!(
            load_recorded(&path, &cfg, 9, "fallback").unwrap()[0].prompt,
            "wipe"
        );
        // One prompt per frame, winning over both; a list of the wrong length is refused.
        let prompts: Vec<String> = (0..s).map(|i| format!("pick up cube {i}")).collect();
        let per_frame = HashMap::from([(
            "prompts".to_string(),
            serde_json::to_string(&prompts).unwrap(),
        )]);
        safetensors::serialize_to_file(&both, Some(per_frame), &path).unwrap();
        let obs = load_recorded(&path, &cfg, 9, "fallback").unwrap();
        assert_eq!(
            (obs[0].prompt.as_str(), obs[3].prompt.as_str()),
            ("pick up cube 0", "pick up cube 3")
        );
        let short = HashMap::from([("prompts".to_string(), r#"["a", "b"]"#.to_string())]);
        safetensors::serialize_to_file(&t, Some(short), &path).unwrap();
        let e = format!("{:#}", load_recorded(&path, &cfg, 9, "p").unwrap_err());
        assert!(e.contains("`prompts` has 2 entries for 5 frames"), "{e}");
        let bad = HashMap::from([("prompts".to_string(), "[1, 2]".to_string())]);
        safetensors::serialize_to_file(&t, Some(bad), &path).unwrap();
        let e = format!("{:#}", load_recorded(&path, &cfg, 9, "p").unwrap_err());
        assert!(e.contains("not a JSON array of strings"), "{e}");
        // Not a safetensors file, or none at all: the error names the path.
        std::fs::write(&path, b"not safetensors").unwrap();
        let e = format!("{:#}", load_recorded(&path, &cfg, 9, "p").unwrap_err());
        assert!(
            e.contains("obs.safetensors: cannot read observations"),
            "{e}"
        );
        let missing = dir.path().join("none.safetensors");
        assert!(load_recorded(&missing, &cfg, 9, "p").is_err());

        let err = |t: &HashMap<String, Tensor>| {
            candle_core::safetensors::save(t, &path).unwrap();
            format!(
                "{:#}",
                load_recorded(&path, &cfg, 9, "p").expect_err("an error")
            )
        };
        let mut bad = t.clone();
        bad.remove("state");
        assert!(err(&bad).contains("`state`"), "{}", err(&bad));
        let mut bad = t.clone();
        bad.insert(
            "images.top_rgb".into(),
            t["images.left_wrist_0_rgb"].clone(),
        );
        assert!(err(&bad).contains("images.top_rgb"));
        let mut bad = t.clone();
        bad.insert(
            "images.base_0_rgb".into(),
            Tensor::zeros((s, h, w), DType::U8, &dev).unwrap(),
        );
        assert!(err(&bad).contains("`images.base_0_rgb`"));
    }
}
