//! A robot's `RemotePolicyConfig` resolved against the loaded model: which observation
//! keys are the state (in the order of `observation.state`'s names), which camera arrays
//! go to which model camera (after `rename_map`), how many actions a chunk carries.
//! Everything the setup can check is checked once, when it arrives.

use std::collections::HashMap;

use super::pickle::{ObsValue, Observation, PolicySetup};
use crate::engine::{clipped, ActRequest, EngineError, ReuseOverride};
use crate::model::{ModelMetadata, OwnedObservation};
use crate::transport::convert::{decode_images, invalid, EncodedImage, ImageBudget, ImageEncoding};
use crate::transport::wire::WireName;

const STATE: &str = "observation.state";
const IMAGES: &str = "observation.images.";
const FEATURES: &str = "RemotePolicyConfig.lerobot_features";

/// One robot's resolved setup.
#[derive(Debug, Clone)]
pub struct Setup {
    pub policy_type: String,
    /// Reported, never loaded: the server serves the model it was started with.
    pub pretrained_name_or_path: String,
    /// Actions per chunk: the robot's `actions_per_chunk`, at most the model's horizon.
    pub actions_per_chunk: usize,
    /// Motor keys (`shoulder_pan.pos`), concatenated in order into the state.
    pub state_keys: Vec<String>,
    /// (the robot's camera key, the model camera it feeds).
    pub cameras: Vec<(String, String)>,
    /// The device the robot asks the policy to run on (reported: the server runs on its
    /// own).
    pub device: String,
}

impl Setup {
    /// Resolves `cfg`; `camera_slot` tells which model camera a name answers to.
    pub fn new(
        cfg: PolicySetup,
        model: &ModelMetadata,
        camera_slot: &dyn Fn(&str) -> Option<usize>,
    ) -> Result<Setup, EngineError> {
        if cfg.policy_type != model.variant.wire_name() {
            return Err(invalid(
                "RemotePolicyConfig.policy_type",
                format!(
                    "this server serves a {} model ({}), not {:?}",
                    model.variant.wire_name(),
                    model.name,
                    cfg.policy_type
                ),
            ));
        }
        if cfg.actions_per_chunk < 1 {
            return Err(invalid(
                "RemotePolicyConfig.actions_per_chunk",
                format!("{} is not a positive count", cfg.actions_per_chunk),
            ));
        }
        // By key, the first rename of a key winning: a robot's map may be long, and each
        // of its features is looked up.
        let mut renames: HashMap<&str, &str> = HashMap::with_capacity(cfg.rename_map.len());
        for (from, to) in &cfg.rename_map {
            renames.entry(from).or_insert(to);
        }
        let renamed = |key: &str| renames.get(key).map_or(key, |to| to).to_string();
        let mut state_keys = Vec::new();
        let mut cameras: Vec<(String, String)> = Vec::new();
        let mut slots = Vec::new();
        for (key, f) in &cfg.lerobot_features {
            let at = format!("{FEATURES}[{key:?}]");
            if key == STATE {
                if f.names.len() > model.state_dim {
                    return Err(invalid(
                        format!("{at}.names"),
                        format!(
                            "{} motors; the model takes a state of at most {}",
                            f.names.len(),
                            model.state_dim
                        ),
                    ));
                }
                state_keys = f.names.clone();
                continue;
            }
            if !matches!(f.dtype.as_str(), "image" | "video") {
                continue; // other features (an environment state) the policy does not take
            }
            let Some(raw) = key.strip_prefix(IMAGES) else {
                return Err(invalid(at, format!("a camera feature not under {IMAGES}")));
            };
            if f.shape.len() != 3 || f.shape[2] != 3 {
                return Err(invalid(
                    format!("{at}.shape"),
                    format!("{:?} is not an RGB image (height, width, 3)", f.shape),
                ));
            }
            let target = renamed(key);
            let short = target.strip_prefix(IMAGES).unwrap_or(&target).to_string();
            let (name, slot) = match (camera_slot(&target), camera_slot(&short)) {
                (Some(s), _) => (target, s),
                (None, Some(s)) => (short, s),
                (None, None) => {
                    return Err(invalid(
                        at,
                        format!(
                            "{:?} is none of the model's cameras ({}); map it to one by \
                             starting the server with --lerobot-rename {}=<camera>",
                            clipped(&target, 80),
                            model.cameras.join(", "),
                            clipped(key, 80)
                        ),
                    ))
                }
            };
            if slots.contains(&slot) {
                return Err(invalid(
                    at,
                    format!("a second camera for the model's {name:?}"),
                ));
            }
            slots.push(slot);
            cameras.push((raw.to_string(), name));
        }
        Ok(Setup {
            policy_type: cfg.policy_type,
            pretrained_name_or_path: cfg.pretrained_name_or_path,
            actions_per_chunk: (cfg.actions_per_chunk as usize).min(model.action_horizon),
            state_keys,
            cameras,
            device: cfg.device,
        })
    }

    /// The robot's joint state, in `observation.state` order.
    fn state(&self, obs: &Observation) -> Result<Vec<f32>, EngineError> {
        self.state_keys
            .iter()
            .map(|k| match obs.get(k) {
                Some(ObsValue::Number(x)) => Ok(*x as f32),
                None => Err(invalid(field(k), "missing")),
                Some(v) => Err(invalid(
                    field(k),
                    format!("expected a number, got {}", kind(v)),
                )),
            })
            .collect()
    }

    /// The Act of one observation: the state, each camera's array, the task as prompt.
    pub fn request(
        &self,
        obs: Observation,
        budget: &ImageBudget<'_>,
    ) -> Result<ActRequest, EngineError> {
        let state = self.state(&obs)?;
        let prompt = match obs.get("task") {
            None => String::new(),
            Some(ObsValue::Text(t)) => t.to_string(),
            Some(v) => {
                return Err(invalid(
                    field("task"),
                    format!("expected a string, got {}", kind(v)),
                ))
            }
        };
        let mut values = obs.values;
        let mut images = Vec::with_capacity(self.cameras.len());
        for (key, camera) in &self.cameras {
            let at = field(key);
            let array = match values.iter().position(|(k, _)| k == key) {
                Some(i) => match values.swap_remove(i).1 {
                    ObsValue::Array(a) => a,
                    v => return Err(invalid(at, format!("expected an image, got {}", kind(&v)))),
                },
                None => return Err(invalid(at, "missing")),
            };
            let [h, w, 3] = array.shape[..] else {
                return Err(invalid(
                    format!("{at}.shape"),
                    format!("{:?} is not (height, width, 3)", array.shape),
                ));
            };
            if array.dtype != "|u1" {
                return Err(invalid(
                    format!("{at}.dtype"),
                    format!("{} (images are uint8)", array.dtype),
                ));
            }
            if h.checked_mul(w).and_then(|n| n.checked_mul(3)) != Some(array.data.len()) {
                return Err(invalid(
                    at,
                    format!("{} bytes for a {h}x{w}x3 image", array.data.len()),
                ));
            }
            images.push((
                camera.clone(),
                EncodedImage {
                    encoding: ImageEncoding::Rgb8,
                    height: h,
                    width: w,
                    // The one copy of a camera's bytes out of the pickle's.
                    bytes: array.data.to_vec(),
                },
            ));
        }
        let images = decode_images(images, budget, |img, _| Ok(img))?;
        Ok(ActRequest {
            observation: OwnedObservation {
                images,
                state,
                prompt,
            },
            sampler: None,
            seed: None,
            noise: None,
            reuse: ReuseOverride::Default,
            llm_reuse: None,
            rtc: None,
            executed: None,
        })
    }
}

/// A key of the robot's observation dict, as an error names it.
fn field(key: &str) -> String {
    format!("TimedObservation.observation[{key:?}]")
}

fn kind(v: &ObsValue) -> &'static str {
    match v {
        ObsValue::Number(_) => "a number",
        ObsValue::Array(_) => "a numpy array",
        ObsValue::Text(_) => "a string",
        ObsValue::Other(k) => k,
    }
}
