//! The CPU hot path: dense layers as one accumulating `gemm`, blocked attention, and
//! element-wise kernels compiled for AVX-512, AVX2 and scalar code and chosen at run
//! time. Every function falls back to candle's ops for tensors that are not f32 on the
//! CPU, so the model files call these without caring about the device, and `--kernels
//! generic` sends everything through that fallback on the CPU too. Which of them runs is
//! the `Compute` value (`path.rs`) every function here takes: a policy decides it at load
//! and passes it down; nothing process-wide does.

pub mod attention;
pub mod autodiff;
pub(crate) mod dispatch;
pub mod elementwise;
pub mod isa;
pub mod linear;
pub mod path;
pub mod rope;
pub mod rows;

pub use isa::{Isa, IsaChoice};
pub use path::{Compute, Kernels};
