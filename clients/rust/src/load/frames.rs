//! Where the load tester's camera frames come from: a synthetic stream with temporal
//! coherence (per-session seed), or PNG / JPEG files from a directory.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::synthetic::{SyntheticConfig, SyntheticStream};

#[derive(Debug, Clone)]
pub enum FrameSource {
    /// Moving objects over a static textured background; about `change_fraction` of the
    /// ViT patches change between consecutive frames.
    Synthetic { change_fraction: f32, seed: u64 },
    /// Image files (sorted by name), resized to the model's size, played in a loop.
    Dir(PathBuf),
}

/// Frames of one session: one RGB8 HWC square image per camera per step.
pub enum Frames {
    Synthetic(SyntheticStream),
    Files {
        frames: Arc<Vec<Vec<u8>>>,
        next: usize,
        cameras: usize,
    },
}

/// The ViT patch grid the synthetic change fraction is measured on: pi0's 14 px where
/// the image size allows it.
fn patch_for(image_size: usize) -> usize {
    [14, 16, 8, 4, 2, 1]
        .into_iter()
        .find(|p| image_size.is_multiple_of(*p))
        .unwrap_or(1)
}

/// Decodes every PNG / JPEG of `dir`, resized to `size` x `size`.
pub fn load_dir(dir: &Path, size: u32) -> anyhow::Result<Vec<Vec<u8>>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| anyhow::anyhow!("reading {}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    paths.sort();
    anyhow::ensure!(
        !paths.is_empty(),
        "no .png / .jpg files in {}",
        dir.display()
    );
    paths
        .iter()
        .map(|p| {
            let img = image::open(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            let img = img.resize_exact(size, size, image::imageops::FilterType::Triangle);
            Ok(img.to_rgb8().into_raw())
        })
        .collect()
}

impl Frames {
    pub fn synthetic(image_size: usize, cameras: usize, change_fraction: f32, seed: u64) -> Frames {
        let cfg = SyntheticConfig::new(
            image_size,
            patch_for(image_size),
            cameras,
            change_fraction,
            seed,
        );
        Frames::Synthetic(SyntheticStream::new(cfg))
    }

    /// Frames of a directory; session `offset` starts at its own file so sessions differ.
    pub fn files(frames: Arc<Vec<Vec<u8>>>, cameras: usize, offset: usize) -> Frames {
        let next = offset % frames.len().max(1);
        Frames::Files {
            frames,
            next,
            cameras,
        }
    }

    /// The next step's images, one per camera.
    pub fn next_frame(&mut self) -> Vec<Vec<u8>> {
        match self {
            Frames::Synthetic(s) => s.next_frame(),
            Frames::Files {
                frames,
                next,
                cameras,
            } => {
                let frame = frames[*next].clone();
                *next = (*next + 1) % frames.len();
                vec![frame; *cameras]
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn directory_frames_are_resized_and_looped() {
        let dir = tempfile::tempdir().unwrap();
        for (i, name) in ["b.png", "a.jpg", "notes.txt"].iter().enumerate() {
            let path = dir.path().join(name);
            if name.ends_with(".txt") {
                std::fs::write(&path, "x").unwrap();
            } else {
                image::RgbImage::from_pixel(20, 10, image::Rgb([i as u8 * 100, 0, 0]))
                    .save(&path)
                    .unwrap();
            }
        }
        let frames = Arc::new(load_dir(dir.path(), 16).unwrap());
        assert_eq!(frames.len(), 2);
        assert!(frames.iter().all(|f| f.len() == 16 * 16 * 3));
        let mut f = Frames::files(frames, 2, 1);
        let first = f.next_frame();
        assert_eq!(first.len(), 2);
        assert_eq!(first[0][0], 0, "b.png second in name order, offset 1");
        assert!(load_dir(&dir.path().join("missing"), 16).is_err());
        assert_eq!(patch_for(224), 14);
        assert_eq!(patch_for(32), 16);
    }
}
