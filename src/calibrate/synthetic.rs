//! Made-up calibration observations: frames from the synthetic camera stream and a smooth state
//! trajectory, for calibrating without recorded data.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::model::{ModelConfig, OwnedObservation};
use crate::synthetic::{SyntheticConfig, SyntheticStream};

/// A smooth state trajectory in [-1, 1]: one sine per dimension with seeded phase and frequency,
/// so consecutive samples look like a robot moving rather than noise.
pub fn synthetic_state(state_dim: usize, index: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x57A7_E5EE_D000_0001);
    (0..state_dim)
        .map(|_| {
            let phase: f32 = rng.random_range(0.0..std::f32::consts::TAU);
            let freq: f32 = rng.random_range(0.05..0.25);
            (freq * index as f32 + phase).sin()
        })
        .collect()
}

/// `count` consecutive frames of one synthetic stream over all the model's cameras.
pub fn synthetic_observations(
    cfg: &ModelConfig,
    state_dim: usize,
    count: usize,
    prompt: &str,
    change_fraction: f32,
    seed: u64,
) -> Vec<OwnedObservation> {
    let v = &cfg.vision;
    let mut stream = SyntheticStream::new(SyntheticConfig::new(
        v.image_size,
        v.patch_size,
        cfg.cameras.len(),
        change_fraction,
        seed,
    ));
    (0..count)
        .map(|i| OwnedObservation {
            images: cfg
                .cameras
                .iter()
                .cloned()
                .zip(stream.next_frame())
                .map(|(c, d)| (c, v.image_size, v.image_size, d))
                .collect(),
            state: synthetic_state(state_dim, i, seed),
            prompt: prompt.to_string(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observations_cover_every_camera_with_a_bounded_moving_state() {
        let cfg = ModelConfig::preset("tiny").unwrap();
        let obs = synthetic_observations(&cfg, 6, 8, "pick it up", 0.3, 3);
        assert_eq!(obs.len(), 8);
        let size = cfg.vision.image_size;
        for o in &obs {
            let cameras: Vec<&str> = o.images.iter().map(|(c, ..)| c.as_str()).collect();
            assert_eq!(
                cameras,
                cfg.cameras.iter().map(String::as_str).collect::<Vec<_>>()
            );
            assert!(o
                .images
                .iter()
                .all(|(_, h, w, d)| (*h, *w, d.len()) == (size, size, size * size * 3)));
            assert!(o.state.len() == 6 && o.state.iter().all(|x| x.abs() <= 1.0));
            assert_eq!(o.prompt, "pick it up");
        }
        assert_ne!(obs[5].state, obs[6].state);
        assert_ne!(obs[5].images[0].3, obs[6].images[0].3, "frames change");
        // Seeded: the same seed gives the same trajectory, another seed another one.
        assert_eq!(synthetic_state(6, 5, 3), obs[5].state);
        assert_ne!(synthetic_state(6, 5, 4), obs[5].state);
    }
}
