//! Which vector instruction set the CPU kernels use, chosen at run time so one binary
//! serves AVX-512 and AVX2-only machines alike.
//!
//! The element-wise kernels (`rows.rs`) are compiled three times, for AVX-512, for
//! AVX2 + FMA and as plain scalar code, and each call runs the variant its policy's
//! `Compute` names: the best the CPU has, or lower under `--cpu-isa` (`VLA_CPU_ISA`), e.g.
//! to compare AVX2 against AVX-512 on one machine. The matmuls run in `gemm`, which makes
//! the same choice by itself (built with its `x86-v4` feature, so its AVX-512 kernels are
//! in the binary).

/// An instruction set the element-wise kernels are compiled for, best last.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    strum::IntoStaticStr,
    strum::Display,
    strum::EnumString,
)]
#[strum(serialize_all = "lowercase")]
pub enum Isa {
    Scalar,
    /// AVX2 with FMA: 8 f32 lanes.
    Avx2,
    /// AVX-512F (with AVX2 and FMA): 16 f32 lanes.
    Avx512,
}

impl Isa {
    pub const ALL: [Isa; 3] = [Isa::Scalar, Isa::Avx2, Isa::Avx512];

    pub fn as_str(self) -> &'static str {
        self.into()
    }

    /// Whether this CPU can run the variant.
    pub fn available(self) -> bool {
        match self {
            Isa::Scalar => true,
            // pulp's own checks, so what is reported is what its kernels run on.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => pulp::x86::V3::is_available(),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => pulp::x86::V4::is_available(),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The best variant this CPU runs.
    pub fn detected() -> Isa {
        *Isa::ALL
            .iter()
            .rev()
            .find(|i| i.available())
            .expect("scalar is always available")
    }
}

/// `--cpu-isa`: `auto` or a ceiling on the instruction set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IsaChoice {
    #[default]
    Auto,
    AtMost(Isa),
}

impl std::str::FromStr for IsaChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(IsaChoice::Auto),
            _ => s.parse().map(IsaChoice::AtMost).map_err(|_| {
                format!("unknown instruction set `{s}` (expected auto, avx512, avx2 or scalar)")
            }),
        }
    }
}

impl std::fmt::Display for IsaChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            IsaChoice::Auto => f.write_str("auto"),
            IsaChoice::AtMost(i) => f.write_str(i.as_str()),
        }
    }
}

impl IsaChoice {
    /// The variant the element-wise kernels use under this choice: the best the CPU has,
    /// at most the ceiling (the matmuls in `gemm` are not affected). A ceiling above what
    /// the CPU has changes nothing.
    pub fn resolve(self) -> Isa {
        let detected = Isa::detected();
        match self {
            IsaChoice::Auto => detected,
            IsaChoice::AtMost(ceiling) => detected.min(ceiling),
        }
    }
}

/// The microkernel `gemm` picks on this CPU (its own run-time detection: AVX-512 when the
/// CPU has avx512f, since this crate enables gemm's `x86-v4` feature; else FMA).
pub fn gemm_kernel() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return "avx512f";
        }
        if std::is_x86_feature_detected!("fma") {
            return "fma (avx2)";
        }
    }
    "scalar"
}

/// The CPU's model name (from /proc/cpuinfo on Linux), for benchmark reports.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detection_is_ordered_and_the_limit_only_lowers() {
        let best = Isa::detected();
        assert!(best.available());
        for i in Isa::ALL {
            // Anything at or below an available variant is available.
            if i <= best {
                assert!(i.available(), "{i}");
            }
        }
        assert_eq!(
            "avx2".parse::<IsaChoice>(),
            Ok(IsaChoice::AtMost(Isa::Avx2))
        );
        assert!("sse".parse::<IsaChoice>().is_err());
        assert_eq!(IsaChoice::AtMost(Isa::Scalar).to_string(), "scalar");
        assert_eq!(IsaChoice::Auto.resolve(), best);
        assert_eq!(IsaChoice::AtMost(Isa::Scalar).resolve(), Isa::Scalar);
        assert_eq!(
            IsaChoice::AtMost(Isa::Avx512).resolve(),
            best.min(Isa::Avx512)
        );
    }
}
