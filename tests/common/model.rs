//! Model-level helpers shared by the tests that compare two ways of running a policy
//! (kernels, dtypes): a frame stream with a moving quarter, and the relative gap.

use candle_core::{DType, Device, Tensor};
use vla_serve::model::{
    InferOptions, OwnedObservation, Policy, ReuseConfig, ReuseMode, ReuseState, Sampler,
};

/// Frame `n` for every camera: a fixed pattern, the top-left quarter (whole patches at
/// every preset's image and patch size) changed per frame.
pub fn observation(policy: &Policy, n: u8) -> OwnedObservation {
    let meta = policy.metadata();
    let size = meta.image_size;
    let images = meta
        .cameras
        .iter()
        .enumerate()
        .map(|(c, cam)| {
            let mut px = vec![0u8; size * size * 3];
            for y in 0..size {
                for x in 0..size {
                    for ch in 0..3 {
                        let moving = y < size / 2 && x < size / 2;
                        let v = (x * 7 + y * 13 + ch * 29 + c * 31) as u8;
                        px[(y * size + x) * 3 + ch] =
                            if moving { v.wrapping_add(n * 40) } else { v };
                    }
                }
            }
            (cam.clone(), size, size, px)
        })
        .collect();
    OwnedObservation {
        images,
        state: (0..meta.state_dim.min(6)).map(|i| i as f32 * 0.1).collect(),
        prompt: "pick up the cube".into(),
    }
}

/// Both samplers, each with both reuse modes, with and without prefix reuse, recomputing a
/// quarter of the tokens: exactly the quarter `observation` changes, so two ways of running
/// the model pick the same tokens (with more, the extra picks would be near-ties among
/// unchanged tokens, which rounding may order differently: a different but equally right
/// chunk, not a gap between them).
pub fn configurations() -> [(Sampler, Option<ReuseConfig>); 4] {
    let reuse = |mode, llm| {
        Some(ReuseConfig {
            rho: 0.25,
            mode,
            llm,
            ..Default::default()
        })
    };
    let euler = Sampler::Euler { steps: 10 };
    [
        (euler, reuse(ReuseMode::Attention, false)),
        (euler, reuse(ReuseMode::Layer, true)),
        (Sampler::TwoStep, reuse(ReuseMode::Layer, false)),
        (Sampler::TwoStep, reuse(ReuseMode::Attention, true)),
    ]
}

/// One chunk's actions, its image tokens in f32, and the bytes of the session's caches
/// (all it keeps but the committed chunk).
pub struct Chunk {
    pub actions: Tensor,
    pub tokens: Tensor,
    pub cache_bytes: usize,
}

/// A full chunk on frame 0, then a reuse chunk on frame 1, in one session.
pub fn two_chunks(policy: &Policy, opts: &InferOptions) -> Vec<Chunk> {
    let mut state = ReuseState::new();
    (0..2)
        .map(|n| {
            let obs = observation(policy, n);
            let out = policy
                .infer(&mut state, &obs.view().unwrap(), opts)
                .unwrap();
            // The tensors alone: the committed chunk stays f32 and the key is no tensor.
            let committed = state.committed().map_or(0, |c| c.size_bytes());
            let key = state.key().map_or(0, |k| k.size_bytes());
            Chunk {
                actions: Tensor::new(out.actions.as_slice(), &Device::Cpu).unwrap(),
                tokens: out.image_tokens.to_dtype(DType::F32).unwrap(),
                cache_bytes: state.size_bytes() - committed - key,
            }
        })
        .collect()
}

/// max |a - b| / max |b|.
pub fn relative_gap(a: &Tensor, b: &Tensor) -> f32 {
    let max = |t: &Tensor| -> f32 { t.abs().unwrap().max_all().unwrap().to_scalar().unwrap() };
    max(&(a - b).unwrap()) / max(b).max(1e-12)
}

/// The LeRobot test directories (tests/fixtures/lerobot).
pub fn lerobot_fixtures() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot")
}

/// A LeRobot directory's reference outputs (`reference.safetensors`).
pub fn lerobot_reference(variant: &str) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(
        lerobot_fixtures()
            .join(variant)
            .join("reference.safetensors"),
        &Device::Cpu,
    )
    .unwrap()
}

/// The raw observation LeRobot's reference outputs were computed from: its two 32 x 32
/// frames under the cameras' short names (`top` answers for `observation.images.top`),
/// the raw state and `prompt`.
pub fn lerobot_observation(
    r: &std::collections::HashMap<String, Tensor>,
    prompt: &str,
) -> OwnedObservation {
    let rgb = |k: &str| -> Vec<u8> { r[k].flatten_all().unwrap().to_vec1().unwrap() };
    OwnedObservation {
        images: vec![
            ("top".into(), 32, 32, rgb("image_0")),
            ("wrist".into(), 32, 32, rgb("image_1")),
        ],
        state: r["state_raw"].flatten_all().unwrap().to_vec1().unwrap(),
        prompt: prompt.into(),
    }
}

/// A request's initial noise for the tests: `len` values in [-2, 2), one stream per `n`,
/// deterministic (not standard normal, and need not be).
pub fn test_noise(n: u64, len: usize) -> Vec<f32> {
    (0..len as u64)
        .map(|i| ((i * 7919 + n * 104_729 + 17) % 1000) as f32 / 250.0 - 2.0)
        .collect()
}

/// The chunk `Policy::infer` gives in this process for `obs` on a fresh session, with the
/// given noise over `defaults` (a server's defaults: what its first chunk of a session
/// runs), on the `tiny` preset loaded here.
pub fn tiny_chunk(obs: &OwnedObservation, defaults: &InferOptions, noise: &[f32]) -> Vec<f32> {
    let policy = Policy::load("tiny", &Default::default(), &Device::Cpu).unwrap();
    let opts = InferOptions {
        noise: Some(noise.into()),
        ..defaults.clone()
    };
    policy
        .infer(&mut ReuseState::new(), &obs.view().unwrap(), &opts)
        .unwrap()
        .actions
}

/// max |a - b| over max |b|: how far `ours` is from a reference chunk.
pub fn relative_gap_of(ours: &[f32], reference: &[f32]) -> f32 {
    assert_eq!(ours.len(), reference.len());
    let gap = ours
        .iter()
        .zip(reference)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    gap / reference.iter().fold(1e-12f32, |m, b| m.max(b.abs()))
}

/// A tensor's values, flattened.
pub fn vec1(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// The largest absolute value of a tensor.
pub fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}
