//! `Policy`: the loaded model, shared by all sessions, and its inference call.

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::model::config::ModelConfig;
use crate::model::error::{ModelError, Result};
use crate::model::input::preprocess::{Observation, Prepared, Preprocessor};
use crate::model::input::robot_io::RobotIo;
use crate::model::input::tokenizer::PromptTokenizer;
use crate::model::kernels::path::Compute;
use crate::model::layers::expert::{ActionContext, ActionExpert};
use crate::model::layers::gemma::{Context, GemmaStack, KvCache};
use crate::model::layers::vit::Vit;
use crate::model::sampling::adaptor::Adaptor;
use crate::model::sampling::rtc::Guide;
use crate::model::sampling::sampler::{euler, two_step, Sampler};
use crate::model::sampling::schedule::MidTime;
use crate::model::sampling::warm::{check_steps, euler_from};

mod batch;
pub use batch::{BatchItem, MAX_BATCH_ROWS};
mod infer;
mod load;
mod types;

pub use load::LoadOptions;
pub use types::*;

pub struct Policy {
    cfg: ModelConfig,
    device: Device,
    /// What the weights are stored and multiplied in (see `precision`).
    dtype: DType,
    /// Which code runs every stage (`--kernels`, `--cpu-isa`), decided at load.
    compute: Compute,
    vit: Vit,
    embed_tokens: Tensor,
    vlm: GemmaStack,
    expert: ActionExpert,
    tokenizer: PromptTokenizer,
    adaptor: Option<Adaptor>,
    /// The two-step mid time without an adaptor (with one, the adaptor's).
    two_step_mid: MidTime,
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
    pub fn compute(&self) -> Compute {
        self.compute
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
    /// Where two-step sampling takes its second velocity: the adaptor's mid time when one
    /// is fitted (its corrections hold there only), else the one the policy was loaded with.
    pub fn two_step_mid(&self) -> MidTime {
        self.adaptor
            .as_ref()
            .map_or(self.two_step_mid, Adaptor::mid_time)
    }
    pub fn set_two_step_mid(&mut self, mid: MidTime) {
        self.two_step_mid = mid;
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
            variant: c.variant,
            cameras: c.cameras.clone(),
            image_size: c.vision.image_size,
            action_horizon: c.action_horizon,
            action_dim: self.io.as_ref().map_or(c.action_dim, |io| io.action_dim),
            state_dim: self.io.as_ref().map_or(c.state_dim, |io| io.state_dim),
            state_scale: self.io.as_ref().map_or(Vec::new(), |io| io.state.scale()),
            max_prompt_tokens: c.max_prompt_tokens,
            adaptor_fitted: self.adaptor.is_some(),
            two_step_mid_time: self.two_step_mid().time(),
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

    /// The prompt's token embeddings, scaled as the prefix takes them.
    fn language(&self, prepared: &Prepared) -> Result<Tensor> {
        let ids = Tensor::new(prepared.token_ids.as_slice(), &self.device)?;
        Ok((self.embed_tokens.index_select(&ids, 0)? * (self.cfg.vlm.width as f64).sqrt())?)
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
        let lang = self.language(prepared)?;
        let images = image_tokens.dim(0)? as u32;
        let lang_positions = images..images + lang.dim(0)? as u32;
        let (_, kv) = match run {
            PrefixRun::Full => {
                let x = Tensor::cat(&[image_tokens, &lang], 0)?;
                let positions: Vec<u32> = (0..x.dim(0)? as u32).collect();
                self.vlm
                    .forward(self.compute, &x, &positions, Context::None, None, false)?
            }
            PrefixRun::Reuse { rows, cache } => {
                let picked = image_tokens.index_select(&Tensor::new(rows, &self.device)?, 0)?;
                let x = Tensor::cat(&[&picked, &lang], 0)?;
                let positions: Vec<u32> = rows.iter().copied().chain(lang_positions).collect();
                let context = Context::Reuse { cache, rows };
                self.vlm
                    .forward(self.compute, &x, &positions, context, None, false)?
            }
        };
        let state = Tensor::new(prepared.state.as_slice(), &self.device)?;
        let ctx = self
            .expert
            .context(self.compute, kv.clone(), &state, &self.vlm)?;
        Ok((ctx, kv))
    }

    /// v(x, t) for actions `x` [H, D].
    pub fn velocity(&self, ctx: &ActionContext, x: &Tensor, t: f32) -> Result<Tensor> {
        self.velocity_on(self.compute, ctx, x, t)
    }

    /// v(x, t) with the expert on route `c`: the traced one for a backward pass through
    /// it (`autodiff::Traced::run` hands it over), else the policy's own.
    pub fn velocity_on(
        &self,
        c: Compute,
        ctx: &ActionContext,
        x: &Tensor,
        t: f32,
    ) -> Result<Tensor> {
        self.expert.velocity(c, ctx, x, t)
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
        let mid = self.two_step_mid();
        let step = move |t: f32| match sampler {
            Sampler::Euler { steps } => 1.0 / steps.max(1) as f32,
            Sampler::TwoStep if t >= 1.0 => mid.first_step(),
            // A warm start that found no start is sampled as two-step; a warm one spans
            // its own start time, which `sample_warm` gives.
            Sampler::TwoStep | Sampler::Warm { .. } => mid.time(),
        };
        self.velocity_field_spanning(ctx, step, guide)
    }

    /// [`Self::velocity_field`] with each evaluation's step length (in time) given by
    /// `step(t)`, what caps the guidance weight.
    fn velocity_field_spanning<'a>(
        &'a self,
        ctx: &'a ActionContext,
        step: impl Fn(f32) -> f32 + 'a,
        guide: Option<&'a Guide>,
    ) -> impl Fn(&Tensor, f32) -> Result<Tensor> + 'a {
        move |x: &Tensor, t: f32| match guide {
            Some(g) => g.guided(x, t, step(t), self.compute, |c, x| {
                self.velocity_on(c, ctx, x, t)
            }),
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
            // Without a start (`sample_warm` takes one), a warm-start chunk is cold.
            Sampler::TwoStep | Sampler::Warm { .. } => {
                let prefix = guide.map(Guide::prefix_weights);
                Ok(two_step(noise, self.two_step_mid(), self.adaptor.as_ref(), prefix, v)?.x)
            }
        }
    }

    /// A warm-started chunk: `steps` Euler steps from `start` (the shifted last chunk
    /// noised to `tau`, `sampling::warm::noised_start`) to t = 0, each velocity pulled
    /// toward the committed chunk by `guide` when one is given.
    pub fn sample_warm(
        &self,
        ctx: &ActionContext,
        start: &Tensor,
        tau: f32,
        steps: usize,
        guide: Option<&Guide>,
    ) -> Result<Tensor> {
        check_steps(steps)?;
        let span = tau / steps as f32;
        let v = self.velocity_field_spanning(ctx, move |_| span, guide);
        euler_from(start, tau, steps, v)
    }
}

#[cfg(test)]
mod tests;

#[cfg(test)]
mod batch_tests;

#[cfg(test)]
mod reuse_tests;

#[cfg(test)]
mod rtc_tests;

#[cfg(test)]
mod smolvla_tests;

#[cfg(test)]
mod vjp_tests;

#[cfg(test)]
mod warm_tests;
