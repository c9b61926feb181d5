//! The collection pass: the 10-step Euler teacher and the plain two-step student run on every
//! observation from the same noise, seeded per sample ([`noise_seed`]).

use anyhow::Context;
use candle_core::{DType, Tensor};

use super::fit::CalibrationSample;
use crate::model::layers::expert::ActionContext;
use crate::model::sampling::rtc::Guide;
use crate::model::sampling::sampler::{euler, two_step, Sampler};
use crate::model::{OwnedObservation, Policy, Result};

/// Noise seed of sample `index`: distinct per sample and per run seed, reproducible.
pub fn noise_seed(seed: u64, index: usize) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(index as u64)
}

/// One calibration sample plus, for held-out samples, the 4-step Euler result from the same noise.
pub struct Collected {
    pub sample: CalibrationSample,
    pub euler4: Option<Tensor>,
}

/// The action expert's context for one observation: the ViT and the prefix run once and
/// serve every sampler run on it.
pub fn action_context(policy: &Policy, obs: &OwnedObservation) -> Result<ActionContext> {
    let prepared = policy.prepare(&obs.view()?)?;
    let (tokens, _) = policy.vit().forward_full(
        policy.compute(),
        &prepared.patches,
        prepared.cameras.len(),
        None,
    )?;
    policy.action_context(&tokens, &prepared)
}

/// Teacher, two-step trace and (`held_out`) 4-step Euler from `noise`, each over the velocity
/// field a request with `guide` gets ([`Policy::velocity_field`]).
pub fn collect_one(
    policy: &Policy,
    ctx: &ActionContext,
    noise: &Tensor,
    guide: Option<&Guide>,
    held_out: bool,
) -> Result<Collected> {
    let to_f32 = |t: Tensor| t.to_dtype(DType::F32);
    let field = |steps| policy.velocity_field(ctx, Sampler::Euler { steps }, guide);
    let target = euler(noise, 10, field(10))?;
    // The adaptor only combines x_start, v0 and v_mid at the end (`two_step` steps to x_mid with
    // the plain -(1 - t_mid) v0, guidance acts inside the field, and a guided chunk's fade of the
    // adaptor's correction is applied to that combination), so the trace, guided or not, is
    // the same whatever adaptor serves it and one collection pass fits and scores any adaptor.
    // Guided, v0 is the guided v'0: what a guided request feeds the adaptor too.
    let trace = two_step(
        noise,
        policy.two_step_mid(),
        None,
        None,
        policy.velocity_field(ctx, Sampler::TwoStep, guide),
    )?;
    let euler4 = if held_out {
        Some(to_f32(euler(noise, 4, field(4))?)?)
    } else {
        None
    };
    let sample = CalibrationSample {
        x_start: to_f32(noise.clone())?,
        v0: to_f32(trace.v0)?,
        v_mid: to_f32(trace.v_mid)?,
        target: to_f32(target)?,
    };
    Ok(Collected { sample, euler4 })
}

/// Runs teacher and student on every observation; samples from `held_out_from` on also get 4-step
/// Euler. `on_sample` is called after each sample (progress).
pub fn collect_samples(
    policy: &Policy,
    observations: &[OwnedObservation],
    held_out_from: usize,
    seed: u64,
    mut on_sample: impl FnMut(),
) -> anyhow::Result<Vec<Collected>> {
    observations
        .iter()
        .enumerate()
        .map(|(i, obs)| {
            let one = || -> Result<Collected> {
                let ctx = action_context(policy, obs)?;
                let noise = policy.noise(Some(noise_seed(seed, i)))?;
                collect_one(policy, &ctx, &noise, None, i >= held_out_from)
            };
            let c = one().with_context(|| format!("calibration sample {i}"))?;
            on_sample();
            Ok(c)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::synthetic::synthetic_observations;
    use crate::model::LoadOptions;
    use candle_core::Device;

    #[test]
    fn collection_is_reproducible_and_only_held_out_samples_get_euler4() {
        let policy = Policy::load("tiny", &LoadOptions::default(), &Device::Cpu).unwrap();
        let obs = synthetic_observations(policy.config(), policy.state_dim(), 2, "go", 0.3, 3);
        let a = collect_samples(&policy, &obs, 2, 3, || {}).unwrap();
        let mut calls = 0;
        let b = collect_samples(&policy, &obs, 1, 3, || calls += 1).unwrap();
        assert_eq!(calls, 2);
        // Same seed, same sample: the teacher target is bit-identical.
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(flat(&a[1].sample.target), flat(&b[1].sample.target));
        assert!(a[1].euler4.is_none() && b[1].euler4.is_some() && b[0].euler4.is_none());
        // Distinct noise per sample and per run seed.
        assert_ne!(flat(&a[0].sample.x_start), flat(&a[1].sample.x_start));
        let c = collect_samples(&policy, &obs[..1], 1, 4, || {}).unwrap();
        assert_ne!(flat(&a[0].sample.x_start), flat(&c[0].sample.x_start));
        assert_ne!(noise_seed(0, 1), noise_seed(1, 0));
    }
}
