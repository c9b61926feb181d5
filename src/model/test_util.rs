//! Tensor comparisons shared by the model's tests.

use candle_core::Tensor;

/// max |a - b| over all elements.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}

/// max |a - b| relative to max |b|.
pub fn max_rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    let scale: f32 = b.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    max_abs_diff(a, b) / scale
}

/// Bytes of the committed chunk a `tiny` session keeps (RTC): 10 actions x 8 in robot
/// and model units, f32, and the prompt's digest.
pub fn tiny_committed_bytes() -> usize {
    10 * 8 * 2 * 4 + crate::model::input::prompt_digest::PromptDigest::size_bytes()
}

/// Bytes of the reuse key a `tiny` session keeps beside its ViT cache, with both
/// cameras: the prompt's digest, the camera names and the two image sizes.
pub fn tiny_key_bytes() -> usize {
    crate::model::input::prompt_digest::PromptDigest::size_bytes()
        + "base_0_rgb".len()
        + "left_wrist_0_rgb".len()
        + 2 * std::mem::size_of::<(usize, usize)>()
}
