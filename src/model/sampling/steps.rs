//! The samplers as step machines: each says at which actions and flow time it needs the
//! next velocity and takes that velocity back. A batch of requests, each with its own
//! sampler, can then have all its next velocities evaluated in one expert pass; the
//! one-request samplers ([`euler`](super::sampler::euler),
//! [`two_step`](super::sampler::two_step), [`euler_from`](super::warm::euler_from)) run
//! these same machines, so a batched chunk follows exactly the arithmetic of one alone.

use candle_core::Tensor;

use crate::model::error::Result;
use crate::model::sampling::adaptor::Adaptor;
use crate::model::sampling::sampler::{combine, TwoStepTrace};
use crate::model::sampling::schedule::MidTime;

/// A sampler in progress.
pub trait Steps {
    /// The actions and flow time of the next velocity evaluation; None once done.
    fn want(&self) -> Option<(&Tensor, f32)>;
    /// The velocity at what [`Steps::want`] asked for.
    fn give(&mut self, v: Tensor) -> Result<()>;
    /// The sample, once [`Steps::want`] is None.
    fn finish(self: Box<Self>) -> Result<Tensor>;
}

/// Runs `steps` to the end over the velocity field `v`.
pub fn drive(
    steps: &mut dyn Steps,
    mut v: impl FnMut(&Tensor, f32) -> Result<Tensor>,
) -> Result<()> {
    while let Some((x, t)) = steps.want() {
        let velocity = v(x, t)?;
        steps.give(velocity)?;
    }
    Ok(())
}

/// Euler from t = `from` to 0 in `steps` steps: x <- x + dt * v(x, t), dt = -from/steps,
/// time accumulated in f32 as the reference implementation does.
pub struct EulerSteps {
    x: Tensor,
    t: f32,
    dt: f32,
    left: usize,
}

impl EulerSteps {
    pub fn new(x: &Tensor, from: f32, steps: usize) -> EulerSteps {
        EulerSteps {
            x: x.clone(),
            t: from,
            dt: -from / steps as f32,
            left: steps,
        }
    }
    pub fn into_sample(self) -> Tensor {
        self.x
    }
}

impl Steps for EulerSteps {
    fn want(&self) -> Option<(&Tensor, f32)> {
        (self.left > 0).then_some((&self.x, self.t))
    }
    fn give(&mut self, v: Tensor) -> Result<()> {
        self.x = (&self.x + (v * self.dt as f64)?)?;
        self.t += self.dt;
        self.left -= 1;
        Ok(())
    }
    fn finish(self: Box<Self>) -> Result<Tensor> {
        Ok(self.x)
    }
}

/// The two-step sampler: v0 at t = 1, the plain step to `mid`, v_mid there, and the two
/// combined by [`combine`] (the adaptor's coefficients, faded over a guided `prefix`).
pub struct TwoStepSteps<'a> {
    x_start: Tensor,
    mid: MidTime,
    adaptor: Option<&'a Adaptor>,
    prefix: Option<&'a Tensor>,
    v0: Option<Tensor>,
    x_mid: Option<Tensor>,
    v_mid: Option<Tensor>,
}

impl<'a> TwoStepSteps<'a> {
    pub fn new(
        x_start: &Tensor,
        mid: MidTime,
        adaptor: Option<&'a Adaptor>,
        prefix: Option<&'a Tensor>,
    ) -> TwoStepSteps<'a> {
        TwoStepSteps {
            x_start: x_start.clone(),
            mid,
            adaptor,
            prefix,
            v0: None,
            x_mid: None,
            v_mid: None,
        }
    }

    /// Both velocities and the combined sample (what calibration records).
    pub fn into_trace(self) -> Result<TwoStepTrace> {
        let (Some(v0), Some(v_mid)) = (self.v0, self.v_mid) else {
            return Err(crate::model::error::ModelError::Config(
                "a two-step sample was finished before its two velocities".into(),
            ));
        };
        let x = combine(
            &self.x_start,
            &v0,
            &v_mid,
            self.mid,
            self.adaptor,
            self.prefix,
        )?;
        Ok(TwoStepTrace { v0, v_mid, x })
    }
}

impl Steps for TwoStepSteps<'_> {
    fn want(&self) -> Option<(&Tensor, f32)> {
        match (&self.v0, &self.x_mid, &self.v_mid) {
            (None, _, _) => Some((&self.x_start, 1.0)),
            (Some(_), Some(x_mid), None) => Some((x_mid, self.mid.time())),
            _ => None,
        }
    }
    fn give(&mut self, v: Tensor) -> Result<()> {
        match self.v0 {
            None => {
                self.x_mid = Some((&self.x_start + (&v * self.mid.plain_alpha() as f64)?)?);
                self.v0 = Some(v);
            }
            Some(_) => self.v_mid = Some(v),
        }
        Ok(())
    }
    fn finish(self: Box<Self>) -> Result<Tensor> {
        Ok(self.into_trace()?.x)
    }
}
