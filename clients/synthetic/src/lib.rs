//! Synthetic camera streams with real temporal coherence, for the benchmark and the
//! calibration of temporal token reuse. A robot's cameras see a mostly static scene in
//! which a few things (arm, gripper, objects) move a little per frame, so from one frame
//! to the next most ViT patches are bit-identical. Each scene here is a static textured
//! background plus textured objects that move with constant velocity and bounce off the
//! borders; the number of objects is calibrated so that the fraction of changed patches
//! between consecutive frames is close to `change_fraction`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Transitions (frame t -> t+1, starting at frame 0) measured when calibrating the number
/// of objects. Over a long run the fraction fluctuates as objects overlap and separate;
/// this many transitions makes the calibrated mean representative.
const CALIBRATION_TRANSITIONS: u64 = 32;

#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticConfig {
    /// Side of the square RGB8 frames.
    pub image_size: usize,
    /// ViT patch side; the change fraction is measured on this grid.
    pub patch_size: usize,
    pub cameras: usize,
    /// Target fraction of patches that change between consecutive frames (about 0.05–0.8).
    pub change_fraction: f32,
    pub seed: u64,
}

impl SyntheticConfig {
    pub fn new(
        image_size: usize,
        patch_size: usize,
        cameras: usize,
        change_fraction: f32,
        seed: u64,
    ) -> Self {
        Self {
            image_size,
            patch_size,
            cameras,
            change_fraction,
            seed,
        }
    }
}

/// A textured sprite. Its path is stored "unfolded" (start + velocity * t) and folded
/// back into the image by reflection, so the position of any frame is computed directly:
/// no mutable state, and `reset` or random access are free.
struct Object {
    w: usize,
    h: usize,
    ux: i64,
    uy: i64,
    vx: i64,
    vy: i64,
    /// Per sprite row, the covered column range `[start, end)`; rectangles and discs
    /// share one rasteriser, and the calibration uses the exact same coverage.
    spans: Vec<(usize, usize)>,
    texture_seed: u64,
}

impl Object {
    fn random(rng: &mut ChaCha8Rng, size: usize) -> Self {
        // Sizes and speeds scale with the image so tiny test images behave like 224.
        let min_side = (size / 14).max(2).min(size);
        let max_side = (size / 6).max(min_side + 1).min(size);
        let vmax = (size as i64 / 64).max(1);
        let disc = rng.random_bool(0.4);
        let mut side = || rng.random_range(min_side..=max_side);
        let (w, h) = if disc {
            let d = side();
            (d, d)
        } else {
            (side(), side())
        };
        let spans = if disc { disc_spans(w) } else { vec![(0, w); h] };
        // Both velocity components are non-zero, so the sprite moves every frame except
        // at the rare bounce that lands it back where it was.
        let mut vel = || rng.random_range(1..=vmax) * if rng.random_bool(0.5) { 1 } else { -1 };
        let (vx, vy) = (vel(), vel());
        Self {
            w,
            h,
            ux: rng.random_range(0..=(size - w) as i64),
            uy: rng.random_range(0..=(size - h) as i64),
            vx,
            vy,
            spans,
            texture_seed: rng.random(),
        }
    }

    fn position(&self, frame: u64, size: usize) -> (usize, usize) {
        let t = frame as i64;
        let x = fold(self.ux + self.vx * t, (size - self.w) as i64);
        let y = fold(self.uy + self.vy * t, (size - self.h) as i64);
        (x as usize, y as usize)
    }

    /// Patch indices the sprite covers at `(x, y)`, sorted and unique.
    fn patches(&self, (x, y): (usize, usize), patch: usize, grid: usize) -> Vec<usize> {
        let mut out = Vec::new();
        for (j, &(a, b)) in self.spans.iter().enumerate() {
            if a < b {
                let py = (y + j) / patch;
                out.extend(((x + a) / patch..=(x + b - 1) / patch).map(|px| py * grid + px));
            }
        }
        out.sort_unstable();
        out.dedup();
        out
    }
}

/// Reflects an unbounded coordinate into `[0, max]` (a triangle wave): the bounce.
fn fold(u: i64, max: i64) -> i64 {
    if max == 0 {
        return 0;
    }
    let m = u.rem_euclid(2 * max);
    if m > max {
        2 * max - m
    } else {
        m
    }
}

/// Row spans of a disc of diameter `d`, covering pixels whose centres are inside.
fn disc_spans(d: usize) -> Vec<(usize, usize)> {
    let r = d as f64 / 2.0;
    (0..d)
        .map(|j| {
            let dy = j as f64 + 0.5 - r;
            let half = (r * r - dy * dy).max(0.0).sqrt();
            let a = (r - half - 0.5).ceil().max(0.0) as usize;
            let b = ((r + half - 0.5).floor() as i64 + 1).clamp(0, d as i64) as usize;
            (a.min(b), b)
        })
        .collect()
}

fn clamp_u8(v: f32) -> u8 {
    v.round().clamp(0.0, 255.0) as u8
}

/// A striped, noisy sprite texture in its own colour, so that the sprite shifted by a
/// pixel differs from itself everywhere (a flat colour would leave interior patches
/// unchanged and undercount the motion).
fn render_texture(seed: u64, w: usize, h: usize) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let base: [f32; 3] = std::array::from_fn(|_| rng.random_range(30.0..225.0));
    let angle: f32 = rng.random_range(0.0..std::f32::consts::PI);
    let freq = std::f32::consts::TAU / rng.random_range(3.0f32..8.0);
    let (fx, fy) = (angle.cos() * freq, angle.sin() * freq);
    let amp: f32 = rng.random_range(20.0..45.0);
    let mut tex = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let stripe = amp * (fx * x as f32 + fy * y as f32).sin();
            for b in base {
                tex.push(clamp_u8(b + stripe + rng.random_range(-20.0..20.0)));
            }
        }
    }
    tex
}

/// The static scene: smooth multi-frequency waves per channel, fine per-pixel noise, and
/// a few flat-ish rectangles. The noise makes every patch distinct, so a token cache
/// cannot get lucky by matching two different places.
fn render_background(rng: &mut ChaCha8Rng, size: usize) -> Vec<u8> {
    let s = size as f32;
    let waves: Vec<[f32; 4]> = (0..9)
        .map(|_| {
            let angle: f32 = rng.random_range(0.0..std::f32::consts::TAU);
            let freq = std::f32::consts::TAU / (s * rng.random_range(0.15f32..0.8));
            [
                angle.cos() * freq,
                angle.sin() * freq,
                rng.random_range(0.0..6.3),
                rng.random_range(10.0..35.0),
            ]
        })
        .collect();
    let base: [f32; 3] = std::array::from_fn(|_| rng.random_range(70.0..180.0));
    let mut img = Vec::with_capacity(size * size * 3);
    for y in 0..size {
        for x in 0..size {
            for c in 0..3 {
                let v: f32 = waves[c * 3..c * 3 + 3]
                    .iter()
                    .map(|[fx, fy, ph, amp]| amp * (fx * x as f32 + fy * y as f32 + ph).sin())
                    .sum();
                img.push(clamp_u8(base[c] + v + rng.random_range(-12.0..12.0)));
            }
        }
    }
    let rects = rng.random_range(3..=6);
    for _ in 0..rects {
        let w = rng.random_range((size / 10).max(1)..=(size / 4).max(1));
        let h = rng.random_range((size / 10).max(1)..=(size / 4).max(1));
        let x0 = rng.random_range(0..=size - w);
        let y0 = rng.random_range(0..=size - h);
        let colour: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.0..255.0));
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                for c in 0..3 {
                    img[(y * size + x) * 3 + c] =
                        clamp_u8(colour[c] + rng.random_range(-10.0..10.0));
                }
            }
        }
    }
    img
}

struct Camera {
    background: Vec<u8>,
    objects: Vec<Object>,
    textures: Vec<Vec<u8>>,
}

impl Camera {
    fn new(cfg: &SyntheticConfig, index: usize) -> Self {
        // One ChaCha stream per camera: cameras are independent, and adding a camera
        // does not change the scenes of the others.
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng.set_stream(index as u64);
        let background = render_background(&mut rng, cfg.image_size);
        let objects = calibrate_objects(&mut rng, cfg);
        let textures = objects
            .iter()
            .map(|o| render_texture(o.texture_seed, o.w, o.h))
            .collect();
        Self {
            background,
            objects,
            textures,
        }
    }

    fn render(&self, frame: u64, size: usize) -> Vec<u8> {
        let mut img = self.background.clone();
        for (obj, tex) in self.objects.iter().zip(&self.textures) {
            let (x, y) = obj.position(frame, size);
            for (j, &(a, b)) in obj.spans.iter().enumerate() {
                let dst = ((y + j) * size + x + a) * 3;
                let src = (j * obj.w + a) * 3;
                let n = (b - a) * 3;
                img[dst..dst + n].copy_from_slice(&tex[src..src + n]);
            }
        }
        img
    }
}

/// Draws candidate objects one at a time and keeps adding them until the measured mean
/// change fraction over the calibration transitions reaches the target, then keeps the
/// count (k or k-1) whose fraction is nearer. A patch changes in transition t when a
/// sprite that moved covers it at t or t+1 — the same spans the renderer uses, so this
/// predicts the pixel-level measure up to chance colour coincidences. Adding a sprite
/// can only grow the changed set, so the fraction rises monotonically with the count.
fn calibrate_objects(rng: &mut ChaCha8Rng, cfg: &SyntheticConfig) -> Vec<Object> {
    let (size, patch) = (cfg.image_size, cfg.patch_size);
    let grid = size / patch;
    let n = grid * grid;
    let target = cfg.change_fraction.clamp(0.0, 1.0) as f64;
    let mut objects = Vec::new();
    if target <= 0.0 || size < 2 {
        return objects;
    }
    let transitions = CALIBRATION_TRANSITIONS as usize;
    let mut changed = vec![false; transitions * n];
    let mut count = 0usize;
    let mut prev_frac = 0.0;
    // Enough sprites to cover the grid many times over; targets near 1 stop here.
    let max_objects = (4 * n).clamp(16, 4096);
    while objects.len() < max_objects {
        let obj = Object::random(rng, size);
        let positions: Vec<_> = (0..=CALIBRATION_TRANSITIONS)
            .map(|t| obj.position(t, size))
            .collect();
        let covered: Vec<Vec<usize>> = positions
            .iter()
            .map(|&p| obj.patches(p, patch, grid))
            .collect();
        for t in 0..transitions {
            if positions[t] == positions[t + 1] {
                continue;
            }
            for &i in covered[t].iter().chain(&covered[t + 1]) {
                let m = &mut changed[t * n + i];
                if !*m {
                    *m = true;
                    count += 1;
                }
            }
        }
        let frac = count as f64 / (transitions * n) as f64;
        objects.push(obj);
        if frac >= target {
            // Never drop the only sprite: a positive target asks for some motion.
            if objects.len() > 1 && target - prev_frac < frac - target {
                objects.pop();
            }
            break;
        }
        prev_frac = frac;
    }
    objects
}

/// A deterministic multi-camera frame stream.
pub struct SyntheticStream {
    cfg: SyntheticConfig,
    cameras: Vec<Camera>,
    frame: u64,
}

impl SyntheticStream {
    pub fn new(cfg: SyntheticConfig) -> Self {
        assert!(
            cfg.image_size > 0,
            "synthetic stream: image_size must be non-zero"
        );
        assert!(
            cfg.patch_size > 0 && cfg.image_size.is_multiple_of(cfg.patch_size),
            "synthetic stream: image_size {} is not a multiple of patch_size {}",
            cfg.image_size,
            cfg.patch_size
        );
        let cameras = (0..cfg.cameras).map(|i| Camera::new(&cfg, i)).collect();
        Self {
            cfg,
            cameras,
            frame: 0,
        }
    }

    /// One `image_size * image_size * 3` RGB8 HWC image per camera; advances the stream.
    pub fn next_frame(&mut self) -> Vec<Vec<u8>> {
        let frame = self.frame_at(self.frame);
        self.frame += 1;
        frame
    }

    /// The images of frame `index`, without moving the stream.
    pub fn frame_at(&self, index: u64) -> Vec<Vec<u8>> {
        self.cameras
            .iter()
            .map(|c| c.render(index, self.cfg.image_size))
            .collect()
    }

    /// Goes back to frame 0; the next `next_frame` repeats the stream from the start.
    pub fn reset(&mut self) {
        self.frame = 0;
    }

    /// Index of the frame the next `next_frame` call returns.
    pub fn frame_index(&self) -> u64 {
        self.frame
    }

    pub fn config(&self) -> &SyntheticConfig {
        &self.cfg
    }

    /// How many moving objects calibration put in each camera's scene.
    pub fn objects_per_camera(&self) -> Vec<usize> {
        self.cameras.iter().map(|c| c.objects.len()).collect()
    }
}

/// Fraction of `patch` × `patch` patches in which any byte differs between two square
/// RGB8 HWC images — what a bit-exact vision token cache would have to recompute.
pub fn changed_patch_fraction(prev: &[u8], cur: &[u8], image_size: usize, patch: usize) -> f32 {
    assert!(
        patch > 0 && image_size.is_multiple_of(patch),
        "image_size must be a multiple of patch"
    );
    assert_eq!(
        prev.len(),
        image_size * image_size * 3,
        "prev has the wrong length"
    );
    assert_eq!(cur.len(), prev.len(), "cur has the wrong length");
    let grid = image_size / patch;
    if grid == 0 {
        return 0.0;
    }
    let row = patch * 3;
    let mut changed = 0usize;
    for py in 0..grid {
        for px in 0..grid {
            let differs = (0..patch).any(|ky| {
                let start = ((py * patch + ky) * image_size + px * patch) * 3;
                prev[start..start + row] != cur[start..start + row]
            });
            changed += differs as usize;
        }
    }
    changed as f32 / (grid * grid) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Mean and per-transition fractions over `transitions` steps from frame 0.
    fn measure(cfg: &SyntheticConfig, transitions: usize) -> (f32, Vec<f32>) {
        let mut stream = SyntheticStream::new(cfg.clone());
        let mut prev = stream.next_frame();
        let mut all = Vec::new();
        for _ in 0..transitions {
            let cur = stream.next_frame();
            for (p, c) in prev.iter().zip(&cur) {
                all.push(changed_patch_fraction(p, c, cfg.image_size, cfg.patch_size));
            }
            prev = cur;
        }
        (all.iter().sum::<f32>() / all.len() as f32, all)
    }

    #[test]
    fn deterministic_per_seed() {
        let cfg = SyntheticConfig::new(64, 8, 2, 0.3, 7);
        let mut a = SyntheticStream::new(cfg.clone());
        let mut b = SyntheticStream::new(cfg.clone());
        for _ in 0..4 {
            assert_eq!(a.next_frame(), b.next_frame());
        }
        let mut c = SyntheticStream::new(SyntheticConfig { seed: 8, ..cfg });
        b.reset();
        let (f0, g0) = (b.next_frame(), c.next_frame());
        assert_ne!(f0, g0);
        // Cameras get their own scenes.
        assert_ne!(f0[0], f0[1]);
    }

    #[test]
    fn reset_and_frame_at_repeat_the_stream() {
        let mut s = SyntheticStream::new(SyntheticConfig::new(32, 4, 1, 0.3, 1));
        let first: Vec<_> = (0..3).map(|_| s.next_frame()).collect();
        assert_eq!(s.frame_index(), 3);
        s.reset();
        assert_eq!(s.frame_index(), 0);
        assert_eq!(s.next_frame(), first[0]);
        assert_eq!(s.frame_at(2), first[2]);
    }

    #[test]
    fn frame_shape_and_count() {
        let mut s = SyntheticStream::new(SyntheticConfig::new(32, 4, 3, 0.3, 2));
        let f = s.next_frame();
        assert_eq!(f.len(), 3);
        assert!(f.iter().all(|img| img.len() == 32 * 32 * 3));
        assert!(s.objects_per_camera().iter().all(|&k| k > 0));
    }

    #[test]
    fn change_fraction_near_target_at_224() {
        for target in [0.2f32, 0.3, 0.4] {
            let cfg = SyntheticConfig::new(224, 14, 2, target, 42);
            let (mean, _) = measure(&cfg, 20);
            let k = SyntheticStream::new(cfg).objects_per_camera();
            eprintln!("224/14 target {target}: measured {mean:.3}, objects {k:?}");
            assert!(
                (mean - target).abs() < 0.08,
                "target {target}, measured {mean}"
            );
        }
    }

    #[test]
    fn change_fraction_holds_across_seeds() {
        for seed in 100..104 {
            let (mean, _) = measure(&SyntheticConfig::new(224, 14, 1, 0.3, seed), 20);
            assert!((mean - 0.3).abs() < 0.08, "seed {seed}: measured {mean}");
        }
    }

    #[test]
    fn change_fraction_reasonable_when_tiny_or_extreme() {
        for (size, patch, target, tol) in [
            (32, 4, 0.3, 0.1),
            (224, 14, 0.05, 0.05),
            (224, 14, 0.8, 0.1),
        ] {
            let cfg = SyntheticConfig::new(size, patch, 2, target, 3);
            let (mean, _) = measure(&cfg, 20);
            eprintln!("{size}/{patch} target {target}: measured {mean:.3}");
            assert!(
                (mean - target).abs() < tol,
                "{size}/{patch} target {target}, measured {mean}"
            );
        }
    }

    #[test]
    fn consecutive_frames_mostly_identical_but_not_static() {
        let (_, all) = measure(&SyntheticConfig::new(224, 14, 2, 0.3, 5), 20);
        for f in all {
            assert!(f > 0.0 && f < 0.6, "transition fraction {f}");
        }
    }

    #[test]
    fn zero_target_is_static() {
        let (mean, _) = measure(&SyntheticConfig::new(32, 4, 1, 0.0, 5), 3);
        assert_eq!(mean, 0.0);
    }

    #[test]
    fn uncovered_background_is_static() {
        let (size, patch, frames) = (224, 14, 21u64);
        let s = SyntheticStream::new(SyntheticConfig::new(size, patch, 2, 0.3, 9));
        let grid = size / patch;
        let frames_px: Vec<_> = (0..frames).map(|t| s.frame_at(t)).collect();
        for (ci, cam) in s.cameras.iter().enumerate() {
            let mut ever = vec![false; grid * grid];
            for obj in &cam.objects {
                for t in 0..frames {
                    for i in obj.patches(obj.position(t, size), patch, grid) {
                        ever[i] = true;
                    }
                }
            }
            let free: Vec<usize> = (0..grid * grid).filter(|&i| !ever[i]).collect();
            assert!(!free.is_empty(), "camera {ci}: objects covered every patch");
            for f in &frames_px {
                for &i in &free {
                    let (py, px) = (i / grid, i % grid);
                    for ky in 0..patch {
                        let a = ((py * patch + ky) * size + px * patch) * 3;
                        assert_eq!(f[ci][a..a + patch * 3], cam.background[a..a + patch * 3]);
                    }
                }
            }
        }
    }

    #[test]
    fn background_patches_are_distinct() {
        // Fine noise must make every patch of the static scene unique.
        let s = SyntheticStream::new(SyntheticConfig::new(224, 14, 1, 0.0, 11));
        let img = &s.cameras[0].background;
        let grid = 16;
        let mut patches: Vec<Vec<u8>> = Vec::new();
        for i in 0..grid * grid {
            let (py, px) = (i / grid, i % grid);
            let mut p = Vec::new();
            for ky in 0..14 {
                let a = ((py * 14 + ky) * 224 + px * 14) * 3;
                p.extend_from_slice(&img[a..a + 42]);
            }
            patches.push(p);
        }
        patches.sort();
        patches.dedup();
        assert_eq!(patches.len(), grid * grid);
    }

    #[test]
    fn changed_fraction_counts_patches() {
        let a = vec![0u8; 8 * 8 * 3];
        let mut b = a.clone();
        assert_eq!(changed_patch_fraction(&a, &b, 8, 4), 0.0);
        b[(5 * 8 + 6) * 3 + 2] = 1; // pixel (5, 6): bottom-right patch
        assert_eq!(changed_patch_fraction(&a, &b, 8, 4), 0.25);
        b[0] = 1;
        assert_eq!(changed_patch_fraction(&a, &b, 8, 4), 0.5);
    }

    #[test]
    fn fold_bounces() {
        let path: Vec<i64> = (0..9).map(|u| fold(u, 3)).collect();
        assert_eq!(path, vec![0, 1, 2, 3, 2, 1, 0, 1, 2]);
        assert_eq!(fold(-1, 3), 1);
        assert_eq!(fold(5, 0), 0);
    }

    #[test]
    fn disc_spans_are_symmetric_and_inside() {
        for d in 1..12 {
            let spans = disc_spans(d);
            assert_eq!(spans.len(), d);
            for (j, &(a, b)) in spans.iter().enumerate() {
                assert!(a <= b && b <= d);
                assert_eq!(spans[d - 1 - j], (a, b), "d {d} row {j}");
                if a < b {
                    assert_eq!(a, d - b, "d {d} row {j} not centred");
                }
            }
        }
    }

    #[test]
    #[ignore = "timing; run with --release -- --ignored"]
    fn frame_generation_is_fast() {
        let mut s = SyntheticStream::new(SyntheticConfig::new(224, 14, 2, 0.3, 0));
        let start = std::time::Instant::now();
        for _ in 0..200 {
            std::hint::black_box(s.next_frame());
        }
        let per = start.elapsed().as_secs_f64() * 1e3 / 200.0;
        eprintln!("next_frame 224x224x2: {per:.3} ms");
        assert!(per < 5.0);
    }
}
