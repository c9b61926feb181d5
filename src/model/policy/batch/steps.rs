//! The batch's expert stage: every unguided request's sampler in lockstep, the velocities
//! due at the same flow time as one expert call; RTC-guided requests alone (their
//! guidance differentiates through the expert).

use candle_core::Tensor;

use super::{shared, Act, BatchItem};
use crate::model::error::{ModelError, Result};
use crate::model::layers::expert::ActionContext;
use crate::model::policy::infer::warm_cold_reason;
use crate::model::policy::Policy;
use crate::model::reuse::FullReason;
use crate::model::sampling::rtc::{Guide, Resolution};
use crate::model::sampling::sampler::Sampler;
use crate::model::sampling::steps::{EulerSteps, Steps, TwoStepSteps};
use crate::model::sampling::warm::{self, ColdReason, Start, WarmFacts};

impl Policy {
    /// Every request's sampler; the unguided ones in lockstep, all velocities due at the
    /// same flow time as one expert call.
    pub(super) fn expert_stage(&self, items: &mut [BatchItem], acts: &mut [Act]) {
        let mut running: Vec<(usize, Box<dyn Steps + '_>)> = Vec::new();
        for (a, act) in acts.iter_mut().enumerate() {
            match self.start_sampler(&mut items[act.item], act) {
                Ok(Some(steps)) => running.push((a, steps)),
                Ok(None) => {}
                Err(e) => act.failed = Some(e),
            }
        }
        loop {
            let mut due: Vec<(u32, Vec<usize>)> = Vec::new();
            for (r, (_, steps)) in running.iter().enumerate() {
                if let Some((_, t)) = steps.want() {
                    match due.iter_mut().find(|(bits, _)| *bits == t.to_bits()) {
                        Some((_, members)) => members.push(r),
                        None => due.push((t.to_bits(), vec![r])),
                    }
                }
            }
            if due.is_empty() {
                break;
            }
            let mut failed = Vec::new();
            for (bits, members) in due {
                let ctxs: Vec<&ActionContext> = members
                    .iter()
                    .map(|&r| {
                        acts[running[r].0]
                            .ctx
                            .as_ref()
                            .expect("the prefix stage ran")
                    })
                    .collect();
                let xs: Vec<&Tensor> = members
                    .iter()
                    .map(|&r| running[r].1.want().expect("due").0)
                    .collect();
                match self
                    .expert
                    .velocities(self.compute, &ctxs, &xs, f32::from_bits(bits))
                {
                    Ok(vs) => {
                        for (&r, v) in members.iter().zip(vs) {
                            if let Err(e) = running[r].1.give(v) {
                                failed.push((r, e));
                            }
                        }
                    }
                    Err(e) => failed.extend(members.iter().map(|&r| (r, shared(&e)))),
                }
            }
            for (r, e) in failed {
                acts[running[r].0].failed = Some(e);
            }
            running.retain(|(a, _)| acts[*a].failed.is_none());
        }
        for (a, steps) in running {
            match steps.finish() {
                Ok(x) => {
                    acts[a].sample = Some(x);
                }
                Err(e) => acts[a].failed = Some(e),
            }
        }
    }

    /// A request's sampler: a guided one runs here to the end (Some is never returned
    /// for it); an unguided one comes back as steps for the lockstep loop.
    fn start_sampler(
        &self,
        it: &mut BatchItem,
        act: &mut Act,
    ) -> Result<Option<Box<dyn Steps + '_>>> {
        let opts = it.opts;
        let ctx = act.ctx.as_ref().expect("the prefix stage ran");
        let noise = match &opts.noise {
            Some(given) => self.given_noise(given)?,
            None => self.noise(opts.seed)?,
        };
        let plan = match &act.rtc {
            Some(Resolution::Plan(p)) => Some(p),
            _ => None,
        };
        let guide = match (plan, it.session.committed(), &opts.rtc) {
            (Some(p), Some(c), Some(r)) if r.guidance => {
                Some(Guide::new(p, c, r.max_guidance, &self.device)?.with_mode(r.mode))
            }
            _ => None,
        };
        let facts = &act.images.as_ref().expect("the ViT stage ran").1;
        let scene_cut = facts.full_reason == Some(FullReason::Drift);
        let start = match opts.sampler {
            Sampler::Warm { .. } => Some(match opts.warm.executed.or(plan.map(|p| p.executed)) {
                Some(e) => warm::resolve(it.session.committed(), act.prompt, e, scene_cut),
                // check_warm let it through for its RTC options, which found nothing to
                // continue.
                None => Start::Cold(match &act.rtc {
                    Some(Resolution::Cold(why)) => warm_cold_reason(*why),
                    _ => ColdReason::NoPreviousChunk,
                }),
            }),
            _ => None,
        };
        if let Some(g) = &guide {
            let (x, warm) = match (opts.sampler, start) {
                (Sampler::Warm { steps }, Some(start)) => {
                    self.sample_warm_or_cold(ctx, &noise, start, steps, opts, Some(g))?
                }
                (sampler, _) => (self.sample_guided(ctx, &noise, sampler, Some(g))?, None),
            };
            (act.sample, act.warm, act.guided) = (Some(x), warm, true);
            return Ok(None);
        }
        let mid = self.two_step_mid();
        let two_step =
            |x: &Tensor| Box::new(TwoStepSteps::new(x, mid, self.adaptor.as_ref(), None));
        let (steps, warm): (Box<dyn Steps + '_>, _) = match (opts.sampler, start) {
            (Sampler::Euler { steps }, _) if steps > 0 => {
                (Box::new(EulerSteps::new(&noise, 1.0, steps)), None)
            }
            (Sampler::Euler { .. }, _) => {
                return Err(ModelError::invalid(
                    "sampler",
                    "euler needs at least one step",
                ))
            }
            (Sampler::Warm { steps }, Some(Start::Warm { shifted, executed })) => {
                warm::check_steps(steps)?;
                let tau = opts.warm.start_time;
                let x = warm::noised_start(&noise, &shifted, tau, &self.device)?;
                let facts = WarmFacts::started_warm(executed, tau, steps);
                (Box::new(EulerSteps::new(&x, tau, steps)), Some(facts))
            }
            (Sampler::Warm { .. }, Some(Start::Cold(why))) => {
                let facts = WarmFacts::started_cold(why);
                (two_step(&noise), Some(facts))
            }
            _ => (two_step(&noise), None),
        };
        act.warm = warm;
        Ok(Some(steps))
    }
}
