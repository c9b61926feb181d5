//! Which code runs the model's stages: the fast kernels of this folder, candle's generic
//! ops (the code every other device, CUDA, runs), or the differentiable route a backward
//! pass needs. The choice is a value: decided when a policy is loaded, held by it, and
//! handed to every stage it runs, so reading a layer tells what runs and two policies with
//! different kernels can live in one process.

use crate::model::kernels::isa::{Isa, IsaChoice};

/// The `--kernels` option.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Kernels {
    /// This folder's kernels for f32 on the CPU; candle's ops elsewhere.
    #[default]
    Fast,
    /// candle's ops everywhere, as on a GPU.
    Generic,
}

/// What a forward pass runs, passed down from the policy to every kernel call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compute {
    /// This folder's kernels, their element-wise code compiled for `Isa`, wherever the
    /// tensors are f32 on the CPU; candle's ops for everything else.
    Fast(Isa),
    /// candle's ops everywhere: the device path, on the CPU too.
    Generic,
    /// candle's ops, with the few that have no backward (norms, softmax, RoPE) composed
    /// from ones that do (`autodiff`), so `backward()` can walk the forward's graph. The
    /// vector-Jacobian product of real-time chunking's guidance runs the expert this way.
    Traced,
}

impl Compute {
    /// The served route for `--kernels` and `--cpu-isa` on this CPU.
    pub fn chosen(kernels: Kernels, isa: IsaChoice) -> Compute {
        match kernels {
            Kernels::Fast => Compute::Fast(isa.resolve()),
            Kernels::Generic => Compute::Generic,
        }
    }

    /// The instruction set of the fast kernels, or None where candle's ops run.
    #[inline]
    pub fn fast(self) -> Option<Isa> {
        match self {
            Compute::Fast(isa) => Some(isa),
            Compute::Generic | Compute::Traced => None,
        }
    }

    #[inline]
    pub fn traced(self) -> bool {
        self == Compute::Traced
    }
}

impl Default for Compute {
    /// The fast kernels at the best instruction set this CPU has.
    fn default() -> Self {
        Compute::Fast(Isa::detected())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_options_choose_the_route() {
        assert_eq!(
            Compute::chosen(Kernels::Generic, IsaChoice::AtMost(Isa::Avx2)),
            Compute::Generic
        );
        assert_eq!(
            Compute::chosen(Kernels::Fast, IsaChoice::AtMost(Isa::Scalar)),
            Compute::Fast(Isa::Scalar)
        );
        assert_eq!(
            Compute::chosen(Kernels::Fast, IsaChoice::Auto),
            Compute::default()
        );
        assert_eq!(Compute::default().fast(), Some(Isa::detected()));
        for c in [Compute::Generic, Compute::Traced] {
            assert_eq!(c.fast(), None);
        }
        assert!(Compute::Traced.traced() && !Compute::Generic.traced());
    }
}
