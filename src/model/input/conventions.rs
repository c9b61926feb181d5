//! The families' conventions for a request: openpi's and LeRobot's prompt text and
//! frame resizing.

use crate::model::config::{Variant, VisionConfig};
use crate::model::input::image::{patchify, patchify_f32, ImageView};
use crate::model::input::tokenizer::{lerobot_pi0_prompt, pi05_prompt, pi0_prompt};

/// Whose conventions turn a prompt into text and a camera frame into the model's square.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preprocessing {
    /// openpi: the prompt trimmed, `_` and newlines as spaces, then a newline (pi0);
    /// frames resized as openpi-client does, with PIL's filter (`resize::resize_with_pad`).
    Openpi,
    /// LeRobot: its pi0 preprocessor passes the task as given, with a newline appended
    /// when it has none (its pi0.5 one cleans the task as openpi does); frames resized
    /// as `resize_with_pad_torch` does (`resize_torch::resize_with_pad`).
    LeRobot,
    /// LeRobot's SmolVLA: the task with a newline appended when it has none, as its pi0;
    /// frames resized as its `resize_with_pad` does, padded on the left and top.
    SmolVla,
}

impl Preprocessing {
    /// Appends the patch rows of one frame, resized to the model's square.
    pub(crate) fn patches(self, img: &ImageView, v: &VisionConfig, out: &mut Vec<f32>) {
        match self {
            Preprocessing::Openpi => {
                let square = crate::model::input::resize::resize_with_pad(img, v.image_size);
                patchify(&square, v.image_size, v.patch_size, out);
            }
            Preprocessing::LeRobot => {
                let square = crate::model::input::resize_torch::resize_with_pad(img, v.image_size);
                patchify_f32(&square, v.image_size, v.patch_size, out);
            }
            Preprocessing::SmolVla => {
                use crate::model::input::resize_torch::{resize_with_pad_at, Pad};
                let square = resize_with_pad_at(img, v.image_size, Pad::TopLeft);
                patchify_f32(&square, v.image_size, v.patch_size, out);
            }
        }
    }

    /// The prompt text; `state` is in model units, before padding (pi0.5 writes exactly
    /// these values, as openpi and LeRobot do: both tokenize before padding the state).
    pub(crate) fn prompt(self, variant: Variant, task: &str, state: &[f32]) -> String {
        match (variant, self) {
            (Variant::Pi0, Preprocessing::LeRobot) | (Variant::SmolVla, _) => {
                lerobot_pi0_prompt(task)
            }
            (Variant::Pi0, _) => pi0_prompt(task),
            (Variant::Pi05, _) => pi05_prompt(task, state),
        }
    }
}
