//! Which code runs the model's stages on the CPU: the fast kernels of this folder, or
//! candle's generic ops, the code every other device (CUDA) runs. Choosing `generic` on
//! the CPU is how the tests run the exact device path without a GPU.

use std::sync::atomic::{AtomicU8, Ordering};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kernels {
    /// This folder's kernels for f32 on the CPU; candle's ops elsewhere.
    Fast,
    /// candle's ops everywhere, as on a GPU.
    Generic,
}

/// 0: not chosen yet (read `VLA_KERNELS` on first use); 1: fast; 2: generic.
static CHOICE: AtomicU8 = AtomicU8::new(0);

/// Sets the process-wide choice (the `--kernels` option).
pub fn set_kernels(k: Kernels) {
    CHOICE.store(
        match k {
            Kernels::Fast => 1,
            Kernels::Generic => 2,
        },
        Ordering::Relaxed,
    );
}

/// The choice in force: `--kernels`, else the `VLA_KERNELS` environment variable (so a
/// test run can take the generic path throughout), else fast.
pub fn kernels() -> Kernels {
    match CHOICE.load(Ordering::Relaxed) {
        1 => Kernels::Fast,
        2 => Kernels::Generic,
        _ => {
            let generic = std::env::var("VLA_KERNELS").is_ok_and(|v| v == "generic");
            let k = if generic {
                Kernels::Generic
            } else {
                Kernels::Fast
            };
            set_kernels(k);
            k
        }
    }
}

/// Whether the fast CPU kernels may run (callers fall back to candle's ops otherwise):
/// never on a thread tracking gradients (`autodiff`).
#[inline]
pub fn fast() -> bool {
    kernels() == Kernels::Fast && !crate::model::kernels::autodiff::tracking()
}
