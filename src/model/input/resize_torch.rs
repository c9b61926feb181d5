//! LeRobot's resize-with-pad for pi0 / pi0.5 (`resize_with_pad_torch`) and SmolVLA
//! (`resize_with_pad`, the same resize with the padding on the left and top): bilinear
//! interpolation of the [0, 1] float image with half-pixel centres, edge clamping and no
//! antialiasing (PyTorch's `F.interpolate(mode="bilinear", align_corners=False)`), to
//! sizes rounded down, then centred zero padding. It differs from openpi's resize
//! (`crate::model::input::resize::resize_with_pad`: the same sizes and padding, but PIL's
//! widening filter in fixed point with u8 output) whenever a camera's frames are not
//! already at the model's resolution.

use crate::model::input::image::ImageView;

/// One axis's source pixels and weights for each output pixel, as PyTorch computes them
/// in f32: `src = max(scale * (o + 0.5) - 0.5, 0)`, `scale = in / out`.
fn taps(in_len: usize, out_len: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = in_len as f32 / out_len as f32;
    (0..out_len)
        .map(|o| {
            let src = (scale * (o as f32 + 0.5) - 0.5).max(0.0);
            let i0 = src as usize;
            let i1 = if i0 + 1 < in_len { i0 + 1 } else { i0 };
            let l1 = src - i0 as f32;
            (i0, i1, 1.0 - l1, l1)
        })
        .collect()
}

/// Where the padding goes: centred (pi0's `resize_with_pad_torch`, openpi's
/// convention), or all on the left and top (SmolVLA's `resize_with_pad`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pad {
    Centred,
    TopLeft,
}

/// `target * target * 3` values in [-1, 1] (HWC), as LeRobot's pi0 feeds SigLIP.
pub fn resize_with_pad(img: &ImageView, target: usize) -> Vec<f32> {
    resize_with_pad_at(img, target, Pad::Centred)
}

/// [`resize_with_pad`] with the padding at `pad`. SmolVLA's resize skips the clamp to
/// [0, 1] pi0's applies, which bilinear weights of [0, 1] pixels never leave anyway.
pub fn resize_with_pad_at(img: &ImageView, target: usize, pad: Pad) -> Vec<f32> {
    let (h, w) = (img.height, img.width);
    let unit = |v: u8| v as f32 / 255.0;
    let mut out = vec![0f32; target * target * 3];
    if (h, w) == (target, target) {
        // LeRobot skips the resize at the model's resolution.
        for (o, &v) in out.iter_mut().zip(img.data) {
            *o = unit(v) * 2.0 - 1.0;
        }
        return out;
    }
    // ratio = max(w / target, h / target); sizes are int(side / ratio), in f64 as Python.
    let ratio = (w as f64 / target as f64).max(h as f64 / target as f64);
    let rh = ((h as f64 / ratio) as usize).clamp(1, target);
    let rw = ((w as f64 / ratio) as usize).clamp(1, target);
    let (ty, tx) = (taps(h, rh), taps(w, rw));
    let (top, left) = match pad {
        Pad::Centred => ((target - rh) / 2, (target - rw) / 2),
        Pad::TopLeft => (target - rh, target - rw),
    };
    out.iter_mut().for_each(|v| *v = -1.0);
    let px = |y: usize, x: usize, c: usize| unit(img.data[(y * w + x) * 3 + c]);
    for (oy, &(y0, y1, hy0, hy1)) in ty.iter().enumerate() {
        for (ox, &(x0, x1, wx0, wx1)) in tx.iter().enumerate() {
            for c in 0..3 {
                let v = hy0 * (wx0 * px(y0, x0, c) + wx1 * px(y0, x1, c))
                    + hy1 * (wx0 * px(y1, x0, c) + wx1 * px(y1, x1, c));
                out[((top + oy) * target + left + ox) * 3 + c] = v.clamp(0.0, 1.0) * 2.0 - 1.0;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn native_size_is_only_scaled_to_unit_range() {
        let data = [0u8, 255, 51, 0, 0, 0, 255, 255, 255, 10, 20, 30];
        let img = ImageView::new(2, 2, &data, "i").unwrap();
        let out = resize_with_pad(&img, 2);
        assert_eq!(out[0], -1.0);
        assert_eq!(out[1], 1.0);
        assert!((out[2] - (51.0 / 255.0 * 2.0 - 1.0)).abs() < 1e-7);
    }

    #[test]
    fn wide_images_are_halved_bilinearly_and_padded_centred() {
        // 2 x 4 to a 2 x 2 square: the content is 1 x 2 (int(2 / 2), int(4 / 2)), padded
        // with one black row below (floor division puts it at the bottom).
        let mut data = Vec::new();
        for y in 0..2u8 {
            for x in 0..4u8 {
                data.extend([y * 100 + x * 20; 3]);
            }
        }
        let img = ImageView::new(2, 4, &data, "i").unwrap();
        let out = resize_with_pad(&img, 2);
        // Output (0, 0) samples src (0.5, 0.5): the mean of rows 0-1, columns 0-1.
        let expect = (0.0 + 20.0 + 100.0 + 120.0) / 4.0 / 255.0 * 2.0 - 1.0;
        assert!((out[0] - expect).abs() < 1e-6, "{} vs {expect}", out[0]);
        // The second row is padding: -1 after scaling to [-1, 1].
        assert!(out[6..].iter().all(|&v| v == -1.0));
        // SmolVLA's puts the padding row on top, the content below it.
        let top = resize_with_pad_at(&img, 2, Pad::TopLeft);
        assert!(top[..6].iter().all(|&v| v == -1.0));
        assert_eq!(top[6..], out[..6]);
    }
}
