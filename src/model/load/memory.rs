//! What the seeded weights of a config would take, refused before any of it is allocated
//! when it is more than this process may use.
//!
//! Every dimension is bounded on its own ([`crate::model::config::limits`]), but within
//! those bounds a config can still ask for terabytes (1024 layers of 2^20-wide MLPs): the
//! allocator would abort the process, naming nothing. A checkpoint read from disk needs no
//! such check: its size is the file's. A narrow model with a vast MLP has small weights
//! but not small activations: one Act's largest are bounded the same way, for every
//! model, before it is built.

use candle_core::Device;

use crate::model::config::ModelConfig;
use crate::model::error::{ModelError, Result};
use crate::model::layers::tensors::tensor_specs;
use crate::model::weights::Weights;

/// The limit assumed where the machine's memory cannot be read (not Linux).
const UNKNOWN_MACHINE: (u64, &str) = (64 << 30, "the 64 GiB assumed of a machine");

/// The parameters of `cfg`'s model; None if the count overflows (it cannot within the
/// config's limits, but the count is what guards the allocation).
pub fn parameter_count(cfg: &ModelConfig) -> Option<u64> {
    tensor_specs(cfg).iter().try_fold(0u64, |sum, spec| {
        let n = spec
            .shape
            .iter()
            .try_fold(1u64, |n, &d| n.checked_mul(d as u64))?;
        sum.checked_add(n)
    })
}

/// The most memory this process may use, and what says so: the smallest of the machine's
/// memory, its cgroup's limit (a container's) and its address-space limit (`ulimit -v`).
pub fn memory_limit() -> (u64, &'static str) {
    let read = |path: &str| std::fs::read_to_string(path).ok();
    let mem_total = read("/proc/meminfo").and_then(|m| {
        let line = m.lines().find(|l| l.starts_with("MemTotal:"))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        kib.checked_mul(1024)
    });
    // cgroup v2, then v1 (which writes a huge number for no limit: the minimum drops it).
    let cgroup = read("/sys/fs/cgroup/memory.max")
        .or_else(|| read("/sys/fs/cgroup/memory/memory.limit_in_bytes"))
        .and_then(|s| s.trim().parse::<u64>().ok());
    let address_space = rlimit::getrlimit(rlimit::Resource::AS)
        .ok()
        .map(|(soft, _)| soft)
        .filter(|&soft| soft != rlimit::INFINITY);
    [
        (mem_total, "this machine's memory"),
        (cgroup, "this container's memory limit"),
        (
            address_space,
            "this process's address-space limit, ulimit -v",
        ),
    ]
    .into_iter()
    .filter_map(|(bytes, what)| Some((bytes?, what)))
    .min_by_key(|(bytes, _)| *bytes)
    .unwrap_or(UNKNOWN_MACHINE)
}

fn size(bytes: u64) -> String {
    match bytes >= 1 << 30 {
        true => format!("{:.1} GiB", bytes as f64 / (1u64 << 30) as f64),
        false => format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64),
    }
}

fn count(n: u64) -> String {
    match n >= 1_000_000_000 {
        true => format!("{:.2} billion", n as f64 / 1e9),
        false => format!("{:.1} million", n as f64 / 1e6),
    }
}

/// Refuses `cfg` when its seeded weights (f32, 4 bytes a parameter) would take more than
/// `limit` bytes (`what` names the limit), naming both figures.
pub fn check_seeded_within(cfg: &ModelConfig, (limit, what): (u64, &str)) -> Result<()> {
    let params = parameter_count(cfg);
    let bytes = params.and_then(|n| n.checked_mul(4));
    match (params, bytes) {
        (_, Some(b)) if b <= limit => Ok(()),
        (params, bytes) => {
            let figure = match (params, bytes) {
                (Some(n), Some(b)) => format!("{} ({} parameters in f32)", size(b), count(n)),
                _ => "more bytes than a u64 counts".into(),
            };
            Err(ModelError::Config(format!(
                "the seeded weights of `{}` would take {figure}, more than {what} ({})",
                cfg.name,
                size(limit)
            )))
        }
    }
}

/// The largest MLP activations one Act makes, in f32 bytes (the gate's and the up
/// projection's outputs, alive together, over every token of the stage), and the stage.
/// Whatever the weights, a narrow model with a vast MLP over thousands of tokens asks
/// for this much on its first Act.
pub fn largest_activation(cfg: &ModelConfig) -> (u64, String) {
    let images = (cfg.cameras.len() * cfg.vision.tokens_per_image()) as u64;
    let prefix = (cfg.cameras.len() * cfg.image_tokens()) as u64 + cfg.max_prompt_tokens as u64 + 1;
    let suffix = cfg.action_horizon as u64 + 1;
    [
        ("the vision tower", images, cfg.vision.mlp_dim),
        ("the VLM", prefix, cfg.vlm.mlp_dim),
        ("the action expert", suffix, cfg.expert.mlp_dim),
    ]
    .into_iter()
    .map(|(stage, tokens, mlp)| {
        let bytes = tokens.saturating_mul(mlp as u64).saturating_mul(2 * 4);
        (
            bytes,
            format!("{stage}'s MLP ({mlp} wide) over {tokens} tokens"),
        )
    })
    .max_by_key(|(bytes, _)| *bytes)
    .expect("three stages")
}

/// Refuses `cfg` when one Act's [`largest_activation`] would take more than `limit` bytes.
pub fn check_act_within(cfg: &ModelConfig, (limit, what): (u64, &str)) -> Result<()> {
    let (bytes, stage) = largest_activation(cfg);
    if bytes <= limit {
        return Ok(());
    }
    Err(ModelError::Config(format!(
        "one Act of `{}` would need at least {} for {stage}, more than {what} ({})",
        cfg.name,
        size(bytes),
        size(limit)
    )))
}

/// `cfg`'s seeded weights, once [`check_seeded_within`] and [`check_act_within`] the
/// [`memory_limit`].
pub fn seeded_weights(cfg: &ModelConfig, device: &Device) -> Result<Weights> {
    cfg.validate()?;
    let limit = memory_limit();
    check_seeded_within(cfg, limit)?;
    check_act_within(cfg, limit)?;
    crate::model::layers::tensors::seeded_weights(cfg, device)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each dimension within its limit, the whole far over any machine: refused with the
    /// figure, before a byte of it is allocated.
    #[test]
    fn weights_larger_than_the_memory_are_refused_naming_the_figures() {
        let mut cfg = ModelConfig::preset("tiny").unwrap();
        for g in [&mut cfg.vlm, &mut cfg.expert] {
            (g.width, g.mlp_dim, g.depth) = (1 << 16, 1 << 20, 64);
        }
        cfg.validate().unwrap();
        let err = seeded_weights(&cfg, &Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("the seeded weights of `tiny` would take ")
                && err.contains(" GiB (")
                && err.contains(" billion parameters in f32), more than "),
            "{err}"
        );
        // The figure is the model's: tiny's 0.1 M parameters fit 1 MiB, not 100 KiB.
        let tiny = ModelConfig::preset("tiny").unwrap();
        let n = parameter_count(&tiny).unwrap();
        assert!((100_000..250_000).contains(&n), "{n}");
        check_seeded_within(&tiny, (1 << 20, "a test's limit")).unwrap();
        let err = check_seeded_within(&tiny, (100 << 10, "a test's limit"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(
                "0.6 MiB (0.1 million parameters in f32), more than a test's limit (0.1 MiB)"
            ),
            "{err}"
        );
    }

    #[test]
    fn the_limit_is_read_from_the_machine() {
        let (bytes, what) = memory_limit();
        assert!(bytes >= 64 << 20, "{bytes} from {what}");
        if cfg!(target_os = "linux") {
            assert_ne!(what, UNKNOWN_MACHINE.1);
        }
    }

    /// Small weights (a 64-wide model), a 2^20-wide MLP over 4096 tokens: 32 GiB on its
    /// first Act, refused before it is built; the presets are far from it.
    #[test]
    fn an_act_larger_than_the_memory_is_refused_naming_the_stage() {
        let mut cfg = ModelConfig::preset("tiny").unwrap();
        cfg.vlm.mlp_dim = 1 << 20;
        cfg.max_prompt_tokens = 4096 - 2 * 64 - 1; // and the state token
        cfg.validate().unwrap();
        check_seeded_within(&cfg, (16 << 30, "16 GiB")).unwrap();
        let (bytes, stage) = largest_activation(&cfg);
        assert_eq!(bytes, 4096 * (1 << 20) * 8);
        assert_eq!(stage, "the VLM's MLP (1048576 wide) over 4096 tokens");
        let err = check_act_within(&cfg, (16 << 30, "16 GiB"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("one Act of `tiny` would need at least 32.0 GiB for the VLM's MLP"),
            "{err}"
        );
        for name in crate::model::presets::PRESETS {
            let cfg = ModelConfig::preset(name).unwrap();
            assert!(largest_activation(&cfg).0 < 1 << 30, "{name}");
        }
    }
}
