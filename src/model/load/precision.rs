//! The compute dtype (`--dtype`): what the model's weights are stored and multiplied in.
//!
//! In half precision (bf16 / f16) every matmul weight and bias, the embeddings and the
//! activations between layers are in that dtype, and so are the reuse caches (the ViT's
//! K/V and inherited rows, the prefix K/V), whose `size_bytes` and the session byte cap
//! follow. What accumulates error stays f32: layer and RMS norms (their statistics and
//! scales), the attention softmax, the sampler's state x_t and the velocity it integrates,
//! the adaptor and the real-time-chunking guidance. Conversions happen at those
//! boundaries (`Tensor::to_dtype`, which returns the tensor itself when it already has
//! the dtype), so f32 runs exactly as before.
//!
//! The CPU's fast kernels are f32 only; in half precision every stage takes candle's
//! generic ops (on the CPU that is slow: candle has no fast bf16 matmul there, which is
//! why f32 is the CPU's default).

use candle_core::{DType, Device};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DtypeChoice {
    /// bf16 on a GPU, f32 on the CPU.
    Auto,
    F32,
    Bf16,
    F16,
}

impl DtypeChoice {
    /// The dtype this choice means on `device`.
    pub fn resolve(self, device: &Device) -> DType {
        match self {
            DtypeChoice::Auto => default_dtype(device),
            DtypeChoice::F32 => DType::F32,
            DtypeChoice::Bf16 => DType::BF16,
            DtypeChoice::F16 => DType::F16,
        }
    }
}

/// bf16 where the device multiplies it fast (CUDA), f32 on the CPU.
pub fn default_dtype(device: &Device) -> DType {
    if device.is_cpu() {
        DType::F32
    } else {
        DType::BF16
    }
}

/// Whether `dt` is a compute dtype the model supports.
pub fn supported(dt: DType) -> bool {
    matches!(dt, DType::F32 | DType::BF16 | DType::F16)
}

/// The short name used in options, metrics and reports.
pub fn name(dt: DType) -> &'static str {
    match dt {
        DType::F32 => "f32",
        DType::BF16 => "bf16",
        DType::F16 => "f16",
        _ => "other",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_is_f32_on_the_cpu_and_explicit_choices_win() {
        let cpu = Device::Cpu;
        assert_eq!(DtypeChoice::Auto.resolve(&cpu), DType::F32);
        assert_eq!(DtypeChoice::Bf16.resolve(&cpu), DType::BF16);
        assert_eq!(DtypeChoice::F16.resolve(&cpu), DType::F16);
        assert!(supported(DType::BF16) && !supported(DType::U8));
    }
}
