//! Where the model runs (`--device`): the CPU, a CUDA device, or `auto`, which takes CUDA
//! device 0 when this is a CUDA build and the device opens, else the CPU.
//!
//! `auto` falls back (with a warning) rather than failing, so one CUDA binary serves on a
//! machine whose GPU is missing or whose driver does not answer; `cuda` and `cuda:N`
//! insist, and say why they cannot.

use candle_core::Device;
use std::str::FromStr;

/// A device that does not open, labelled as such (`device cuda:0: …`): it is the
/// machine or the build that lacks something, not the model's config.
#[derive(Debug, thiserror::Error)]
#[error("device {device}: {reason}")]
pub struct DeviceError {
    pub device: DeviceChoice,
    pub reason: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    #[default]
    Auto,
    Cpu,
    /// A CUDA device by ordinal.
    Cuda(usize),
}

impl FromStr for DeviceChoice {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(DeviceChoice::Auto),
            "cpu" => Ok(DeviceChoice::Cpu),
            "cuda" => Ok(DeviceChoice::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(DeviceChoice::Cuda)
                .ok_or_else(|| {
                    format!("unknown device `{s}` (expected auto, cpu, cuda or cuda:N)")
                }),
        }
    }
}

impl std::fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceChoice::Auto => f.write_str("auto"),
            DeviceChoice::Cpu => f.write_str("cpu"),
            DeviceChoice::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceChoice {
    /// Opens the device this choice names.
    pub fn open(self) -> Result<Device, DeviceError> {
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Cuda(n) => open_cuda(n),
            DeviceChoice::Auto if !cfg!(feature = "cuda") => Ok(Device::Cpu),
            DeviceChoice::Auto => match open_cuda(0) {
                Ok(d) => Ok(d),
                Err(e) => {
                    tracing::warn!("{e}: running on the CPU");
                    Ok(Device::Cpu)
                }
            },
        }
    }
}

fn open_cuda(ordinal: usize) -> Result<Device, DeviceError> {
    let refused = |reason: String| DeviceError {
        device: DeviceChoice::Cuda(ordinal),
        reason,
    };
    if !cfg!(feature = "cuda") {
        return Err(refused(
            "this binary was built without CUDA (build it with `cargo build --release --features cuda`)"
                .into(),
        ));
    }
    Device::new_cuda(ordinal).map_err(|e| {
        // candle's CUDA errors carry a backtrace when RUST_BACKTRACE is set: the first line
        // is the driver's answer.
        let e = e.to_string();
        let first = e.lines().next().unwrap_or_default();
        refused(format!("the CUDA device does not open: {first}"))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_parse_and_print_back() {
        for (s, c) in [
            ("auto", DeviceChoice::Auto),
            ("cpu", DeviceChoice::Cpu),
            ("cuda:0", DeviceChoice::Cuda(0)),
            ("cuda:3", DeviceChoice::Cuda(3)),
        ] {
            assert_eq!(s.parse::<DeviceChoice>().unwrap(), c);
            assert_eq!(c.to_string(), s);
        }
        assert_eq!(
            "cuda".parse::<DeviceChoice>().unwrap(),
            DeviceChoice::Cuda(0)
        );
        for bad in ["gpu", "cuda:", "cuda:x", "CPU"] {
            let e = bad.parse::<DeviceChoice>().unwrap_err();
            assert!(e.contains(bad) && e.contains("cuda:N"), "{e}");
        }
    }

    #[test]
    fn auto_and_cpu_open_the_cpu_without_a_gpu() {
        assert!(DeviceChoice::Cpu.open().unwrap().is_cpu());
        // With no GPU (or a build without CUDA) auto falls back to the CPU.
        if !cfg!(feature = "cuda") {
            assert!(DeviceChoice::Auto.open().unwrap().is_cpu());
            let e = DeviceChoice::Cuda(0).open().unwrap_err().to_string();
            assert!(
                e.starts_with("device cuda:0: this binary was built without CUDA"),
                "{e}"
            );
            assert!(!e.contains("model config"), "{e}");
        }
    }
}
