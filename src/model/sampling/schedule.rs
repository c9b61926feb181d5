//! When the two-step sampler takes its second velocity.

use crate::model::error::{ModelError, Result};

/// The two-step sampler's mid time `t_mid`: it evaluates the velocity at the noise
/// (`t = 1`, giving `v0`), jumps along it to `t_mid` (`x_mid = x_start - (1 - t_mid) v0`),
/// evaluates there (`v_mid`) and combines the two. Plain two-step Euler is
/// `x = x_start - (1 - t_mid) v0 - t_mid v_mid`.
///
/// The paper's is 0.3, where 10 Euler steps are after 7. It is a property of a fitted
/// adaptor (the adaptor was fitted on velocities taken there), so a served model takes its
/// adaptor's. Another policy's flow may be better followed elsewhere: the demo policy's plain
/// two-step succeeds more often at 0.5 (docs/demo-policy.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MidTime(f32);

impl MidTime {
    /// The seed paper's choice.
    pub const PAPER: MidTime = MidTime(0.3);

    /// A mid time strictly inside (0, 1); anything else names the value.
    pub fn new(t: f32) -> Result<Self> {
        if t.is_finite() && t > 0.0 && t < 1.0 {
            Ok(Self(t))
        } else {
            Err(ModelError::Config(format!(
                "the two-step mid time must lie strictly between 0 and 1, got {t}"
            )))
        }
    }

    pub fn time(self) -> f32 {
        self.0
    }

    /// How much of the time the first step spans (its length along `v0`).
    pub fn first_step(self) -> f32 {
        1.0 - self.0
    }

    /// Plain two-step Euler's coefficient of `v0`: `-(1 - t_mid)`.
    pub fn plain_alpha(self) -> f32 {
        -self.first_step()
    }

    /// Plain two-step Euler's coefficient of `v_mid`: `-t_mid`.
    pub fn plain_beta(self) -> f32 {
        -self.0
    }
}

impl Default for MidTime {
    fn default() -> Self {
        Self::PAPER
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_times_strictly_inside_the_interval_are_mid_times() {
        for t in [0.05, 0.3, 0.5, 0.95] {
            let m = MidTime::new(t).unwrap();
            assert_eq!(m.time(), t);
            // The two plain coefficients span the whole interval between them.
            assert!((m.plain_alpha() + m.plain_beta() + 1.0).abs() < 1e-6);
        }
        for t in [0.0, 1.0, -0.2, 1.5, f32::NAN, f32::INFINITY] {
            let e = MidTime::new(t).unwrap_err().to_string();
            assert!(e.contains("mid time"), "{e}");
        }
        assert_eq!(MidTime::default(), MidTime::PAPER);
        assert_eq!(
            (MidTime::PAPER.plain_alpha(), MidTime::PAPER.plain_beta()),
            (-0.7, -0.3)
        );
    }
}
