//! The robot's side of a policy trained with LeRobot: the state and action features in
//! robot units, and the normalisation its pre/post-processors apply around the model.
//!
//! The formulas follow LeRobot's `NormalizerProcessorStep` / `UnnormalizerProcessorStep`
//! operation for operation in f32, so normalised values match its float32 torch ones.

use crate::model::error::{ModelError, Result};
use crate::model::input::conventions::Preprocessing;

/// LeRobot's `NormalizationMode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormMode {
    Identity,
    MeanStd,
    MinMax,
    /// The 1st and 99th percentiles to [-1, 1].
    Quantiles,
    /// The 10th and 90th percentiles to [-1, 1].
    Quantile10,
}

impl NormMode {
    pub fn parse(s: &str) -> Option<NormMode> {
        Some(match s {
            "IDENTITY" => NormMode::Identity,
            "MEAN_STD" => NormMode::MeanStd,
            "MIN_MAX" => NormMode::MinMax,
            "QUANTILES" => NormMode::Quantiles,
            "QUANTILE10" => NormMode::Quantile10,
            _ => return None,
        })
    }

    /// The two statistics the mode reads, by their names in the stats file.
    pub fn stat_names(self) -> Option<(&'static str, &'static str)> {
        match self {
            NormMode::Identity => None,
            NormMode::MeanStd => Some(("mean", "std")),
            NormMode::MinMax => Some(("min", "max")),
            NormMode::Quantiles => Some(("q01", "q99")),
            NormMode::Quantile10 => Some(("q10", "q90")),
        }
    }
}

/// One feature's normalisation: a mode and its two per-dimension statistics
/// (mean and std, or low and high).
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    pub mode: NormMode,
    pub a: Vec<f32>,
    pub b: Vec<f32>,
    pub eps: f32,
}

impl Normalizer {
    pub fn identity() -> Normalizer {
        Normalizer {
            mode: NormMode::Identity,
            a: Vec::new(),
            b: Vec::new(),
            eps: 0.0,
        }
    }

    /// Robot units to model units.
    pub fn normalize(&self, x: &mut [f32]) {
        let eps = self.eps;
        for ((v, &a), &b) in x.iter_mut().zip(&self.a).zip(&self.b) {
            *v = match self.mode {
                NormMode::Identity => *v,
                NormMode::MeanStd => (*v - a) / (b + eps),
                _ => 2.0 * (*v - a) / range(a, b, eps) - 1.0,
            };
        }
    }

    /// Model units to robot units.
    pub fn unnormalize(&self, x: &mut [f32]) {
        let eps = self.eps;
        for ((v, &a), &b) in x.iter_mut().zip(&self.a).zip(&self.b) {
            *v = match self.mode {
                NormMode::Identity => *v,
                // LeRobot adds eps only when dividing.
                NormMode::MeanStd => *v * b + a,
                NormMode::MinMax => (*v + 1.0) / 2.0 * range(a, b, eps) + a,
                NormMode::Quantiles | NormMode::Quantile10 => {
                    (*v + 1.0) * range(a, b, eps) / 2.0 + a
                }
            };
        }
    }
}

impl Normalizer {
    /// Robot units per model unit, joint by joint (a std, or half a range): how far
    /// apart two robot values are in the policy's eyes. Empty for the identity.
    pub fn scale(&self) -> Vec<f32> {
        let eps = self.eps;
        self.a
            .iter()
            .zip(&self.b)
            .map(|(&a, &b)| match self.mode {
                NormMode::Identity => 1.0,
                NormMode::MeanStd => b + eps,
                _ => range(a, b, eps) / 2.0,
            })
            .collect()
    }
}

/// `high - low`, or `eps` where they are equal (LeRobot's guard against division by zero).
fn range(low: f32, high: f32, eps: f32) -> f32 {
    let d = high - low;
    if d == 0.0 {
        eps
    } else {
        d
    }
}

/// The robot-facing shapes and transforms of a LeRobot policy.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotIo {
    /// `observation.state`'s length in robot units (the model pads it to its own).
    pub state_dim: usize,
    /// `action`'s length in robot units (the model's extra dimensions are dropped).
    pub action_dim: usize,
    pub state: Normalizer,
    pub action: Normalizer,
    /// Actions of each chunk the policy's config executes (LeRobot's `n_action_steps`).
    pub action_steps: usize,
    pub preprocessing: Preprocessing,
    /// (another name, camera): the robot's keys that the preprocessor renames to the
    /// policy's cameras.
    pub camera_aliases: Vec<(String, String)>,
}

impl RobotIo {
    /// Checks a client's state and brings it to model units.
    pub fn normalize_state(&self, state: &[f32]) -> Result<Vec<f32>> {
        if state.len() != self.state_dim {
            return Err(ModelError::invalid(
                "state",
                format!(
                    "{} values, the policy's observation.state has {}",
                    state.len(),
                    self.state_dim
                ),
            ));
        }
        let mut x = state.to_vec();
        self.state.normalize(&mut x);
        Ok(x)
    }

    /// Model actions [horizon, model_dim] to robot actions [horizon, action_dim].
    pub fn robot_actions(&self, actions: &[f32], model_dim: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(actions.len() / model_dim * self.action_dim);
        for row in actions.chunks(model_dim) {
            let start = out.len();
            out.extend_from_slice(&row[..self.action_dim]);
            self.action.unnormalize(&mut out[start..]);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm(mode: NormMode) -> Normalizer {
        Normalizer {
            mode,
            a: vec![1.0, -2.0],
            b: vec![3.0, 2.0],
            eps: 1e-8,
        }
    }

    #[test]
    fn each_mode_maps_its_statistics_and_inverts() {
        // mean/std: (x - 1) / 3; min/max and quantiles: [a, b] -> [-1, 1].
        let cases = [
            (NormMode::MeanStd, [4.0, -2.0], [1.0, 0.0]),
            (NormMode::MinMax, [3.0, -2.0], [1.0, -1.0]),
            (NormMode::Quantiles, [2.0, 0.0], [0.0, 0.0]),
            (NormMode::Quantile10, [1.0, 2.0], [-1.0, 1.0]),
        ];
        for (mode, input, expected) in cases {
            let n = norm(mode);
            let mut x = input.to_vec();
            n.normalize(&mut x);
            for (got, want) in x.iter().zip(expected) {
                assert!((got - want).abs() < 1e-6, "{mode:?}: {x:?} vs {expected:?}");
            }
            n.unnormalize(&mut x);
            for (got, want) in x.iter().zip(input) {
                assert!((got - want).abs() < 1e-5, "{mode:?} round trip: {x:?}");
            }
        }
        let mut x = vec![5.0, 6.0];
        Normalizer::identity().normalize(&mut x);
        assert_eq!(x, [5.0, 6.0]);
    }

    #[test]
    fn a_flat_range_divides_by_eps_as_lerobot_does() {
        let n = Normalizer {
            mode: NormMode::MinMax,
            a: vec![2.0],
            b: vec![2.0],
            eps: 0.5,
        };
        let mut x = vec![2.0];
        n.normalize(&mut x);
        assert_eq!(x, [-1.0]);
    }

    #[test]
    fn state_length_is_checked_and_actions_trimmed_then_unnormalised() {
        let io = RobotIo {
            state_dim: 2,
            action_dim: 2,
            state: norm(NormMode::MeanStd),
            action: norm(NormMode::MeanStd),
            action_steps: 1,
            preprocessing: Preprocessing::LeRobot,
            camera_aliases: Vec::new(),
        };
        let err = io
            .normalize_state(&[1.0, 2.0, 3.0])
            .unwrap_err()
            .to_string();
        assert!(err.contains("state") && err.contains("has 2"), "{err}");
        assert_eq!(io.normalize_state(&[4.0, -2.0]).unwrap(), [1.0, 0.0]);
        // Two rows of a 3-wide model output; the third column is padding.
        let robot = io.robot_actions(&[1.0, 0.0, 9.0, 0.0, 1.0, 9.0], 3);
        assert_eq!(robot, [4.0, -2.0, 1.0, 0.0]);
    }
}
