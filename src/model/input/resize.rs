//! openpi's resize-with-pad, as its client library does it (`openpi_client.image_tools.
//! resize_with_pad`): scale the frame to fit the model's square keeping the aspect
//! ratio, with PIL's 8-bit bilinear filter, then centre it on black.
//!
//! Sizes, filter and padding follow that function and PIL's resampler step for step,
//! so the output is byte-identical to openpi's (the fixtures beside the tests hold
//! openpi-client's own results). The LeRobot family resizes differently, on purpose:
//! see `lerobot::image`.

use crate::model::input::image::ImageView;

/// Resizes to fit a `target` × `target` square keeping the aspect ratio, then pads with
/// black, as openpi does before the SigLIP tower. Returns `target * target * 3` bytes.
pub fn resize_with_pad(img: &ImageView, target: usize) -> Vec<u8> {
    assert!(target > 0, "resize_with_pad: target must be non-zero");
    let (h, w) = (img.height, img.width);
    // The common case (the client already sends 224 × 224) must not pay for filtering,
    // and is returned as is (openpi does the same), so cached vision tokens stay valid.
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

/// The content's size as openpi computes it: `ratio = max(w / target, h / target)` in
/// f64, then `int(side / ratio)` for each side. Truncation, not rounding: 256 × 340
/// gives 168 rows (168.66), and even the longest side can come out one short, as
/// 144 / (144 / 224) = 223.99999999999997 gives 223. openpi lets a side reach 0 (a
/// 1 × 500 frame), which PIL then refuses; here it stays at least 1.
pub(crate) fn scaled_size(h: usize, w: usize, target: usize) -> (usize, usize) {
    let t = target as f64;
    let ratio = (w as f64 / t).max(h as f64 / t);
    let side = |s: usize| ((s as f64 / ratio) as usize).clamp(1, target);
    (side(h), side(w))
}

/// PIL's fixed point for 8-bit images: weights carry 22 fractional bits, which leaves
/// 8 bits for the pixel value and 2 of headroom in an i32 accumulator.
const PRECISION_BITS: u32 = 22;
/// Added before the final shift, so it rounds half up.
const HALF: i32 = 1 << (PRECISION_BITS - 1);

/// One output pixel's filter along one axis: the first input index and fixed-point weights.
struct Taps {
    start: usize,
    weights: Vec<i32>,
}

/// The bilinear (triangle) filter taps along one axis, as PIL computes them. Output
/// pixel `o` is centred at input coordinate `(o + 0.5) * in / out`; when downsampling
/// the triangle widens by the scale factor, so a 640-wide frame is averaged rather than
/// aliased. The window's ends are rounded the way PIL does (`(int)(x + 0.5)`, which
/// truncates towards zero), the double-precision weights are normalised over the
/// in-range pixels (which clamps at the borders) and then rounded to fixed point.
fn filter_taps(in_len: usize, out_len: usize) -> Vec<Taps> {
    let scale = in_len as f64 / out_len as f64;
    let filter_scale = scale.max(1.0);
    // The triangle's support is 1 input pixel, widened when downsampling.
    let support = filter_scale;
    let inv = 1.0 / filter_scale;
    (0..out_len)
        .map(|o| {
            let centre = (o as f64 + 0.5) * scale;
            let lo = ((centre - support + 0.5) as i64).max(0) as usize;
            let hi = ((centre + support + 0.5) as i64).min(in_len as i64) as usize;
            // Evaluated in PIL's order, so the doubles (and the rounded weights) agree.
            let raw: Vec<f64> = (lo..hi)
                .map(|i| (1.0 - ((i as f64 - centre + 0.5) * inv).abs()).max(0.0))
                .collect();
            let sum: f64 = raw.iter().sum();
            let weights = raw
                .iter()
                .map(|&w| {
                    let w = if sum != 0.0 { w / sum } else { w };
                    // The triangle is never negative, so this is PIL's round half up.
                    (0.5 + w * (1 << PRECISION_BITS) as f64) as i32
                })
                .collect();
            Taps { start: lo, weights }
        })
        .collect()
}

/// An accumulator back to a pixel: PIL's shift and clamp.
fn to_u8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Separable resize of an RGB8 HWC buffer in PIL's two passes, each rounding to u8
/// (PIL's intermediate image is 8-bit too), so their order shows in the last bit.
/// Pillow 13 runs the vertical pass first when the height shrinks by more than twice
/// as many pixels as the width (its speed heuristic; for openpi's aspect-preserving
/// resize, frames more than twice as tall as wide); Pillow 12 and earlier always ran
/// the horizontal pass first. An axis whose length does not change is not filtered.
fn resize_rgb(src: &[u8], h: usize, w: usize, oh: usize, ow: usize) -> Vec<u8> {
    let vertical_first = oh < h && (h - oh) as i64 > 2 * (w as i64 - ow as i64);
    if vertical_first {
        horizontal_pass(&vertical_pass(src, h, w, oh), w, ow)
    } else {
        vertical_pass(&horizontal_pass(src, w, ow), h, ow, oh)
    }
}

/// Rows of `w` pixels to rows of `ow`.
fn horizontal_pass(src: &[u8], w: usize, ow: usize) -> Vec<u8> {
    if ow == w {
        return src.to_vec();
    }
    let taps = filter_taps(w, ow);
    let mut out = vec![0u8; src.len() / w * ow];
    for (row, out_row) in src.chunks_exact(w * 3).zip(out.chunks_exact_mut(ow * 3)) {
        for (t, px) in taps.iter().zip(out_row.chunks_exact_mut(3)) {
            let mut acc = [HALF; 3];
            let window = row[t.start * 3..].chunks_exact(3);
            for (&k, p) in t.weights.iter().zip(window) {
                for (a, &v) in acc.iter_mut().zip(p) {
                    *a += v as i32 * k;
                }
            }
            for (o, &a) in px.iter_mut().zip(&acc) {
                *o = to_u8(a);
            }
        }
    }
    out
}

/// `h` rows of `w` pixels to `oh` rows: whole rows at a time, which the compiler
/// vectorises.
fn vertical_pass(src: &[u8], h: usize, w: usize, oh: usize) -> Vec<u8> {
    if oh == h {
        return src.to_vec();
    }
    let row_len = w * 3;
    let mut acc = vec![0i32; row_len];
    let mut out = vec![0u8; oh * row_len];
    for (t, out_row) in filter_taps(h, oh).iter().zip(out.chunks_exact_mut(row_len)) {
        acc.fill(HALF);
        for (k, &wt) in t.weights.iter().enumerate() {
            let y = t.start + k;
            for (a, &v) in acc.iter_mut().zip(&src[y * row_len..(y + 1) * row_len]) {
                *a += v as i32 * wt;
            }
        }
        for (o, &a) in out_row.iter_mut().zip(&acc) {
            *o = to_u8(a);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn view<'a>(h: usize, w: usize, data: &'a [u8]) -> ImageView<'a> {
        ImageView::new(h, w, data, "f").unwrap()
    }

    #[test]
    fn exact_size_is_identity() {
        let data: Vec<u8> = (0..4 * 4 * 3).map(|i| (i * 7 % 256) as u8).collect();
        assert_eq!(resize_with_pad(&view(4, 4, &data), 4), data);
    }

    #[test]
    fn wide_image_pads_top_and_bottom() {
        // 2x4 into 4x4: no scaling needed, one black row above and below.
        let data: Vec<u8> = (0..2 * 4 * 3).map(|i| 10 + i as u8).collect();
        let out = resize_with_pad(&view(2, 4, &data), 4);
        assert_eq!(out.len(), 4 * 4 * 3);
        assert!(out[..12].iter().all(|&b| b == 0));
        assert_eq!(&out[12..36], &data[..]);
        assert!(out[36..].iter().all(|&b| b == 0));
    }

    #[test]
    fn odd_padding_goes_bottom_and_right() {
        // 3x8 into 8x8: 5 rows of padding, 2 on top and 3 at the bottom.
        let data = vec![200u8; 3 * 8 * 3];
        let out = resize_with_pad(&view(3, 8, &data), 8);
        let row_is = |y: usize, val: u8| out[y * 24..(y + 1) * 24].iter().all(|&b| b == val);
        assert!(row_is(0, 0) && row_is(1, 0));
        assert!(row_is(2, 200) && row_is(3, 200) && row_is(4, 200));
        assert!(row_is(5, 0) && row_is(6, 0) && row_is(7, 0));
        // Tall 8x3: columns 2..5 hold content, columns 0,1 and 5,6,7 are black.
        let out = resize_with_pad(&view(8, 3, &data), 8);
        for y in 0..8 {
            for x in 0..8 {
                let want = if (2..5).contains(&x) { 200 } else { 0 };
                assert_eq!(out[(y * 8 + x) * 3], want, "({y},{x})");
            }
        }
    }

    #[test]
    fn constant_colour_survives_scaling() {
        // The rounded fixed-point weights need not sum to exactly one; the error must
        // stay below half a level.
        let colour = [10u8, 128, 255];
        for (h, w, target) in [(6, 12, 8), (3, 5, 16), (480, 640, 224), (101, 33, 48)] {
            let data: Vec<u8> = (0..h * w).flat_map(|_| colour).collect();
            let out = resize_with_pad(&view(h, w, &data), target);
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
    fn scaled_size_truncates_as_openpi() {
        assert_eq!(scaled_size(480, 640, 224), (168, 224));
        assert_eq!(scaled_size(256, 340, 224), (168, 224)); // 168.66, not 169
        assert_eq!(scaled_size(3, 5, 16), (9, 16)); // 9.6, not 10
                                                    // The float division leaves the longest side just under 224.
        assert_eq!(scaled_size(108, 144, 224), (168, 223));
        assert_eq!(scaled_size(144, 108, 224), (223, 168));
        assert_eq!(scaled_size(1, 1000, 224), (1, 224)); // openpi: 0, and PIL fails
    }

    #[test]
    fn bilinear_upsample_2x2_to_4x4_half_pixel() {
        // Along each axis the half-pixel weights for 2 -> 4 are (1,0), (.75,.25),
        // (.25,.75), (0,1). Channel 0 = [[0,80],[160,240]] gives 80*fx + 160*fy;
        // channel 1 = [[0,0],[0,160]] gives 160*fx*fy; channel 2 is constant.
        let data = [0, 0, 7, 80, 0, 7, 160, 0, 7, 240, 160, 7];
        let out = resize_with_pad(&view(2, 2, &data), 4);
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
    fn the_shrinking_axis_is_filtered_first() {
        // 2x2 -> 1x3: the height shrinks, the width grows, so the vertical pass runs
        // first. Rows [[1, 1], [0, 2]] average to [0.5, 1.5], stored as [1, 2]; the
        // horizontal pass then gives [1, 1.5, 2] -> [1, 2, 2]. Horizontal first would
        // give [1, 1, 2]. The transposed frame to 3x1 runs the passes the other way
        // round and must give the same column.
        let grey = |v: &[u8]| -> Vec<u8> { v.iter().flat_map(|&v| [v; 3]).collect() };
        let first = |out: Vec<u8>| -> Vec<u8> { out.into_iter().step_by(3).collect() };
        assert_eq!(
            first(resize_rgb(&grey(&[1, 1, 0, 2]), 2, 2, 1, 3)),
            [1, 2, 2]
        );
        assert_eq!(
            first(resize_rgb(&grey(&[1, 0, 1, 2]), 2, 2, 3, 1)),
            [1, 2, 2]
        );
    }

    #[test]
    fn the_horizontal_pass_rounds_to_u8_before_the_vertical() {
        // 2x2 -> 3x3: the middle output averages its two neighbours on each axis. For
        // [[0, 1], [0, 0]] the horizontal pass makes row 0 [0, 0.5, 1], stored as
        // [0, 1, 1] (half rounds up); the centre is then (1 + 0) / 2 -> 1, where one
        // rounding of the exact value (0.25) would give 0.
        let data: Vec<u8> = [0u8, 1, 0, 0].iter().flat_map(|&v| [v; 3]).collect();
        let out: Vec<u8> = resize_rgb(&data, 2, 2, 3, 3)
            .into_iter()
            .step_by(3)
            .collect();
        assert_eq!(out, [0, 1, 1, 0, 1, 1, 0, 0, 0]);
    }

    fn fixtures() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/openpi_resize")
    }

    fn rgb8(name: &str) -> (usize, usize, Vec<u8>) {
        let img = image::open(fixtures().join(name)).unwrap().to_rgb8();
        let (w, h) = img.dimensions();
        (h as usize, w as usize, img.into_raw())
    }

    /// openpi-client's own results (tests/reference/make_resize_fixtures.py): frames of
    /// several sizes and aspect ratios, up- and downscaled, resized to its square.
    ///
    /// Allowed difference: none, every byte must match. Following PIL's fixed-point
    /// filter step for step (the same double-precision weights rounded to 22 bits, the
    /// u8 intermediate, Pillow 13's pass order) leaves no source of disagreement, so
    /// any tolerance would only hide a real divergence. For scale: a float filter with
    /// one final rounding, which this replaced, is off by one level in about 5% of the
    /// bytes; the other pass order, by one level in about 3% of a tall frame's; and
    /// rounding the sizes instead of truncating them shifts whole rows.
    #[test]
    fn matches_openpi_client_byte_for_byte() {
        let text = std::fs::read_to_string(fixtures().join("cases.json")).unwrap();
        let manifest: serde_json::Value = serde_json::from_str(&text).unwrap();
        let cases = manifest["cases"].as_array().unwrap();
        assert!(cases.len() >= 8, "{} cases", cases.len());
        for case in cases {
            let name = case["name"].as_str().unwrap();
            let field = |k: &str| case[k].as_u64().unwrap() as usize;
            let (h, w, target) = (field("height"), field("width"), field("target"));
            let content: Vec<usize> = serde_json::from_value(case["content"].clone()).unwrap();
            let (ih, iw, input) = rgb8(&format!("{name}.in.png"));
            let (oh, ow, want) = rgb8(&format!("{name}.out.png"));
            assert_eq!((ih, iw, oh, ow), (h, w, target, target), "{name}");

            let (rh, rw) = scaled_size(h, w, target);
            let box_ = [(target - rh) / 2, (target - rw) / 2, rh, rw];
            assert_eq!(
                box_.as_slice(),
                content,
                "{name}: [top, left, height, width]"
            );
            let got = resize_with_pad(&view(h, w, &input), target);
            let diff = got.iter().zip(&want).map(|(a, b)| a.abs_diff(*b));
            let (max, differing) = diff.fold((0, 0), |(m, n), d| (m.max(d), n + (d > 0) as usize));
            println!(
                "{name}: max diff {max}, {differing} of {} bytes differ",
                want.len()
            );
            assert_eq!(differing, 0, "{name}: max diff {max}");
        }
    }
}
