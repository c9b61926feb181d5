//! The LeRobot service's command-line options, and how they become its [`Options`].

use std::sync::Arc;
use std::time::Duration;

use super::Options;
use crate::model::ModelMetadata;

/// `--lerobot-similar-state auto`: an observation is skipped when its joint state moved
/// less than this fraction of the L2 norm of the state's per-joint spread (its std, or
/// half its range, from the policy's normaliser). On an SO-100 arm's joint angles in
/// degrees that is about LeRobot's own 1.0; on the demo policy's state in metres, about
/// 3 mm.
pub const AUTO_SIMILAR_FRACTION: f32 = 0.015;

/// When an observation counts as unchanged since the last one served.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SimilarState {
    /// From the policy's state statistics ([`AUTO_SIMILAR_FRACTION`]); a policy without
    /// them serves every observation.
    Auto,
    /// An L2 distance in the robot's units (LeRobot policy_server's rule; 0 serves all).
    Distance(f32),
}

impl SimilarState {
    /// The distance, in the robot's units, under which an observation is skipped.
    pub fn threshold(self, model: &ModelMetadata) -> f32 {
        match self {
            SimilarState::Distance(d) => d,
            SimilarState::Auto => {
                let norm = model.state_scale.iter().map(|s| s * s).sum::<f32>().sqrt();
                if norm.is_finite() {
                    AUTO_SIMILAR_FRACTION * norm
                } else {
                    0.0
                }
            }
        }
    }
}

fn similar_state(s: &str) -> Result<SimilarState, String> {
    if s == "auto" {
        return Ok(SimilarState::Auto);
    }
    crate::cli::values::non_negative_f32(s)
        .map(SimilarState::Distance)
        .map_err(|e| format!("{e} (or `auto`)"))
}

/// The service's command-line options.
#[derive(clap::Args, Debug, Clone)]
pub struct LeRobotArgs {
    /// LeRobot robot clients: their control rate, which must match the robot's own
    /// `--fps`. A chunk's actions are stamped 1/fps apart, as by LeRobot's policy_server
    /// `--fps`.
    #[arg(long, env = "VLA_LEROBOT_FPS", default_value_t = 30.0, value_parser = positive_fps)]
    pub lerobot_fps: f64,
    /// LeRobot robot clients: seconds `GetActions` waits for an observation before it
    /// answers empty (policy_server's `--obs_queue_timeout`). Fractions allowed.
    #[arg(long, env = "VLA_LEROBOT_OBSERVATION_WAIT_SECS", default_value = "2",
          value_parser = crate::cli::values::positive_secs)]
    pub lerobot_observation_wait_secs: Duration,
    /// LeRobot robot clients: an observation whose joint state is within this L2
    /// distance (robot units) of the last one served is skipped unless the robot marks
    /// it `must_go`; 0 serves every observation. `auto`: 1.5 % of the spread of the
    /// policy's state statistics (about LeRobot's 1.0 on joint angles in degrees, 3 mm
    /// on the demo policy's metres); 0 for a policy without them.
    #[arg(long, env = "VLA_LEROBOT_SIMILAR_STATE", default_value = "auto",
          value_parser = similar_state)]
    pub lerobot_similar_state: SimilarState,
    /// LeRobot robot clients: `ROBOT_KEY=MODEL_KEY` (repeatable, or comma-separated in
    /// the env var): renames a robot's feature before it is matched to the model, as a
    /// `rename_map` would (LeRobot's robot_client sends none), e.g.
    /// `observation.images.front=observation.images.base_0_rgb`.
    #[arg(long = "lerobot-rename", env = "VLA_LEROBOT_RENAME", value_delimiter = ',',
          value_parser = rename_pair)]
    pub lerobot_rename: Vec<(String, String)>,
}

impl LeRobotArgs {
    /// The options for `model`; a robot's observation must arrive whole with at most
    /// `part_timeout` between its parts (the server's body-read timeout).
    pub fn options(&self, model: &ModelMetadata, part_timeout: Duration) -> Options {
        Options {
            dt: 1.0 / self.lerobot_fps,
            observation_wait: self.lerobot_observation_wait_secs,
            similar_state: self.lerobot_similar_state.threshold(model),
            rename: Arc::from(self.lerobot_rename.clone()),
            part_timeout,
        }
    }
}

fn rename_pair(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((from, to)) if !from.is_empty() && !to.is_empty() => Ok((from.into(), to.into())),
        _ => Err(format!("`{s}`: needs ROBOT_KEY=MODEL_KEY")),
    }
}

fn positive_fps(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if !(v.is_finite() && v > 0.0 && v <= 10_000.0) {
        return Err(format!("`{s}`: needs a rate in (0, 10000] Hz"));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(state_scale: Vec<f32>) -> ModelMetadata {
        ModelMetadata {
            name: "t".into(),
            variant: crate::model::Variant::Pi0,
            cameras: vec!["base_0_rgb".into()],
            image_size: 32,
            action_horizon: 4,
            action_dim: 4,
            state_dim: state_scale.len(),
            state_scale,
            max_prompt_tokens: 16,
            adaptor_fitted: false,
            two_step_mid_time: 0.5,
            action_steps: 4,
            tokenizer: "byte-level",
            weights: "seeded".into(),
            dtype: "f32",
            device: "cpu".into(),
        }
    }

    #[test]
    fn auto_fits_the_policys_state_units() {
        // The demo policy's state std (metres, and a gripper).
        let demo = model(vec![0.0708, 0.0583, 0.0336, 0.1558]);
        let t = SimilarState::Auto.threshold(&demo);
        assert!((0.002..0.004).contains(&t), "{t}");
        // Joint angles in degrees, spread as an SO-100 arm's: about LeRobot's 1.0.
        let arm = model(vec![20.0, 30.0, 30.0, 20.0, 40.0, 15.0]);
        let t = SimilarState::Auto.threshold(&arm);
        assert!((0.8..1.2).contains(&t), "{t}");
        // Nothing to go by: every observation is served.
        assert_eq!(SimilarState::Auto.threshold(&model(vec![])), 0.0);
        assert_eq!(SimilarState::Distance(1.0).threshold(&demo), 1.0);
    }

    #[test]
    fn the_flag_takes_auto_or_a_distance() {
        assert_eq!(similar_state("auto"), Ok(SimilarState::Auto));
        assert_eq!(similar_state("0.5"), Ok(SimilarState::Distance(0.5)));
        assert!(similar_state("-1").unwrap_err().contains("auto"));
    }
}
