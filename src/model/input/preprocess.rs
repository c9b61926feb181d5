//! Request preparation: an observation checked and turned into the model's inputs
//! (image patches, the state, prompt token ids) by the conventions of the family the
//! model comes from. [`Preprocessor`] holds those conventions, chosen once at load.

use candle_core::{Device, Tensor};

use crate::model::config::{camera_answers_to, ModelConfig, Variant, VisionConfig};
use crate::model::error::{ModelError, Result};
use crate::model::input::conventions::Preprocessing;
use crate::model::input::image::ImageView;
use crate::model::input::robot_io::RobotIo;
use crate::model::input::tokenizer::PromptTokenizer;

/// One request's inputs: RGB8 HWC images by camera name (a model camera without an image
/// is masked out, as pi0 does), the robot state and the instruction.
pub struct Observation<'a> {
    pub images: Vec<(&'a str, ImageView<'a>)>,
    pub state: &'a [f32],
    pub prompt: &'a str,
}

/// An observation that owns its buffers, for queues, recorded
/// calibration data and synthetic streams.
#[derive(Debug, Clone)]
pub struct OwnedObservation {
    /// (camera, height, width, RGB8 HWC bytes).
    pub images: Vec<(String, usize, usize, Vec<u8>)>,
    pub state: Vec<f32>,
    pub prompt: String,
}

impl OwnedObservation {
    pub fn view(&self) -> Result<Observation<'_>> {
        let images = self
            .images
            .iter()
            .map(|(cam, h, w, data)| {
                Ok((
                    cam.as_str(),
                    ImageView::new(*h, *w, data, &format!("images.{cam}"))?,
                ))
            })
            .collect::<Result<_>>()?;
        Ok(Observation {
            images,
            state: &self.state,
            prompt: &self.prompt,
        })
    }
}

/// An observation checked and converted for the model.
pub struct Prepared {
    /// [cameras * tokens, 3 * patch * patch] in [-1, 1].
    pub patches: Tensor,
    pub cameras: Vec<String>,
    pub sizes: Vec<(usize, usize)>,
    /// Zero-padded to the model's state dimension.
    pub state: Vec<f32>,
    pub token_ids: Vec<u32>,
    pub prompt_truncated: bool,
}

/// What a client's state is, and so how it becomes the model's.
#[derive(Debug, Clone)]
enum StateInput {
    /// Already in model units, at most the model's length.
    Model,
    /// In the robot's units and of its length: a LeRobot policy normalises it.
    Robot(RobotIo),
}

/// The model family's conventions for requests: which resize, which prompt format,
/// which cameras (and the names they answer to), and how the state is checked and
/// brought to model units.
#[derive(Debug, Clone)]
pub struct Preprocessor {
    family: Preprocessing,
    variant: Variant,
    vision: VisionConfig,
    cameras: Vec<String>,
    /// (another name, camera): robot keys a LeRobot preprocessor renames to a camera.
    camera_aliases: Vec<(String, String)>,
    state: StateInput,
    /// The model's state length; shorter states are zero-padded to it.
    state_dim: usize,
    max_prompt_tokens: usize,
}

impl Preprocessor {
    /// openpi's conventions for a model in its own units (`io` None), or the robot's
    /// side of a LeRobot policy with the conventions its processors use.
    pub fn new(cfg: &ModelConfig, io: Option<&RobotIo>) -> Preprocessor {
        // SmolVLA has one convention, LeRobot's, whoever serves it.
        let family = match cfg.variant {
            Variant::SmolVla => Preprocessing::SmolVla,
            _ => io.map_or(Preprocessing::Openpi, |io| io.preprocessing),
        };
        Preprocessor {
            family,
            variant: cfg.variant,
            vision: cfg.vision.clone(),
            cameras: cfg.cameras.clone(),
            camera_aliases: io.map(|io| io.camera_aliases.clone()).unwrap_or_default(),
            state: io.map_or(StateInput::Model, |io| StateInput::Robot(io.clone())),
            state_dim: cfg.state_dim,
            max_prompt_tokens: cfg.max_prompt_tokens,
        }
    }

    pub fn family(&self) -> Preprocessing {
        self.family
    }

    /// The slot of a camera by its name. A LeRobot camera `observation.images.X` also
    /// answers to `X`, and to the robot's keys its preprocessor renames to it (and their
    /// short names).
    pub fn camera_slot(&self, name: &str) -> Option<usize> {
        let named = |full: &str| camera_answers_to(full, name);
        let cams = &self.cameras;
        cams.iter().position(|c| named(c)).or_else(|| {
            let (_, cam) = self.camera_aliases.iter().find(|(alias, _)| named(alias))?;
            cams.iter().position(|c| c == cam)
        })
    }

    /// Each model camera's image, if the observation has one.
    fn by_camera<'o>(&self, obs: &'o Observation) -> Result<Vec<Option<&'o ImageView<'o>>>> {
        let mut by_camera = vec![None; self.cameras.len()];
        for (name, img) in &obs.images {
            let slot = self.camera_slot(name).ok_or_else(|| {
                ModelError::invalid(
                    format!("images.{name}"),
                    format!(
                        "unknown camera (the model's cameras are {})",
                        self.cameras.join(", ")
                    ),
                )
            })?;
            if by_camera[slot].replace(img).is_some() {
                return Err(ModelError::invalid(
                    format!("images.{name}"),
                    "camera given twice",
                ));
            }
        }
        if by_camera.iter().all(Option::is_none) {
            return Err(ModelError::invalid(
                "images",
                format!(
                    "no image for any of the model's cameras ({})",
                    self.cameras.join(", ")
                ),
            ));
        }
        Ok(by_camera)
    }

    /// The client's state in model units, not yet padded.
    fn model_state(&self, state: &[f32]) -> Result<Vec<f32>> {
        if let Some(i) = state.iter().position(|x| !x.is_finite()) {
            return Err(ModelError::invalid(
                format!("state[{i}]"),
                format!("{} is not finite", state[i]),
            ));
        }
        match &self.state {
            StateInput::Robot(io) => io.normalize_state(state),
            StateInput::Model if state.len() > self.state_dim => Err(ModelError::invalid(
                "state",
                format!(
                    "{} values, the model takes at most {}",
                    state.len(),
                    self.state_dim
                ),
            )),
            StateInput::Model => Ok(state.to_vec()),
        }
    }

    /// Validates an observation and converts it for the model. Errors name the field.
    pub fn prepare(
        &self,
        obs: &Observation,
        tokenizer: &PromptTokenizer,
        device: &Device,
    ) -> Result<Prepared> {
        let by_camera = self.by_camera(obs)?;
        let v = &self.vision;
        let mut patches = Vec::new();
        let (mut cameras, mut sizes) = (Vec::new(), Vec::new());
        for (name, img) in self.cameras.iter().zip(&by_camera) {
            let Some(img) = img else { continue };
            self.family.patches(img, v, &mut patches);
            cameras.push(name.clone());
            sizes.push((img.height, img.width));
        }
        let rows = cameras.len() * v.tokens_per_image();
        let patches = Tensor::from_vec(patches, (rows, v.patch_features()), device)?;

        let mut state = self.model_state(obs.state)?;
        let text = self.family.prompt(self.variant, obs.prompt, &state);
        state.resize(self.state_dim, 0.0);
        let tokens = tokenizer.encode(&text, self.max_prompt_tokens)?;
        if tokens.ids.is_empty() {
            return Err(ModelError::invalid("prompt", "tokenizes to no tokens"));
        }
        Ok(Prepared {
            patches,
            cameras,
            sizes,
            state,
            token_ids: tokens.ids,
            prompt_truncated: tokens.truncated,
        })
    }
}

#[cfg(test)]
#[path = "preprocess_tests.rs"]
mod tests;
