//! `vla-serve calibrate --rtc`: calibration under real-time chunking guidance.
//!
//! Every observation gets the unguided runs of [`collect`](super::collect) and, from the same
//! noise, the same runs again over the guided velocity field a request with RTC gets: a
//! committed chunk and an RTC plan per sample. The committed chunk is the guided 10-step
//! teacher's chunk for the previous frame, what a robot served by the 10-step policy with RTC
//! holds when it takes this frame; the teacher's and not the two-step student's, so the
//! collection does not depend on the adaptor it is used to fit. The first frame follows a cold
//! chunk: the unguided teacher on it from a noise seed no sample uses.
//!
//! Plans (seeded per sample, [`draw_counts`]): delay d in [1, ceil(H / 5)], execution horizon s
//! in [max(d, H / 4), min(H - d, 3H / 4)] and executed e = s - d, i.e. a client that executes s
//! actions of each chunk and asks for the next d actions before its switch. They are resolved
//! by [`rtc::resolve`] as the server resolves a request's, so every plan is one it could serve.

use std::time::Instant;

use anyhow::{ensure, Context};
use candle_core::{DType, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::collect::{action_context, collect_one, noise_seed, Collected};
use crate::model::sampling::rtc;
use crate::model::sampling::rtc::{Committed, Guide, Plan, Resolution, RtcOptions};
use crate::model::{OwnedObservation, Policy};
use crate::transport::wire::WireName;

/// One sample unguided and guided, from the same noise.
pub struct RtcCollected {
    pub unguided: Collected,
    pub guided: Collected,
    pub plan: Plan,
    /// The committed actions the new chunk's first d continue, C[e..e + d]: [d, D] f32.
    pub prefix_target: Tensor,
}

/// (executed e, delay d, execution horizon s) of sample `index`, seeded; valid for any
/// horizon >= 2 (d <= s <= H - d, e + d <= H - d).
pub fn draw_counts(horizon: usize, seed: u64, index: usize) -> (usize, usize, usize) {
    let h = horizon;
    let mut rng = ChaCha8Rng::seed_from_u64(noise_seed(seed, index) ^ 0x5254_435F_504C_414E);
    let d = rng.random_range(1..=h.div_ceil(5).clamp(1, h / 2));
    let lo = (h / 4).max(d);
    let hi = (3 * h / 4).min(h - d).max(lo);
    let s = rng.random_range(lo..=hi);
    (s - d, d, s)
}

/// A chunk [H, D] in model units as a session commits it (robot units are not needed here:
/// guidance targets the model units).
fn committed(chunk: &Tensor, prompt: &str) -> crate::model::Result<Committed> {
    let (horizon, dim) = chunk.dims2()?;
    let model: Vec<f32> = chunk.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    Ok(Committed {
        robot: model.clone(),
        robot_dim: dim,
        model,
        model_dim: dim,
        horizon,
        prompt: prompt.into(),
        sent_at: Instant::now(),
    })
}

/// Unguided and guided runs on every observation (see the module doc); samples from
/// `held_out_from` on also get 4-step Euler both ways.
pub fn collect_rtc(
    policy: &Policy,
    observations: &[OwnedObservation],
    held_out_from: usize,
    seed: u64,
    max_guidance: f32,
    mut on_sample: impl FnMut(),
) -> anyhow::Result<Vec<RtcCollected>> {
    let h = policy.config().action_horizon;
    ensure!(
        h >= 2,
        "--rtc needs an action horizon of at least 2, got {h}"
    );
    let device = policy.device();
    let mut previous: Option<Tensor> = None;
    let mut out = Vec::with_capacity(observations.len());
    for (i, obs) in observations.iter().enumerate() {
        let one = || -> anyhow::Result<(RtcCollected, Tensor)> {
            let ctx = action_context(policy, obs)?;
            let held_out = i >= held_out_from;
            let chunk = match &previous {
                Some(c) => c.clone(),
                None => {
                    let cold = policy.noise(Some(noise_seed(seed, usize::MAX)))?;
                    crate::model::sampling::sampler::euler(&cold, 10, |x, t| {
                        policy.velocity(&ctx, x, t)
                    })?
                }
            };
            let c = committed(&chunk, &obs.prompt)?;
            let (e, d, s) = draw_counts(h, seed, i);
            let opts = RtcOptions {
                executed: Some(e),
                delay: Some(d),
                horizon: Some(s),
                max_guidance,
                ..RtcOptions::default()
            };
            let plan = match rtc::resolve(&opts, Some(&c), obs.prompt.as_str(), h, Instant::now())?
            {
                Resolution::Plan(p) => p,
                Resolution::Cold(why) => {
                    anyhow::bail!("plan e {e} d {d} s {s}: {}", why.wire_name())
                }
            };
            let guide = Guide::new(&plan, &c, max_guidance, device)?;
            let noise = policy.noise(Some(noise_seed(seed, i)))?;
            let unguided = collect_one(policy, &ctx, &noise, None, held_out)?;
            let guided = collect_one(policy, &ctx, &noise, Some(&guide), held_out)?;
            let prefix_target = chunk.to_dtype(DType::F32)?.narrow(0, e, d)?;
            let next = guided.sample.target.clone();
            let r = RtcCollected {
                unguided,
                guided,
                plan,
                prefix_target,
            };
            Ok((r, next))
        };
        let (r, next) = one().with_context(|| format!("calibration sample {i}"))?;
        previous = Some(next);
        out.push(r);
        on_sample();
    }
    Ok(out)
}
