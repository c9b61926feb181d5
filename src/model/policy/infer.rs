//! A request's stages where they run on their own, and what both paths share: the ViT
//! stage by the session's state and the drift rule (a reuse chunk), the prefix with prefix
//! reuse, a warm start's sampling, and the checks of a request's options. `batch` runs
//! every Act, alone or with others, through these.

use candle_core::Tensor;

use crate::model::error::{ModelError, Result};
use crate::model::input::preprocess::Prepared;
use crate::model::layers::expert::ActionContext;
use crate::model::reuse::{
    select_rows, ChunkKind, ChunkPlan, Drift, FullReason, ReuseConfig, ReuseKey, ReuseState,
};
use crate::model::sampling::rtc;
use crate::model::sampling::rtc::Guide;
use crate::model::sampling::sampler::Sampler;
use crate::model::sampling::warm::{self, ColdReason, Start, WarmFacts};

use crate::model::policy::types::{check_noise, InferOptions, ReuseFacts};
use crate::model::policy::{Policy, PrefixRun};

impl Policy {
    /// The shape of a request's initial noise: [action_horizon, the model's action dim]
    /// (the padded one the sampler runs in, not the robot's; LeRobot's noise tensor
    /// without its batch axis).
    pub fn noise_shape(&self) -> [usize; 2] {
        [self.cfg.action_horizon, self.cfg.action_dim]
    }

    /// A request's own initial noise as the sampler's x_1, [H, D] on the policy's device
    /// (checked as [`check_noise`] does).
    pub(super) fn given_noise(&self, noise: &[f32]) -> Result<Tensor> {
        check_noise(noise, self.noise_shape())?;
        let [h, d] = self.noise_shape();
        Ok(Tensor::from_slice(noise, (h, d), &self.device)?)
    }

    /// The ViT stage: a full chunk or a reuse chunk as the session's state (and the
    /// drift rule) decide. Returns the image tokens, the facts, and on a reuse chunk the
    /// rows it recomputed.
    pub(super) fn encode_images(
        &self,
        session: &mut ReuseState,
        prepared: &Prepared,
        key: ReuseKey,
        reuse: Option<&ReuseConfig>,
    ) -> Result<(Tensor, ReuseFacts, Option<Vec<u32>>)> {
        let cameras = prepared.cameras.len();
        let per_camera = self.cfg.vision.tokens_per_image();
        let total = cameras * per_camera;
        let facts = |kind, full_reason, recomputed, drift| ReuseFacts {
            kind,
            full_reason,
            tokens_recomputed: recomputed,
            tokens_total: total,
            prefix_tokens_recomputed: 0,
            prefix_tokens_total: 0,
            drift,
        };
        let mut drift = None;
        let mut plan = session.plan(&key, reuse);
        if plan == ChunkPlan::Reuse {
            let r = reuse.expect("a reuse plan implies a reuse config");
            let mut cache = session.take_cache().expect("a reuse plan implies a cache");
            let step = self
                .vit
                .key_similarities(self.compute, &prepared.patches, cameras, &cache)
                .and_then(|(x0, sims)| {
                    let d = Drift::measure(&sims, per_camera);
                    drift = Some(d);
                    if r.drift_rule().is_some_and(|rule| rule.fires(&d)) {
                        return Ok(None);
                    }
                    let rows = select_rows(&sims, per_camera, r.tokens_to_update(per_camera));
                    let tokens = self.vit.forward_reuse(
                        self.compute,
                        x0,
                        &rows,
                        cameras,
                        r.mode,
                        &mut cache,
                    )?;
                    Ok(Some((tokens, rows)))
                });
            match step {
                Ok(Some((tokens, rows))) => {
                    session.finish_reuse(cache);
                    let f = facts(ChunkKind::Reuse, None, rows.len(), drift);
                    return Ok((tokens, f, Some(rows)));
                }
                // The drift rule fired: the stale cache is replaced below.
                Ok(None) => plan = ChunkPlan::Full(FullReason::Drift),
                Err(e) => {
                    // The cache may be half updated: start the session cold next time.
                    session.clear();
                    return Err(e);
                }
            }
        }
        let ChunkPlan::Full(reason) = plan else {
            unreachable!("reuse plans returned above")
        };
        let (tokens, cache) = self.vit.forward_full(
            self.compute,
            &prepared.patches,
            cameras,
            reuse.map(|r| r.mode),
        )?;
        session.store_full(key, cache);
        Ok((
            tokens,
            facts(ChunkKind::Full, Some(reason), total, drift),
            None,
        ))
    }

    /// The prefix image tokens the ViT rows `vit_rows` recomputed reach: the same rows,
    /// or with SmolVLA's pixel shuffle every token a recomputed patch is part of (sorted).
    fn prefix_rows(&self, vit_rows: &[u32]) -> Vec<u32> {
        let s = self.cfg.smolvla.map_or(1, |m| m.scale_factor) as u32;
        if s == 1 {
            return vit_rows.to_vec();
        }
        let v = &self.cfg.vision;
        let side = (v.image_size / v.patch_size) as u32;
        let (patches, tokens) = (side * side, (side / s) * (side / s));
        let mut out: Vec<u32> = vit_rows
            .iter()
            .map(|&r| {
                let (camera, p) = (r / patches, r % patches);
                let (row, col) = (p / side, p % side);
                camera * tokens + (row / s) * (side / s) + col / s
            })
            .collect();
        out.sort_unstable();
        out.dedup();
        out
    }

    /// The prefix stage, with prefix reuse where the options allow and the session holds
    /// the last chunk's prefix K/V; keeps this chunk's for the next.
    pub(super) fn run_prefix(
        &self,
        session: &mut ReuseState,
        image_tokens: &Tensor,
        prepared: &Prepared,
        opts: &InferOptions,
        rows: Option<&[u32]>,
        facts: &mut ReuseFacts,
    ) -> Result<ActionContext> {
        let llm = opts.reuse.is_some_and(|r| r.llm);
        let rows = rows.map(|r| self.prefix_rows(r));
        let rows = rows.as_deref();
        let images = image_tokens.dim(0)?;
        let total = images + prepared.token_ids.len();
        let cached = session.take_prefix().filter(|c| c.len() == images);
        let (ctx, kept, recomputed) = match (llm, rows, cached) {
            (true, Some(rows), Some(mut cache)) => {
                let run = PrefixRun::Reuse {
                    rows,
                    cache: &mut cache,
                };
                let (ctx, _) = self.prefix(image_tokens, prepared, run)?;
                (ctx, Some(cache), rows.len() + prepared.token_ids.len())
            }
            _ => {
                let (ctx, kv) = self.prefix(image_tokens, prepared, PrefixRun::Full)?;
                let kept = if llm { Some(kv.head(images)?) } else { None };
                (ctx, kept, total)
            }
        };
        session.store_prefix(kept);
        facts.prefix_tokens_recomputed = recomputed;
        facts.prefix_tokens_total = total;
        Ok(ctx)
    }

    /// A warm-start request's chunk: from the shifted last chunk when `start` has one,
    /// else cold by the two-step sampler (with its adaptor).
    pub(super) fn sample_warm_or_cold(
        &self,
        ctx: &ActionContext,
        noise: &Tensor,
        start: Start,
        steps: usize,
        opts: &InferOptions,
        guide: Option<&Guide>,
    ) -> Result<(Tensor, Option<WarmFacts>)> {
        Ok(match start {
            Start::Warm { shifted, executed } => {
                let tau = opts.warm.start_time;
                let x = warm::noised_start(noise, &shifted, tau, &self.device)?;
                let facts = WarmFacts::started_warm(executed, tau, steps);
                (self.sample_warm(ctx, &x, tau, steps, guide)?, Some(facts))
            }
            Start::Cold(why) => {
                let facts = WarmFacts::started_cold(why);
                let x = self.sample_guided(ctx, noise, Sampler::TwoStep, guide)?;
                (x, Some(facts))
            }
        })
    }
}

/// A warm-start request's settings, checked before any stage runs: the step count, the
/// start time, and that the shift is known (`executed`, or RTC options to resolve it).
pub(super) fn check_warm(opts: &InferOptions, steps: usize, horizon: usize) -> Result<()> {
    warm::check_steps(steps)?;
    opts.warm.validate(horizon)?;
    if opts.warm.executed.is_none() && opts.rtc.is_none() {
        return Err(ModelError::invalid(
            "executed",
            "the warm-start sampler needs the actions of the last chunk the robot had \
             executed when it took this observation: send `executed` (or RTC's \
             `rtc.executed` / `rtc.hz`), or start the server with --warm-executed",
        ));
    }
    Ok(())
}

/// RTC's reason for having nothing to continue, as warm start's.
pub(super) fn warm_cold_reason(why: rtc::ColdReason) -> ColdReason {
    match why {
        rtc::ColdReason::NoCommittedChunk => ColdReason::NoPreviousChunk,
        rtc::ColdReason::PromptChanged => ColdReason::PromptChanged,
        rtc::ColdReason::CommittedChunkExhausted => ColdReason::PreviousChunkExhausted,
    }
}
