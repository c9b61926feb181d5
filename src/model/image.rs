//! Camera image preprocessing for the SigLIP tower: openpi's resize-with-pad, and the
//! patch flattening that turns the Conv2d patch embedding into a single matmul.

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

/// Resizes to fit a `target` × `target` square keeping the aspect ratio, then pads with
/// black, as openpi does before the SigLIP tower. Returns `target * target * 3` bytes.
pub fn resize_with_pad(img: &ImageView, target: usize) -> Vec<u8> {
    assert!(target > 0, "resize_with_pad: target must be non-zero");
    let (h, w) = (img.height, img.width);
    // The common case (the client already sends 224 × 224) must not pay for filtering,
    // and must be bit-exact so cached vision tokens stay valid across frames.
    if h == target && w == target {
        return img.data.to_vec();
    }
    let (rh, rw) = scaled_size(h, w, target);
    let resized;
    let content: &[u8] = if (rh, rw) == (h, w) {
        img.data
    } else {
        resized = resize_rgb(img.data, h, w, rh, rw);
        &resized
    };
    // Floor division puts the odd row/column of padding at the bottom/right, as openpi.
    let top = (target - rh) / 2;
    let left = (target - rw) / 2;
    let mut out = vec![0u8; target * target * 3];
    for y in 0..rh {
        let dst = ((top + y) * target + left) * 3;
        out[dst..dst + rw * 3].copy_from_slice(&content[y * rw * 3..(y + 1) * rw * 3]);
    }
    out
}

/// Size after scaling the longer side to `target`: round(side * target / longest),
/// at least 1. Integer arithmetic so the longer side comes out exactly `target`.
fn scaled_size(h: usize, w: usize, target: usize) -> (usize, usize) {
    let longest = h.max(w);
    let scale = |side: usize| ((side * target * 2 + longest) / (2 * longest)).clamp(1, target);
    (scale(h), scale(w))
}

/// One output coordinate's filter: the first input index and normalised weights.
struct Taps {
    start: usize,
    weights: Vec<f32>,
}

/// Triangle ("bilinear") filter taps along one axis, with half-pixel centres: output
/// pixel `o` sits at input coordinate `(o + 0.5) * in / out`. When upsampling the
/// support is one input pixel, which is exactly align_corners=false bilinear with edge
/// clamping (PyTorch, PIL). When downsampling the support widens by the scale factor,
/// as PIL's BILINEAR and jax.image.resize (both used by openpi) do, so a 640-wide camera
/// frame is averaged rather than aliased. Weights are renormalised over in-range pixels,
/// which is what produces the clamping at the borders.
fn filter_taps(in_len: usize, out_len: usize) -> Vec<Taps> {
    let scale = in_len as f64 / out_len as f64;
    let support = scale.max(1.0);
    (0..out_len)
        .map(|o| {
            let centre = (o as f64 + 0.5) * scale;
            let lo = (centre - support).floor().max(0.0) as usize;
            let hi = ((centre + support).ceil() as usize).min(in_len);
            let raw: Vec<f64> = (lo..hi)
                .map(|i| (1.0 - ((i as f64 + 0.5 - centre) / support).abs()).max(0.0))
                .collect();
            // The nearest pixel centre is within half a pixel, so the sum is >= 0.5.
            let sum: f64 = raw.iter().sum();
            Taps {
                start: lo,
                weights: raw.iter().map(|w| (w / sum) as f32).collect(),
            }
        })
        .collect()
}

/// Separable resize of an RGB8 HWC buffer. The intermediate stays in f32 so there is a
/// single rounding at the end.
fn resize_rgb(src: &[u8], h: usize, w: usize, oh: usize, ow: usize) -> Vec<u8> {
    let xtaps = filter_taps(w, ow);
    let ytaps = filter_taps(h, oh);

    // Horizontal pass: h rows of ow pixels.
    let mut tmp = vec![0f32; h * ow * 3];
    for y in 0..h {
        let row = &src[y * w * 3..(y + 1) * w * 3];
        let out_row = &mut tmp[y * ow * 3..(y + 1) * ow * 3];
        for (ox, taps) in xtaps.iter().enumerate() {
            let mut acc = [0f32; 3];
            for (k, &wt) in taps.weights.iter().enumerate() {
                let p = (taps.start + k) * 3;
                acc[0] += wt * row[p] as f32;
                acc[1] += wt * row[p + 1] as f32;
                acc[2] += wt * row[p + 2] as f32;
            }
            out_row[ox * 3..ox * 3 + 3].copy_from_slice(&acc);
        }
    }

    // Vertical pass: whole rows at a time, which the compiler vectorises.
    let row_len = ow * 3;
    let mut acc = vec![0f32; row_len];
    let mut out = vec![0u8; oh * row_len];
    for (oy, taps) in ytaps.iter().enumerate() {
        acc.iter_mut().for_each(|a| *a = 0.0);
        for (k, &wt) in taps.weights.iter().enumerate() {
            let y = taps.start + k;
            for (a, &v) in acc.iter_mut().zip(&tmp[y * row_len..(y + 1) * row_len]) {
                *a += wt * v;
            }
        }
        for (o, &a) in out[oy * row_len..(oy + 1) * row_len].iter_mut().zip(&acc) {
            *o = a.round().clamp(0.0, 255.0) as u8;
        }
    }
    out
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
    fn exact_size_is_identity() {
        let data: Vec<u8> = (0..4 * 4 * 3).map(|i| (i * 7 % 256) as u8).collect();
        let v = ImageView::new(4, 4, &data, "f").unwrap();
        assert_eq!(resize_with_pad(&v, 4), data);
    }

    #[test]
    fn wide_image_pads_top_and_bottom() {
        // 2x4 into 4x4: no scaling needed, one black row above and below.
        let data: Vec<u8> = (0..2 * 4 * 3).map(|i| 10 + i as u8).collect();
        let v = ImageView::new(2, 4, &data, "f").unwrap();
        let out = resize_with_pad(&v, 4);
        assert_eq!(out.len(), 4 * 4 * 3);
        assert!(out[..12].iter().all(|&b| b == 0));
        assert_eq!(&out[12..36], &data[..]);
        assert!(out[36..].iter().all(|&b| b == 0));
    }

    #[test]
    fn odd_padding_goes_bottom_and_right() {
        // 3x8 into 8x8: 5 rows of padding, 2 on top and 3 at the bottom.
        let data = vec![200u8; 3 * 8 * 3];
        let v = ImageView::new(3, 8, &data, "f").unwrap();
        let out = resize_with_pad(&v, 8);
        let row_is = |y: usize, val: u8| out[y * 24..(y + 1) * 24].iter().all(|&b| b == val);
        assert!(row_is(0, 0) && row_is(1, 0));
        assert!(row_is(2, 200) && row_is(3, 200) && row_is(4, 200));
        assert!(row_is(5, 0) && row_is(6, 0) && row_is(7, 0));
        // Tall 8x3: columns 2..5 hold content, columns 0,1 and 5,6,7 are black.
        let v = ImageView::new(8, 3, &data, "f").unwrap();
        let out = resize_with_pad(&v, 8);
        for y in 0..8 {
            for x in 0..8 {
                let want = if (2..5).contains(&x) { 200 } else { 0 };
                assert_eq!(out[(y * 8 + x) * 3], want, "({y},{x})");
            }
        }
    }

    #[test]
    fn constant_colour_survives_scaling() {
        let colour = [10u8, 128, 250];
        for (h, w, target) in [(6, 12, 8), (3, 5, 16), (480, 640, 224)] {
            let data: Vec<u8> = (0..h * w).flat_map(|_| colour).collect();
            let v = ImageView::new(h, w, &data, "f").unwrap();
            let out = resize_with_pad(&v, target);
            let (rh, rw) = scaled_size(h, w, target);
            let (top, left) = ((target - rh) / 2, (target - rw) / 2);
            for y in 0..target {
                for x in 0..target {
                    let inside = (top..top + rh).contains(&y) && (left..left + rw).contains(&x);
                    let want = if inside { colour } else { [0; 3] };
                    let p = (y * target + x) * 3;
                    assert_eq!(&out[p..p + 3], &want, "{h}x{w}->{target} at ({y},{x})");
                }
            }
        }
    }

    #[test]
    fn scaled_size_rounds_and_keeps_longest_side() {
        assert_eq!(scaled_size(480, 640, 224), (168, 224));
        assert_eq!(scaled_size(640, 480, 224), (224, 168));
        assert_eq!(scaled_size(1, 1000, 224), (1, 224)); // clamped to at least 1
        assert_eq!(scaled_size(3, 5, 16), (10, 16)); // 9.6 rounds to 10
    }

    #[test]
    fn bilinear_upsample_2x2_to_4x4_half_pixel() {
        // Along each axis the half-pixel weights for 2 -> 4 are (1,0), (.75,.25),
        // (.25,.75), (0,1). Channel 0 = [[0,80],[160,240]] gives 80*fx + 160*fy;
        // channel 1 = [[0,0],[0,160]] gives 160*fx*fy; channel 2 is constant.
        let data = [0, 0, 7, 80, 0, 7, 160, 0, 7, 240, 160, 7];
        let v = ImageView::new(2, 2, &data, "f").unwrap();
        let out = resize_with_pad(&v, 4);
        let c0 = [
            [0, 20, 60, 80],
            [40, 60, 100, 120],
            [120, 140, 180, 200],
            [160, 180, 220, 240],
        ];
        let c1 = [
            [0, 0, 0, 0],
            [0, 10, 30, 40],
            [0, 30, 90, 120],
            [0, 40, 120, 160],
        ];
        for y in 0..4 {
            for x in 0..4 {
                let p = (y * 4 + x) * 3;
                assert_eq!(out[p..p + 3], [c0[y][x], c1[y][x], 7], "({y},{x})");
            }
        }
    }

    #[test]
    fn downsample_averages_with_widened_triangle() {
        // 1x4 -> 1x2, scale 2: output 0 is centred at 1.0 with weights .75,.75,.25 over
        // pixels 0..3 (normalised by 1.75); output 1 at 3.0 with .25,.75,.75 over 1..4.
        let row = [0u8, 70, 140, 210];
        let data: Vec<u8> = row.iter().flat_map(|&v| [v, v, v]).collect();
        let out = resize_rgb(&data, 1, 4, 1, 2);
        assert_eq!(out, vec![50, 50, 50, 160, 160, 160]);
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
