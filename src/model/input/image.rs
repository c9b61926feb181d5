//! Camera images for the SigLIP tower: the checked RGB8 view of a request's frame, and
//! the patch flattening that turns the Conv2d patch embedding into a single matmul.
//! Resizing is the model family's business (`resize` for openpi, `lerobot::image`).

use crate::model::{ModelError, Result};

/// A borrowed RGB8 image in HWC order (row-major, 3 interleaved channels).
#[derive(Debug, Clone, Copy)]
pub struct ImageView<'a> {
    pub height: usize,
    pub width: usize,
    pub data: &'a [u8],
}

impl<'a> ImageView<'a> {
    /// Checks the buffer against the declared size. `field` is the request field the
    /// image came from (e.g. `images.base_0_rgb`) so the client learns which one is bad.
    pub fn new(height: usize, width: usize, data: &'a [u8], field: &str) -> Result<Self> {
        if height == 0 || width == 0 {
            return Err(ModelError::invalid(
                field,
                format!("image size must be non-zero, got {height}x{width}"),
            ));
        }
        // A hostile header could make h*w*3 overflow; treat that as a length mismatch
        // rather than wrapping around to a small "expected" length.
        let expected = height.checked_mul(width).and_then(|n| n.checked_mul(3));
        match expected {
            Some(expected) if expected == data.len() => Ok(Self {
                height,
                width,
                data,
            }),
            Some(expected) => Err(ModelError::invalid(
                field,
                format!(
                    "expected {expected} bytes for a {height}x{width} RGB8 image (h*w*3), got {}",
                    data.len()
                ),
            )),
            None => Err(ModelError::invalid(
                field,
                format!("image size {height}x{width} is too large"),
            )),
        }
    }
}

/// Appends the patches of a square RGB8 HWC image to `out` as rows of an
/// `[N, 3 * patch * patch]` matrix, N = (image_size / patch)^2. Patches are in row-major
/// grid order and each row is flattened as (channel, ky, kx) — the layout of a PyTorch
/// Conv2d weight `[width, 3, p, p]` — so `patches @ W.reshape(width, 3*p*p)^T + b` is the
/// stride-p conv patch embedding. Pixels map from u8 to [-1, 1] as `v / 255 * 2 - 1`.
pub fn patchify(square: &[u8], image_size: usize, patch: usize, out: &mut Vec<f32>) {
    debug_assert_eq!(square.len(), image_size * image_size * 3);
    // A 256-entry table keeps the normalisation bit-identical to the formula while
    // avoiding a divide per element.
    let mut lut = [0f32; 256];
    for (v, l) in lut.iter_mut().enumerate() {
        *l = v as f32 / 255.0 * 2.0 - 1.0;
    }
    patchify_with(image_size, patch, out, |i| lut[square[i] as usize]);
}

/// [`patchify`] for an image already in [-1, 1] (f32, HWC).
pub fn patchify_f32(square: &[f32], image_size: usize, patch: usize, out: &mut Vec<f32>) {
    debug_assert_eq!(square.len(), image_size * image_size * 3);
    patchify_with(image_size, patch, out, |i| square[i]);
}

/// The patch layout of [`patchify`]; `value(i)` is element `i` of the HWC image.
fn patchify_with(
    image_size: usize,
    patch: usize,
    out: &mut Vec<f32>,
    value: impl Fn(usize) -> f32,
) {
    assert!(
        patch > 0 && image_size.is_multiple_of(patch),
        "patchify: image size {image_size} is not a multiple of patch {patch}"
    );
    let grid = image_size / patch;
    out.reserve(grid * grid * 3 * patch * patch);
    for py in 0..grid {
        for px in 0..grid {
            for c in 0..3 {
                for ky in 0..patch {
                    let base = ((py * patch + ky) * image_size + px * patch) * 3 + c;
                    out.extend((0..patch).map(|kx| value(base + kx * 3)));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm(v: u8) -> f32 {
        v as f32 / 255.0 * 2.0 - 1.0
    }

    #[test]
    fn view_rejects_bad_length_naming_field() {
        let data = vec![0u8; 10];
        let err = ImageView::new(2, 2, &data, "images.base_0_rgb").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("images.base_0_rgb"), "{msg}");
        assert!(msg.contains("12") && msg.contains("10"), "{msg}");
        assert!(
            matches!(err, ModelError::InvalidInput { ref field, .. } if field == "images.base_0_rgb")
        );
    }

    #[test]
    fn view_rejects_zero_size_and_overflow() {
        let err = ImageView::new(0, 4, &[], "images.left_wrist_0_rgb").unwrap_err();
        assert!(err.to_string().contains("images.left_wrist_0_rgb"));
        assert!(ImageView::new(4, 0, &[], "f").is_err());
        assert!(ImageView::new(usize::MAX, 2, &[], "f").is_err());
        let ok = vec![1u8; 2 * 3 * 3];
        let v = ImageView::new(2, 3, &ok, "f").unwrap();
        assert_eq!((v.height, v.width, v.data.len()), (2, 3, 18));
    }

    #[test]
    fn patchify_order_is_grid_then_channel_ky_kx() {
        // 4x4 image, patch 2: pixel (y, x, c) holds y*16 + x*4 + c.
        let data: Vec<u8> = (0..4)
            .flat_map(|y| (0..4).flat_map(move |x| (0..3).map(move |c| (y * 16 + x * 4 + c) as u8)))
            .collect();
        let mut out = vec![99.0]; // appends, does not overwrite
        patchify(&data, 4, 2, &mut out);
        assert_eq!(out.len(), 1 + 4 * 12);
        assert_eq!(out[0], 99.0);
        let rows = &out[1..];
        // Patch 1 is grid (py=0, px=1): channel 0 is pixels (0,2),(0,3),(1,2),(1,3).
        let want_p1_c0 = [8u8, 12, 24, 28].map(norm);
        assert_eq!(&rows[12..16], &want_p1_c0);
        // Patch 2 is (py=1, px=0); its channel-2 block starts at feature 8: (2,0),(2,1),(3,0),(3,1).
        let want_p2_c2 = [34u8, 38, 50, 54].map(norm);
        assert_eq!(&rows[24 + 8..24 + 12], &want_p2_c2);
        // Full check against the index formula.
        for n in 0..4 {
            let (py, px) = (n / 2, n % 2);
            for c in 0..3 {
                for ky in 0..2 {
                    for kx in 0..2 {
                        let (y, x) = (py * 2 + ky, px * 2 + kx);
                        let f = c * 4 + ky * 2 + kx;
                        assert_eq!(rows[n * 12 + f], norm((y * 16 + x * 4 + c) as u8));
                    }
                }
            }
        }
    }

    #[test]
    fn patchify_matmul_equals_direct_conv() {
        // A stride-p conv computed straight from the HWC image must equal the matmul
        // of the patch rows with the flattened [out, 3, p, p] weight.
        let (s, p, width) = (6, 3, 2);
        let data: Vec<u8> = (0..s * s * 3).map(|i| (i * 37 % 251) as u8).collect();
        let weight: Vec<f32> = (0..width * 3 * p * p)
            .map(|i| ((i * 13 % 7) as f32 - 3.0) * 0.1)
            .collect();
        let mut rows = Vec::new();
        patchify(&data, s, p, &mut rows);
        let k = 3 * p * p;
        let g = s / p;
        for n in 0..g * g {
            for o in 0..width {
                let mm: f32 = (0..k).map(|f| rows[n * k + f] * weight[o * k + f]).sum();
                let mut conv = 0f32;
                for c in 0..3 {
                    for ky in 0..p {
                        for kx in 0..p {
                            let (y, x) = ((n / g) * p + ky, (n % g) * p + kx);
                            let w = weight[((o * 3 + c) * p + ky) * p + kx];
                            conv += w * norm(data[(y * s + x) * 3 + c]);
                        }
                    }
                }
                assert!(
                    (mm - conv).abs() < 1e-5,
                    "patch {n} out {o}: {mm} vs {conv}"
                );
            }
        }
    }

    #[test]
    fn patchify_value_range() {
        let mut out = Vec::new();
        patchify(
            &[0, 255, 0, 255, 0, 255, 0, 0, 0, 255, 255, 255],
            2,
            1,
            &mut out,
        );
        assert_eq!(out[0], -1.0);
        assert_eq!(out[1], 1.0);
        assert!(out.iter().all(|&v| (-1.0..=1.0).contains(&v)));
    }
}
