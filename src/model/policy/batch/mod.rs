//! Several sessions' Acts at once, one pass per stage: the full ViT chunks of the batch
//! as one ViT call (grouped by what they keep for reuse), the prefixes that run whole as
//! one stack call (each attending within itself), and the sampler steps of every
//! unguided request as one expert call per flow time. A reuse chunk, a prefix-reuse
//! prefix and an RTC-guided chunk run on their own inside their stage: each touches
//! session caches or a backward pass that a batch does not share. A request that fails
//! fails alone; the others of its batch carry on.

use candle_core::{DType, Tensor};
use std::time::Instant;

use crate::model::error::{ModelError, Result};
use crate::model::input::preprocess::{Observation, Prepared};
use crate::model::input::prompt_digest::PromptDigest;
use crate::model::layers::expert::ActionContext;
use crate::model::reuse::{ReuseKey, ReuseMode, ReuseState};
use crate::model::sampling::rtc::{self, Committed, Resolution};
use crate::model::sampling::sampler::Sampler;
use crate::model::sampling::warm::WarmFacts;

use crate::model::policy::infer::check_warm;
use crate::model::policy::types::{
    check_noise, InferOptions, InferOutput, ReuseFacts, StageTimings,
};
use crate::model::policy::Policy;

/// One request of a batch: its session's state, its observation and its options.
pub struct BatchItem<'a, 'o> {
    pub session: &'a mut ReuseState,
    pub obs: &'a Observation<'o>,
    pub opts: &'a InferOptions,
}

/// A request in flight through the stages: what each has made of it so far.
struct Act {
    item: usize,
    prepared: Prepared,
    prompt: PromptDigest,
    rtc: Option<Resolution>,
    key: Option<ReuseKey>,
    chunk_index: u64,
    images: Option<(Tensor, ReuseFacts, Option<Vec<u32>>)>,
    ctx: Option<ActionContext>,
    /// The sampled chunk, once the expert stage has run.
    sample: Option<Tensor>,
    /// What the warm-start sampler did (set when its sampler starts).
    warm: Option<WarmFacts>,
    /// Sampled with RTC guidance.
    guided: bool,
    failed: Option<ModelError>,
}

/// Most token rows (a request's largest stage: its ViT patches, its prefix or its action
/// tokens) one pass of a batch takes; a request over it runs alone. Batching pays where
/// a request's matmuls are short (a few dozen rows): on a 2-core AVX2 EPYC the f32 gemm
/// ran a 144-wide layer at 82-84 GFLOP/s with 32 rows and 122-149 with 256 (two runs of
/// `examples/gemm_rows.rs`), while past that it gained little or lost (105-135 at 512),
/// and the `small` preset's Acts (about 530 prefix rows) took 20 % longer each when run
/// in pairs. 320 takes 8 of the demo policy's Acts
/// (38 prefix rows each) in one pass.
pub const MAX_BATCH_ROWS: usize = 320;

/// The same error for each request of a batched call that failed.
fn shared(e: &ModelError) -> ModelError {
    match e {
        ModelError::InvalidInput { field, message } => ModelError::invalid(field, message),
        other => ModelError::Config(other.to_string()),
    }
}

/// A tensor of its own: a batched call's rows are views of one storage, which a session
/// must not keep alive (its cache is measured by its own rows).
fn own(t: Tensor, batched: bool) -> Result<Tensor> {
    Ok(if batched { t.copy()? } else { t })
}

/// Splits `rows` [sum of counts, ...] into consecutive pieces of `counts` rows.
fn split_rows(rows: &Tensor, counts: &[usize]) -> Result<Vec<Tensor>> {
    let mut at = 0;
    counts
        .iter()
        .map(|&n| {
            let piece = rows.narrow(0, at, n)?;
            at += n;
            Ok(piece)
        })
        .collect()
}

impl Policy {
    /// One Act: images through the ViT (reusing the session's reference when it can), the
    /// prefix LLM, then the sampler over the action expert: a batch of one
    /// ([`Policy::infer_batch`]).
    pub fn infer(
        &self,
        session: &mut ReuseState,
        obs: &Observation,
        opts: &InferOptions,
    ) -> Result<InferOutput> {
        let mut one = [BatchItem { session, obs, opts }];
        self.infer_batch(&mut one)
            .pop()
            .expect("one request, one answer")
    }

    /// One Act for each item, as one pass per stage (see the module's comment). Each
    /// request's result is the chunk it gets alone (up to the order of a matmul's sums),
    /// and its stage timings are its batch's.
    pub fn infer_batch(&self, items: &mut [BatchItem<'_, '_>]) -> Vec<Result<InferOutput>> {
        self.infer_batch_in_passes(items, MAX_BATCH_ROWS)
    }

    /// [`Self::infer_batch`] in passes of at most `max_rows` rows (see
    /// [`MAX_BATCH_ROWS`]; `usize::MAX`: the whole batch in one pass).
    pub fn infer_batch_in_passes(
        &self,
        items: &mut [BatchItem<'_, '_>],
        max_rows: usize,
    ) -> Vec<Result<InferOutput>> {
        // On a rayon worker, every parallel kernel forks from the thread that runs it
        // (see `infer`).
        rayon::scope(|_| self.infer_batch_here(items, max_rows))
    }

    fn infer_batch_here(
        &self,
        items: &mut [BatchItem<'_, '_>],
        max_rows: usize,
    ) -> Vec<Result<InferOutput>> {
        let start = Instant::now();
        let mut results: Vec<Option<Result<InferOutput>>> = items.iter().map(|_| None).collect();
        let mut acts = Vec::with_capacity(items.len());
        for (i, it) in items.iter_mut().enumerate() {
            match self.begin(i, it) {
                Ok(act) => acts.push(act),
                Err(e) => results[i] = Some(Err(e)),
            }
        }
        // Passes of at most `max_rows` rows, each through all three stages, so only
        // one pass's activations are alive at a time.
        let per_camera = self.cfg.vision.tokens_per_image();
        let rows = |a: &Act| {
            let vit = a.prepared.cameras.len() * per_camera;
            let prefix = vit + a.prepared.token_ids.len();
            vit.max(prefix).max(self.cfg.action_horizon)
        };
        let mut passes: Vec<Vec<Act>> = Vec::new();
        let mut taken = 0usize;
        for act in acts {
            let r = rows(&act);
            match passes.last_mut() {
                Some(pass) if taken.saturating_add(r) <= max_rows => {
                    pass.push(act);
                    taken += r;
                }
                _ => {
                    passes.push(vec![act]);
                    taken = r;
                }
            }
        }
        for mut acts in passes {
            let t = Instant::now();
            self.vit_stage(items, &mut acts);
            let vit = self.settle(t, &mut acts, &mut results);
            let t = Instant::now();
            self.prefix_stage(items, &mut acts);
            let llm = self.settle(t, &mut acts, &mut results);
            let t = Instant::now();
            self.expert_stage(items, &mut acts);
            let action = self.settle(t, &mut acts, &mut results);
            for act in acts {
                // The request's own wait for the passes before its own is in `total`.
                let timings = StageTimings {
                    vit,
                    llm,
                    action,
                    total: start.elapsed(),
                };
                let item = act.item;
                results[item] = Some(self.finish(items[item].session, act, timings));
            }
        }
        results
            .into_iter()
            .map(|r| r.expect("every request answered"))
            .collect()
    }

    /// The end of a stage begun at `t`: the device synchronised (so the time is the
    /// stage's), the requests that failed in it answered and taken out. Returns the
    /// stage's time.
    fn settle(
        &self,
        t: Instant,
        acts: &mut Vec<Act>,
        results: &mut [Option<Result<InferOutput>>],
    ) -> std::time::Duration {
        let synced = self.device.synchronize();
        for act in acts.iter_mut() {
            if let Some(e) = act.failed.take() {
                results[act.item] = Some(Err(e));
            } else if let Err(e) = &synced {
                results[act.item] = Some(Err(ModelError::Config(e.to_string())));
            }
        }
        acts.retain(|a| results[a.item].is_none());
        t.elapsed()
    }

    /// A request's checks and pre-processing, before any stage runs, so a bad request
    /// costs no model time.
    fn begin(&self, item: usize, it: &mut BatchItem<'_, '_>) -> Result<Act> {
        let opts = it.opts;
        if let Some(r) = &opts.reuse {
            r.validate().map_err(|m| ModelError::invalid("reuse", m))?;
        }
        if let Some(n) = &opts.noise {
            check_noise(n, self.noise_shape())?;
        }
        let horizon = self.cfg.action_horizon;
        if let Sampler::Warm { steps } = opts.sampler {
            check_warm(opts, steps, horizon)?;
        }
        let prepared = self.prepare(it.obs)?;
        let prompt = PromptDigest::of(it.obs.prompt);
        let rtc = match &opts.rtc {
            Some(r) => Some(rtc::resolve(
                r,
                it.session.committed(),
                prompt,
                horizon,
                Instant::now(),
            )?),
            None => None,
        };
        let key = ReuseKey {
            prompt,
            cameras: prepared.cameras.clone(),
            sizes: prepared.sizes.clone(),
            mode: opts.reuse.map(|r| r.mode).unwrap_or(ReuseMode::Attention),
        };
        Ok(Act {
            item,
            chunk_index: it.session.chunks(),
            prepared,
            prompt,
            rtc,
            key: Some(key),
            images: None,
            ctx: None,
            sample: None,
            warm: None,
            guided: false,
            failed: None,
        })
    }

    /// The request's answer from its sample: robot units, RTC's facts, the chunk kept
    /// for the session's next.
    fn finish(
        &self,
        session: &mut ReuseState,
        act: Act,
        timings: StageTimings,
    ) -> Result<InferOutput> {
        let horizon = self.cfg.action_horizon;
        let (actions, warm, guided) = (
            act.sample.expect("the expert stage ran"),
            act.warm,
            act.guided,
        );
        let (image_tokens, facts, _) = act.images.expect("the ViT stage ran");
        let model_actions: Vec<f32> = actions.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let (actions, action_dim) = match &self.io {
            Some(io) => (
                io.robot_actions(&model_actions, self.cfg.action_dim),
                io.action_dim,
            ),
            None => (model_actions.clone(), self.cfg.action_dim),
        };
        let rtc_facts = act
            .rtc
            .map(|res| res.facts(guided, &actions, session.committed()));
        // Every chunk is committed, so a session can turn RTC on at any request; one the
        // engine will refuse as not finite never reaches the robot, so it is not kept.
        let committed = actions.iter().all(|a| a.is_finite()).then(|| Committed {
            robot: actions.clone(),
            robot_dim: action_dim,
            model: model_actions,
            model_dim: self.cfg.action_dim,
            horizon,
            prompt: act.prompt,
            sent_at: Instant::now(),
        });
        session.commit(committed);
        Ok(InferOutput {
            actions,
            horizon,
            action_dim,
            timings,
            reuse: facts,
            chunk_index: act.chunk_index,
            prompt_tokens: act.prepared.token_ids.len(),
            prompt_truncated: act.prepared.prompt_truncated,
            image_tokens,
            rtc: rtc_facts,
            warm,
        })
    }
}

mod stages;
mod steps;
