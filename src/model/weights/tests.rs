use super::*;
use crate::model::config::{ModelConfig, Variant};
use crate::model::layers::tensors::{seeded_weights, tensor_specs};

fn tiny() -> ModelConfig {
    ModelConfig::preset("tiny").unwrap()
}

/// The values of the tensor `name`, left in place.
fn values(w: &Weights, name: &str, shape: &[usize]) -> Vec<f32> {
    let t = w.get(name, shape).unwrap();
    t.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn tensors_keep_their_stored_dtype_until_taken_in_the_layers_own() {
    let dev = Device::Cpu;
    let t = Tensor::new(&[1.5f32, -2.25, 3.0], &dev)
        .unwrap()
        .to_dtype(DType::BF16)
        .unwrap();
    let mut w = Weights::empty();
    w.insert("a".into(), t.clone());
    w.insert("b".into(), t);
    assert_eq!(w.get("a", &[3]).unwrap().dtype(), DType::BF16);
    let a = w.take_as("a", &[3], DType::BF16).unwrap();
    assert_eq!(a.dtype(), DType::BF16);
    let b = w.take_as("b", &[3], DType::F32).unwrap();
    assert_eq!(b.to_vec1::<f32>().unwrap(), vec![1.5, -2.25, 3.0]);
    assert!(w.take_as("b", &[3], DType::F32).is_err(), "taken once");
}

#[test]
fn seeded_init_is_deterministic_and_seed_dependent() {
    let dev = Device::Cpu;
    let a = seeded_weights(&tiny(), &dev).unwrap();
    let b = seeded_weights(&tiny(), &dev).unwrap();
    let name = format!("{LANGUAGE}layers.1.mlp.up_proj.weight");
    let shape = [128, 64];
    let ta = values(&a, &name, &shape);
    let tb = values(&b, &name, &shape);
    assert_eq!(ta, tb);
    let mut cfg = tiny();
    cfg.init_seed += 1;
    let c = seeded_weights(&cfg, &dev).unwrap();
    let tc = values(&c, &name, &shape);
    assert_ne!(ta, tc);
    a.check(&tensor_specs(&tiny())).unwrap();
}

#[test]
fn missing_and_misshapen_tensors_are_named() {
    let dev = Device::Cpu;
    let cfg = tiny();
    let mut w = seeded_weights(&cfg, &dev).unwrap();
    let name = format!("{VISION}encoder.layers.1.mlp.fc1.weight");
    w.tensors_mut().insert(
        name.clone(),
        Tensor::zeros((3, 4), DType::F32, &dev).unwrap(),
    );
    let msg = w.check(&tensor_specs(&cfg)).unwrap_err().to_string();
    assert!(
        msg.contains(&name) && msg.contains("[3, 4]") && msg.contains("[64, 32]"),
        "{msg}"
    );
    w.tensors_mut().remove(&name);
    let msg = w.check(&tensor_specs(&cfg)).unwrap_err().to_string();
    assert!(
        msg.contains("missing tensor") && msg.contains(&name),
        "{msg}"
    );
}

#[test]
fn taking_removes_a_tensor_and_getting_does_not() {
    let dev = Device::Cpu;
    let cfg = tiny();
    let mut w = seeded_weights(&cfg, &dev).unwrap();
    let name = format!("{LANGUAGE}layers.0.mlp.up_proj.weight");
    let shared = w.get(&name, &[128, 64]).unwrap();
    w.check(&tensor_specs(&cfg)).unwrap();
    // A wrong shape is refused without taking the tensor.
    let msg = w.take(&name, &[64, 128]).unwrap_err().to_string();
    assert!(
        msg.contains("[64, 128]") && msg.contains("[128, 64]"),
        "{msg}"
    );
    let taken = w.take(&name, &[128, 64]).unwrap();
    let flat = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    assert_eq!(flat(&taken), flat(&shared));
    for msg in [
        w.take(&name, &[128, 64]).unwrap_err().to_string(),
        w.get(&name, &[128, 64]).unwrap_err().to_string(),
        w.check(&tensor_specs(&cfg)).unwrap_err().to_string(),
    ] {
        assert!(
            msg.contains("missing tensor") && msg.contains(&name),
            "{msg}"
        );
    }
}

#[test]
fn a_built_model_takes_every_tensor_it_was_checked_for() {
    let dev = Device::Cpu;
    for variant in [Variant::Pi0, Variant::Pi05] {
        let mut cfg = tiny();
        cfg.variant = variant;
        let mut w = seeded_weights(&cfg, &dev).unwrap();
        let tok = crate::model::input::tokenizer::PromptTokenizer::Bytes;
        crate::model::Policy::from_weights(cfg, &mut w, tok, &dev).unwrap();
        assert!(w.names().is_empty(), "{variant:?}: {:?}", w.names());
    }
}

#[test]
fn tied_embedding_and_model_prefix_are_accepted() {
    let dev = Device::Cpu;
    let cfg = tiny();
    let w = seeded_weights(&cfg, &dev).unwrap();
    let mut prefixed = HashMap::new();
    for name in w.names() {
        let t = w.tensors[&name].clone();
        let key = if name == EMBED_TOKENS {
            LM_HEAD.to_string()
        } else {
            name.to_string()
        };
        prefixed.insert(format!("model.{key}"), t);
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    candle_core::safetensors::save(&prefixed, &path).unwrap();
    let loaded = Weights::from_safetensors(&path, &dev).unwrap();
    loaded.check(&tensor_specs(&cfg)).unwrap();
    let shape = [cfg.vlm.vocab_size, cfg.vlm.width];
    let a = values(&w, EMBED_TOKENS, &shape);
    let b = values(&loaded, EMBED_TOKENS, &shape);
    assert_eq!(a, b);
}

#[test]
fn pi05_uses_adarms_dense_norms() {
    let cfg = ModelConfig::preset("pi05-random").unwrap();
    let specs = tensor_specs(&cfg);
    assert!(specs.iter().any(|s| s.name
        == format!("{EXPERT}layers.0.input_layernorm.dense.weight")
        && s.shape == vec![3072, 1024]));
    assert!(!specs
        .iter()
        .any(|s| s.name == format!("{EXPERT}layers.0.input_layernorm.weight")));
    assert!(specs.iter().any(|s| s.name == "time_mlp_in.weight"));
}
