//! `Policy`: the loaded model, shared by all sessions, and its inference call.

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::time::Instant;

use crate::model::config::ModelConfig;
use crate::model::error::{ModelError, Result};
use crate::model::input::preprocess::{Observation, Prepared, Preprocessor};
use crate::model::input::prompt_digest::PromptDigest;
use crate::model::input::robot_io::RobotIo;
use crate::model::input::tokenizer::PromptTokenizer;
use crate::model::layers::expert::{ActionContext, ActionExpert};
use crate::model::layers::gemma::{Context, GemmaStack, KvCache};
use crate::model::layers::vit::Vit;
use crate::model::reuse::{
    select_rows, ChunkKind, ChunkPlan, Drift, FullReason, ReuseConfig, ReuseKey, ReuseState,
};
use crate::model::sampling::adaptor::Adaptor;
use crate::model::sampling::rtc;
use crate::model::sampling::rtc::{Committed, Guide, Resolution};
use crate::model::sampling::sampler::{euler, two_step, Sampler, TWO_STEP_MID_TIME};

mod load;
mod types;

pub use load::{default_device, LoadOptions};
pub use types::*;

pub struct Policy {
    cfg: ModelConfig,
    device: Device,
    /// What the weights are stored and multiplied in (see `precision`).
    dtype: DType,
    vit: Vit,
    embed_tokens: Tensor,
    vlm: GemmaStack,
    expert: ActionExpert,
    tokenizer: PromptTokenizer,
    adaptor: Option<Adaptor>,
    weights_source: String,
    /// A LeRobot policy's robot units and normalisation; None: the model's own units.
    io: Option<RobotIo>,
    /// How requests become model inputs; follows `io`.
    pre: Preprocessor,
    /// What loading ignored or adjusted (logged at start-up).
    notes: Vec<String>,
}

/// How the prefix LLM runs for one chunk.
enum PrefixRun<'a> {
    Full,
    /// Prefix reuse: the image tokens at `rows` and the language tokens, against `cache`.
    Reuse {
        rows: &'a [u32],
        cache: &'a mut KvCache,
    },
}

fn sync(device: &Device) -> Result<()> {
    Ok(device.synchronize()?)
}

impl Policy {
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }
    pub fn device(&self) -> &Device {
        &self.device
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn vit(&self) -> &Vit {
        &self.vit
    }
    pub fn adaptor(&self) -> Option<&Adaptor> {
        self.adaptor.as_ref()
    }
    pub fn set_adaptor(&mut self, adaptor: Option<Adaptor>) {
        self.adaptor = adaptor;
    }
    pub fn tokenizer(&self) -> &PromptTokenizer {
        &self.tokenizer
    }
    pub fn weights_source(&self) -> &str {
        &self.weights_source
    }
    /// The state length a client sends: the robot's for a LeRobot policy, else the
    /// model's (shorter states are zero-padded).
    pub fn state_dim(&self) -> usize {
        self.io
            .as_ref()
            .map_or(self.cfg.state_dim, |io| io.state_dim)
    }
    pub fn robot_io(&self) -> Option<&RobotIo> {
        self.io.as_ref()
    }
    /// Loading's remarks: ignored files, keys and tensors.
    pub fn load_notes(&self) -> &[String] {
        &self.notes
    }

    /// The model camera a client's camera name answers to (its slot), None if unknown.
    pub fn camera_slot(&self, name: &str) -> Option<usize> {
        self.pre.camera_slot(name)
    }

    pub fn metadata(&self) -> ModelMetadata {
        let c = &self.cfg;
        ModelMetadata {
            name: c.name.clone(),
            variant: c.variant.as_str(),
            cameras: c.cameras.clone(),
            image_size: c.vision.image_size,
            action_horizon: c.action_horizon,
            action_dim: self.io.as_ref().map_or(c.action_dim, |io| io.action_dim),
            state_dim: self.io.as_ref().map_or(c.state_dim, |io| io.state_dim),
            max_prompt_tokens: c.max_prompt_tokens,
            adaptor_fitted: self.adaptor.is_some(),
            action_steps: self
                .io
                .as_ref()
                .map_or(c.action_horizon, |io| io.action_steps),
            tokenizer: self.tokenizer.name(),
            weights: self.weights_source.clone(),
            dtype: crate::model::load::precision::name(self.dtype),
            device: match self.device.location() {
                candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
                candle_core::DeviceLocation::Cpu => "cpu".into(),
                candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
            },
        }
    }

    /// Validates an observation and converts it for the model, by the conventions of
    /// the model's family. Errors name the field.
    pub fn prepare(&self, obs: &Observation) -> Result<Prepared> {
        self.pre.prepare(obs, &self.tokenizer, &self.device)
    }

    /// Runs the prefix LLM over image tokens then language tokens (bidirectional) and
    /// freezes its K/V for the sampler.
    pub fn action_context(
        &self,
        image_tokens: &Tensor,
        prepared: &Prepared,
    ) -> Result<ActionContext> {
        Ok(self.prefix(image_tokens, prepared, PrefixRun::Full)?.0)
    }

    /// The prefix LLM: every token (`PrefixRun::Full`), or with prefix reuse only the
    /// image tokens at `rows` plus the language tokens against `cache`, which is updated
    /// in place. Returns the sampler's context and the prefix's whole K/V.
    fn prefix(
        &self,
        image_tokens: &Tensor,
        prepared: &Prepared,
        run: PrefixRun<'_>,
    ) -> Result<(ActionContext, KvCache)> {
        let ids = Tensor::new(prepared.token_ids.as_slice(), &self.device)?;
        let lang = (self.embed_tokens.index_select(&ids, 0)? * (self.cfg.vlm.width as f64).sqrt())?;
        let images = image_tokens.dim(0)? as u32;
        let lang_positions = images..images + lang.dim(0)? as u32;
        let (_, kv) = match run {
            PrefixRun::Full => {
                let x = Tensor::cat(&[image_tokens, &lang], 0)?;
                let positions: Vec<u32> = (0..x.dim(0)? as u32).collect();
                self.vlm
                    .forward(&x, &positions, Context::None, None, false)?
            }
            PrefixRun::Reuse { rows, cache } => {
                let picked = image_tokens.index_select(&Tensor::new(rows, &self.device)?, 0)?;
                let x = Tensor::cat(&[&picked, &lang], 0)?;
                let positions: Vec<u32> = rows.iter().copied().chain(lang_positions).collect();
                let context = Context::Reuse { cache, rows };
                self.vlm.forward(&x, &positions, context, None, false)?
            }
        };
        let state = Tensor::new(prepared.state.as_slice(), &self.device)?;
        Ok((self.expert.context(kv.clone(), &state)?, kv))
    }

    /// v(x, t) for actions `x` [H, D].
    pub fn velocity(&self, ctx: &ActionContext, x: &Tensor, t: f32) -> Result<Tensor> {
        self.expert.velocity(ctx, x, t)
    }

    /// Standard normal initial noise [H, D]; seeded when `seed` is given.
    pub fn noise(&self, seed: Option<u64>) -> Result<Tensor> {
        let n = self.cfg.action_horizon * self.cfg.action_dim;
        let mut rng = match seed {
            Some(s) => ChaCha8Rng::seed_from_u64(s),
            None => ChaCha8Rng::from_rng(&mut rand::rng()),
        };
        let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
        Ok(Tensor::from_vec(
            v,
            (self.cfg.action_horizon, self.cfg.action_dim),
            &self.device,
        )?)
    }

    /// Samples actions from `noise` with the given sampler.
    pub fn sample(&self, ctx: &ActionContext, noise: &Tensor, sampler: Sampler) -> Result<Tensor> {
        self.sample_guided(ctx, noise, sampler, None)
    }

    /// The velocity field `sampler` integrates: v(x, t), pulled toward the committed
    /// chunk by `guide` when one is given. Calibration runs the samplers over this same
    /// field, so a guided teacher or two-step trace is exactly what a request computes.
    pub fn velocity_field<'a>(
        &'a self,
        ctx: &'a ActionContext,
        sampler: Sampler,
        guide: Option<&'a Guide>,
    ) -> impl Fn(&Tensor, f32) -> Result<Tensor> + 'a {
        // The time each evaluation's step spans: the guidance weight is capped by it.
        let step = move |t: f32| match sampler {
            Sampler::Euler { steps } => 1.0 / steps.max(1) as f32,
            Sampler::TwoStep if t >= 1.0 => 1.0 - TWO_STEP_MID_TIME,
            Sampler::TwoStep => TWO_STEP_MID_TIME,
        };
        move |x: &Tensor, t: f32| match guide {
            Some(g) => g.guided(x, t, step(t), |x| self.velocity(ctx, x, t)),
            None => self.velocity(ctx, x, t),
        }
    }

    /// Samples actions, every velocity pulled toward the committed chunk by `guide`
    /// (real-time chunking) when one is given.
    pub fn sample_guided(
        &self,
        ctx: &ActionContext,
        noise: &Tensor,
        sampler: Sampler,
        guide: Option<&Guide>,
    ) -> Result<Tensor> {
        let v = self.velocity_field(ctx, sampler, guide);
        match sampler {
            Sampler::Euler { steps } if steps > 0 => euler(noise, steps, v),
            Sampler::Euler { .. } => Err(ModelError::invalid(
                "sampler",
                "euler needs at least one step",
            )),
            // A guided chunk fades the adaptor's correction out over its prefix: the
            // adaptor is fitted over whole chunks and cannot see the plan, and inside the
            // prefix the guidance's target (the committed actions) must win. Unguided, the
            // adaptor's result is unchanged.
            Sampler::TwoStep => {
                let prefix = guide.map(Guide::prefix_weights);
                Ok(two_step(noise, self.adaptor.as_ref(), prefix, v)?.x)
            }
        }
    }

    /// The ViT stage: a full chunk or a reuse chunk as the session's state (and the
    /// drift rule) decide. Returns the image tokens, the facts, and on a reuse chunk the
    /// rows it recomputed.
    fn encode_images(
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
                .key_similarities(&prepared.patches, cameras, &cache)
                .and_then(|(x0, sims)| {
                    let d = Drift::measure(&sims, per_camera);
                    drift = Some(d);
                    if r.drift.is_some_and(|rule| rule.fires(&d)) {
                        return Ok(None);
                    }
                    let rows = select_rows(&sims, per_camera, r.tokens_to_update(per_camera));
                    let tokens = self
                        .vit
                        .forward_reuse(x0, &rows, cameras, r.mode, &mut cache)?;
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
        let (tokens, cache) =
            self.vit
                .forward_full(&prepared.patches, cameras, reuse.map(|r| r.mode))?;
        session.store_full(key, cache);
        Ok((
            tokens,
            facts(ChunkKind::Full, Some(reason), total, drift),
            None,
        ))
    }

    /// The prefix stage, with prefix reuse where the options allow and the session holds
    /// the last chunk's prefix K/V; keeps this chunk's for the next.
    fn run_prefix(
        &self,
        session: &mut ReuseState,
        image_tokens: &Tensor,
        prepared: &Prepared,
        opts: &InferOptions,
        rows: Option<&[u32]>,
        facts: &mut ReuseFacts,
    ) -> Result<ActionContext> {
        let llm = opts.reuse.is_some_and(|r| r.llm);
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

    /// One Act: images through the ViT (reusing the session's reference when it can), the
    /// prefix LLM, then the sampler over the action expert.
    pub fn infer(
        &self,
        session: &mut ReuseState,
        obs: &Observation,
        opts: &InferOptions,
    ) -> Result<InferOutput> {
        // On a rayon worker, every parallel kernel of the Act forks from the thread that
        // runs it; called from elsewhere, each would be injected into the pool while this
        // thread sleeps on a latch, two context switches per kernel (hundreds per Act).
        rayon::scope(|_| self.infer_here(session, obs, opts))
    }

    fn infer_here(
        &self,
        session: &mut ReuseState,
        obs: &Observation,
        opts: &InferOptions,
    ) -> Result<InferOutput> {
        // A rayon worker waiting inside another request's tracked forward (RTC's VJP
        // guidance) may run this Act: it takes the normal kernels all the same.
        let _untracked = crate::model::kernels::autodiff::untracked();
        let start = Instant::now();
        if let Some(r) = &opts.reuse {
            r.validate().map_err(|m| ModelError::invalid("reuse", m))?;
        }
        let prepared = self.prepare(obs)?;
        let prompt = PromptDigest::of(obs.prompt);
        let horizon = self.cfg.action_horizon;
        // Resolved before any stage runs, so a bad RTC request costs no model time.
        let rtc = match &opts.rtc {
            Some(r) => Some(rtc::resolve(
                r,
                session.committed(),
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
            mode: opts
                .reuse
                .map(|r| r.mode)
                .unwrap_or(crate::model::reuse::ReuseMode::Attention),
        };
        let chunk_index = session.chunks();

        let t = Instant::now();
        let (image_tokens, mut facts, rows) =
            self.encode_images(session, &prepared, key, opts.reuse.as_ref())?;
        sync(&self.device)?;
        let vit = t.elapsed();

        let t = Instant::now();
        let ctx = self
            .run_prefix(
                session,
                &image_tokens,
                &prepared,
                opts,
                rows.as_deref(),
                &mut facts,
            )
            .inspect_err(|_| session.clear())?;
        sync(&self.device)?;
        let llm = t.elapsed();

        let t = Instant::now();
        let noise = self.noise(opts.seed)?;
        let plan = match &rtc {
            Some(Resolution::Plan(p)) => Some(p),
            _ => None,
        };
        let guide = match (plan, session.committed(), &opts.rtc) {
            (Some(p), Some(c), Some(r)) if r.guidance => {
                Some(Guide::new(p, c, r.max_guidance, &self.device)?.with_mode(r.mode))
            }
            _ => None,
        };
        let actions = self.sample_guided(&ctx, &noise, opts.sampler, guide.as_ref())?;
        let model_actions: Vec<f32> = actions.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let (actions, action_dim) = match &self.io {
            Some(io) => (
                io.robot_actions(&model_actions, self.cfg.action_dim),
                io.action_dim,
            ),
            None => (model_actions.clone(), self.cfg.action_dim),
        };
        let action = t.elapsed();
        let rtc_facts = rtc.map(|res| res.facts(guide.is_some(), &actions, session.committed()));
        // Every chunk is committed, so a session can turn RTC on at any request; one the
        // engine will refuse as not finite never reaches the robot, so it is not kept.
        let committed = actions.iter().all(|a| a.is_finite()).then(|| Committed {
            robot: actions.clone(),
            robot_dim: action_dim,
            model: model_actions,
            model_dim: self.cfg.action_dim,
            horizon,
            prompt,
            sent_at: Instant::now(),
        });
        session.commit(committed);

        Ok(InferOutput {
            actions,
            horizon: self.cfg.action_horizon,
            action_dim,
            timings: StageTimings {
                vit,
                llm,
                action,
                total: start.elapsed(),
            },
            reuse: facts,
            chunk_index,
            prompt_tokens: prepared.token_ids.len(),
            prompt_truncated: prepared.prompt_truncated,
            image_tokens,
            rtc: rtc_facts,
        })
    }
}

#[cfg(test)]
mod tests;

#[cfg(test)]
mod reuse_tests;

#[cfg(test)]
mod rtc_tests;

#[cfg(test)]
mod vjp_tests;
