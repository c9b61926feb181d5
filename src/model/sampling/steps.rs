//! The samplers as step machines: each says at which actions and flow time it needs the
//! next velocity and takes that velocity back. A batch of requests, each with its own
//! sampler, can then have all its next velocities evaluated in one expert pass; the
//! one-request samplers ([`euler`](super::sampler::euler),
//! [`two_step`](super::sampler::two_step), [`euler_from`](super::warm::euler_from)) run
//! these same machines, so a batched chunk follows exactly the arithmetic of one alone.

use candle_core::Tensor;

use crate::model::error::{ModelError, Result};
use crate::model::sampling::adaptor::{Adaptor, TwoStepCoefficients};
use crate::model::sampling::schedule::MidTime;

/// The intermediate results of a two-step sample, also what calibration records.
pub struct TwoStepTrace {
    pub v0: Tensor,
    pub v_mid: Tensor,
    pub x: Tensor,
}

/// The two-step result from its two velocities: `x_start`, `v0` and `v_mid` (taken at `mid`)
/// combined by the adaptor's coefficients (plain two-step Euler without one). An adaptor fitted
/// at another mid time is an error: its corrections are relative to plain two-step at its own.
///
/// With `prefix` (a guided chunk's RTC weights W, `[H, 1]`: 1 for the first d actions, 0 from
/// the execution horizon on) the adaptor's correction is faded out over the guided prefix,
/// `x = W ⊙ x_plain + (1 - W) ⊙ x_adapted` with `x_plain` the plain combination of the same
/// velocities. The adaptor is fitted over whole chunks and cannot see the plan: its correction
/// would pull the first d actions away from the committed ones the guidance reached (on `small`
/// an adaptor fitted without guidance moved them from 0.03 to 0.46 relative L2), and inside the
/// prefix the guidance's target must win. Written as a blend, both ends are exact: the first d
/// actions are plain two-step's and those from the horizon on the adaptor's own. Without
/// `prefix`, or without an adaptor, the result is the coefficients' combination unchanged.
pub fn combine(
    x_start: &Tensor,
    v0: &Tensor,
    v_mid: &Tensor,
    mid: MidTime,
    adaptor: Option<&Adaptor>,
    prefix: Option<&Tensor>,
) -> Result<Tensor> {
    let (h, d) = x_start.dims2()?;
    let plain =
        || TwoStepCoefficients::plain(h, d, mid, x_start.device())?.combine(x_start, v0, v_mid);
    let Some(a) = adaptor else {
        return plain();
    };
    if a.mid_time() != mid {
        return Err(ModelError::Config(format!(
            "the adaptor was fitted at two-step mid time {}, the sampler runs at {}",
            a.mid_time().time(),
            mid.time()
        )));
    }
    let adapted = a.coefficients(v0)?.combine(x_start, v0, v_mid)?;
    let Some(w) = prefix else {
        return Ok(adapted);
    };
    if w.dims() != [h, 1] {
        return Err(ModelError::Config(format!(
            "two-step prefix weights have shape {:?}, expected [{h}, 1]",
            w.dims()
        )));
    }
    let w = w.to_dtype(adapted.dtype())?;
    let keep = w.affine(-1.0, 1.0)?;
    Ok((plain()?.broadcast_mul(&w)? + adapted.broadcast_mul(&keep)?)?)
}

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
            return Err(ModelError::Config(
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
