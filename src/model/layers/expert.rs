//! The action expert: the suffix (pi0: state token + action tokens; pi0.5: action tokens
//! with adaRMS time conditioning; SmolVLA: causal action tokens, the state token the
//! prefix's last) attending to the frozen prefix K/V, giving the flow velocity v(x_t, t).

use candle_core::{DType, Device, Tensor};

use crate::model::config::ModelConfig;
use crate::model::error::Result;
use crate::model::kernels::linear::transposed;
use crate::model::kernels::path::Compute;
use crate::model::layers::gemma::{Context, GemmaStack, KvCache, Sequence};
use crate::model::layers::tensors::{ExpertTensors, HeadTensors, StackLayout};
use crate::model::weights::scope::LinearTensors;

/// pi0's sinusoidal time embedding: `dim / 2` sines then `dim / 2` cosines of
/// 2 pi t / period, periods geometric from `min_period` to `max_period`.
pub fn sinusoidal_embedding(t: f32, dim: usize, min_period: f64, max_period: f64) -> Vec<f32> {
    let half = dim / 2;
    let mut out = vec![0f32; dim];
    for i in 0..half {
        // f64 like the reference (linspace and powers in float64, then cast).
        let fraction = if half > 1 {
            i as f64 / (half - 1) as f64
        } else {
            0.0
        };
        let period = min_period * (max_period / min_period).powf(fraction);
        let angle = 2.0 * std::f64::consts::PI / period * t as f64;
        out[i] = angle.sin() as f32;
        out[half + i] = angle.cos() as f32;
    }
    out
}

pub const TIME_MIN_PERIOD: f64 = 4e-3;
pub const TIME_MAX_PERIOD: f64 = 4.0;

struct Lin {
    w: Tensor,
    b: Tensor,
}

impl Lin {
    fn build(t: LinearTensors<Tensor>) -> Result<Lin> {
        Ok(Lin {
            w: transposed(&t.weight)?,
            b: t.bias,
        })
    }
    fn apply(&self, c: Compute, x: &Tensor) -> Result<Tensor> {
        Ok(crate::model::kernels::linear::linear(
            c,
            x,
            &self.w,
            Some(&self.b),
            None,
        )?)
    }
}

enum Head {
    Pi0 {
        state_proj: Lin,
        time_in: Lin,
        time_out: Lin,
    },
    Pi05 {
        time_in: Lin,
        time_out: Lin,
    },
    /// pi0's time MLP; the state token runs through the VLM, the prefix's last token.
    SmolVla {
        state_proj: Lin,
        time_in: Lin,
        time_out: Lin,
    },
}

pub struct ActionExpert {
    stack: GemmaStack,
    head: Head,
    action_in: Lin,
    action_out: Lin,
    horizon: usize,
    width: usize,
}

/// Everything a sampler step needs that does not change between steps.
pub struct ActionContext {
    /// Prefix K/V (pi0: followed by the state token's K/V; SmolVLA: with the state token,
    /// and through each cross-attending layer's own K/V projections).
    pub kv: KvCache,
    /// RoPE position of the first action token.
    pub first_position: u32,
}

impl ActionExpert {
    /// Builds the expert from its declared tensors (see [`ExpertTensors`]), matmul
    /// weights in `dt`.
    pub fn build(t: ExpertTensors<Tensor>, cfg: &ModelConfig, dt: DType) -> Result<ActionExpert> {
        let head = match t.head {
            HeadTensors::Pi0 {
                state_proj,
                time_in,
                time_out,
            } => Head::Pi0 {
                state_proj: Lin::build(state_proj)?,
                time_in: Lin::build(time_in)?,
                time_out: Lin::build(time_out)?,
            },
            HeadTensors::Pi05 { time_in, time_out } => Head::Pi05 {
                time_in: Lin::build(time_in)?,
                time_out: Lin::build(time_out)?,
            },
            HeadTensors::SmolVla {
                state_proj,
                time_in,
                time_out,
            } => Head::SmolVla {
                state_proj: Lin::build(state_proj)?,
                time_in: Lin::build(time_in)?,
                time_out: Lin::build(time_out)?,
            },
        };
        let layout = StackLayout::of(cfg, true);
        Ok(ActionExpert {
            stack: GemmaStack::build(t.stack, &cfg.expert, &layout, dt)?,
            head,
            action_in: Lin::build(t.action_in)?,
            action_out: Lin::build(t.action_out)?,
            horizon: cfg.action_horizon,
            width: cfg.expert.width,
        })
    }

    /// Freezes the prefix for sampling. pi0's state token sees only the prefix and itself
    /// (block mask) and does not depend on t, so it runs once here and its K/V join the
    /// frozen context; every step then runs the action tokens alone. SmolVLA's state token
    /// is the prefix's last, through the VLM `vlm`: it sees the prefix and nothing sees
    /// it, so it too runs once here; its cross-attending layers' K/V are projected here.
    pub fn context(
        &self,
        c: Compute,
        prefix: KvCache,
        state: &Tensor,
        vlm: &GemmaStack,
    ) -> Result<ActionContext> {
        let mut one = self.contexts(c, vec![prefix], &[state], vlm)?;
        Ok(one.pop().expect("one request, one context"))
    }

    /// [`Self::context`] for several requests (each its prefix and state): their state
    /// tokens run through the stack as one batched call.
    pub fn contexts(
        &self,
        c: Compute,
        prefixes: Vec<KvCache>,
        states: &[&Tensor],
        vlm: &GemmaStack,
    ) -> Result<Vec<ActionContext>> {
        let (state_proj, stack, smolvla) = match &self.head {
            Head::Pi05 { .. } => {
                return Ok(prefixes
                    .into_iter()
                    .map(|kv| {
                        let first_position = kv.len() as u32;
                        ActionContext { kv, first_position }
                    })
                    .collect())
            }
            Head::SmolVla { state_proj, .. } => (state_proj, vlm, true),
            Head::Pi0 { state_proj, .. } => (state_proj, &self.stack, false),
        };
        let s = state_proj.apply(c, &Tensor::stack(states, 0)?)?;
        let positions: Vec<u32> = prefixes.iter().map(|p| p.len() as u32).collect();
        let mut sequences: Vec<Sequence> = prefixes
            .iter()
            .map(|p| Sequence {
                tokens: 1,
                context: Context::Frozen(p),
            })
            .collect();
        let (_, own) = stack.forward_batch(c, &s, &positions, &mut sequences, None, false)?;
        drop(sequences);
        prefixes
            .iter()
            .zip(own)
            .map(|(prefix, own)| {
                let kv = prefix.concat(&own)?;
                Ok(ActionContext {
                    kv: match smolvla {
                        true => self.stack.cross_context(c, &kv)?,
                        false => kv,
                    },
                    first_position: prefix.len() as u32 + 1,
                })
            })
            .collect()
    }

    fn time_embedding(&self, t: f32, device: &Device) -> Result<Tensor> {
        let emb = sinusoidal_embedding(t, self.width, TIME_MIN_PERIOD, TIME_MAX_PERIOD);
        Ok(Tensor::from_vec(emb, (1, self.width), device)?)
    }

    /// The velocity v(x_t, t) for actions `x` [H, D], in f32 whatever the compute dtype:
    /// the sampler integrates it into x_t in f32.
    /// `c` is the policy's route, or the traced one for a backward pass through it.
    pub fn velocity(&self, c: Compute, ctx: &ActionContext, x: &Tensor, t: f32) -> Result<Tensor> {
        let mut one = self.velocities(c, &[ctx], &[x], t)?;
        Ok(one.pop().expect("one request, one velocity"))
    }

    /// [`Self::velocity`] for several requests at the same flow time `t` (each its own
    /// context and actions): every projection and MLP runs over all their action tokens
    /// at once, attention within each request's own context.
    pub fn velocities(
        &self,
        c: Compute,
        ctxs: &[&ActionContext],
        xs: &[&Tensor],
        t: f32,
    ) -> Result<Vec<Tensor>> {
        let n = xs.len();
        if n != ctxs.len() || n == 0 {
            return Err(crate::model::error::ModelError::Config(
                "a batched velocity needs one context per request".into(),
            ));
        }
        let x = match xs {
            [one] => (*one).clone(),
            _ => Tensor::cat(xs, 0)?,
        };
        let rows = n * self.horizon;
        let time = self.time_embedding(t, x.device())?;
        let actions = self.action_in.apply(c, &x)?;
        let (tokens, modulation) = match &self.head {
            Head::Pi0 {
                time_in, time_out, ..
            }
            | Head::SmolVla {
                time_in, time_out, ..
            } => {
                let time = time
                    .to_dtype(actions.dtype())?
                    .broadcast_as((rows, self.width))?;
                let h = time_in.apply(c, &Tensor::cat(&[&actions, &time], 1)?)?;
                (time_out.apply(c, &candle_nn::ops::silu(&h)?)?, None)
            }
            Head::Pi05 { time_in, time_out } => {
                let h = candle_nn::ops::silu(&time_in.apply(c, &time)?)?;
                let cond = candle_nn::ops::silu(&time_out.apply(c, &h)?)?.squeeze(0)?;
                (actions, self.stack.modulation(&cond)?)
            }
        };
        let positions: Vec<u32> = ctxs
            .iter()
            .flat_map(|ctx| (0..self.horizon as u32).map(|i| ctx.first_position + i))
            .collect();
        let mut sequences: Vec<Sequence> = ctxs
            .iter()
            .map(|ctx| Sequence {
                tokens: self.horizon,
                context: Context::Frozen(&ctx.kv),
            })
            .collect();
        let (out, _) = self.stack.forward_batch(
            c,
            &tokens,
            &positions,
            &mut sequences,
            modulation.as_ref(),
            true,
        )?;
        let v = self
            .action_out
            .apply(c, &out.expect("output requested"))?
            .to_dtype(DType::F32)?;
        match n {
            1 => Ok(vec![v]),
            _ => (0..n)
                .map(|i| Ok(v.narrow(0, i * self.horizon, self.horizon)?))
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_embedding_matches_closed_form() {
        let e = sinusoidal_embedding(0.3, 8, TIME_MIN_PERIOD, TIME_MAX_PERIOD);
        // periods: 4e-3 * 1000^(i/3) = 0.004, 0.04, 0.4, 4.0
        for (i, p) in [0.004f64, 0.04, 0.4, 4.0].iter().enumerate() {
            let a = 2.0 * std::f64::consts::PI * 0.3f32 as f64 / p;
            assert!((e[i] as f64 - a.sin()).abs() < 1e-6, "sin {i}");
            assert!((e[4 + i] as f64 - a.cos()).abs() < 1e-6, "cos {i}");
        }
        let zero = sinusoidal_embedding(0.0, 6, TIME_MIN_PERIOD, TIME_MAX_PERIOD);
        assert_eq!(zero, vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
    }
}
