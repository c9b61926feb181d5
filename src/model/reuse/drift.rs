//! How far the scene moved from a session's cache, and which tokens a reuse chunk
//! recomputes.

/// What the drift rule measures on a planned reuse chunk, from the cosine of every image
/// token's fresh first-layer key to the cached one (per camera; the worst camera counts).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriftMetric {
    /// 1 - the mean key cosine.
    KeyCosine,
    /// The fraction of tokens whose key cosine is below [`CHANGED_COSINE`].
    ChangedFraction,
}

/// A token counts as changed when its first-layer key cosine to the cache is below this
/// (the seed paper: most tokens of consecutive frames are above 0.98).
pub const CHANGED_COSINE: f32 = 0.98;

/// The drift rule: a planned reuse chunk whose drift (by `metric`) exceeds `threshold`
/// runs as a full chunk (`FullReason::Drift`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftRule {
    pub metric: DriftMetric,
    pub threshold: f32,
}

impl DriftRule {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.threshold > 0.0 && self.threshold <= 2.0) {
            return Err(format!(
                "drift threshold must be in (0, 2], got {}",
                self.threshold
            ));
        }
        Ok(())
    }

    pub fn fires(&self, drift: &Drift) -> bool {
        drift.value(self.metric) > self.threshold
    }
}

/// How far the scene moved from a session's cache, measured on a planned reuse chunk
/// from the first-layer key cosines (each the worst camera's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drift {
    /// 1 - mean cosine.
    pub key_cosine: f32,
    /// Fraction of tokens with cosine below [`CHANGED_COSINE`].
    pub changed_fraction: f32,
}

impl Drift {
    /// From the cosines of `cameras` consecutive runs of `per_camera` tokens.
    pub fn measure(sims: &[f32], per_camera: usize) -> Drift {
        let mut d = Drift {
            key_cosine: 0.0,
            changed_fraction: 0.0,
        };
        for cam in sims.chunks(per_camera.max(1)) {
            let n = cam.len() as f32;
            // NaN (a zero key) counts as fully changed.
            let cos = |s: f32| if s.is_nan() { -1.0 } else { s };
            let mean = cam.iter().map(|&s| cos(s)).sum::<f32>() / n;
            // NaN counts as changed too.
            let changed = cam
                .iter()
                .filter(|&&s| s.is_nan() || s < CHANGED_COSINE)
                .count() as f32
                / n;
            d.key_cosine = d.key_cosine.max(1.0 - mean);
            d.changed_fraction = d.changed_fraction.max(changed);
        }
        d
    }

    pub fn value(&self, metric: DriftMetric) -> f32 {
        match metric {
            DriftMetric::KeyCosine => self.key_cosine,
            DriftMetric::ChangedFraction => self.changed_fraction,
        }
    }
}

/// The rows a reuse chunk recomputes: per camera (`per_camera` consecutive cosines each),
/// the `count` least similar tokens, as indices into all cameras' rows, camera by camera.
pub fn select_rows(sims: &[f32], per_camera: usize, count: usize) -> Vec<u32> {
    sims.chunks(per_camera.max(1))
        .enumerate()
        .flat_map(|(c, cam)| {
            select_least_similar(cam, count)
                .into_iter()
                .map(move |i| (c * per_camera) as u32 + i)
        })
        .collect()
}

/// The `count` least similar tokens, lowest cosine first with ties broken by the lower
/// index (NaN counts as least similar); returned sorted by index.
pub fn select_least_similar(sims: &[f32], count: usize) -> Vec<u32> {
    let key = |s: f32| if s.is_nan() { f32::NEG_INFINITY } else { s };
    let mut order: Vec<u32> = (0..sims.len() as u32).collect();
    order.sort_by(|&i, &j| {
        key(sims[i as usize])
            .total_cmp(&key(sims[j as usize]))
            .then(i.cmp(&j))
    });
    order.truncate(count.min(sims.len()));
    order.sort_unstable();
    order
}
