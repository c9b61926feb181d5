//! Real-time chunking (RTC; Black, Galliker, Levine 2025, arXiv 2506.07339) on the
//! server side: a session keeps the chunk it last returned (the *committed* chunk) and
//! the next chunk's flow sampling is pulled toward the part of it the robot has not
//! executed yet, so the arm does not jump where it switches chunks.
//!
//! Alignment. A request's observation is taken when the robot has executed `e` actions
//! of the committed chunk C, so the new chunk's action i happens at the time of C[e + i]
//! and the guidance target is Y_i = C[e + i] (model units) while C lasts. During the call
//! the robot executes `d` more of C (the inference delay): it switches to the new chunk
//! at its action d, and the *boundary jump* is |N[d - 1] - C[e + d - 1]| in robot units
//! (see [`boundary_jump`]).
//!
//! Guidance (the paper's soft-masked prefix, in its constant-velocity form, as LeRobot
//! runs it, with no backward pass): in pi0's time (x at t = 1 is noise, t = 0 actions, a
//! step is x + dt * v with dt < 0) the clean estimate is x̂ = x - t v, and
//!
//!   v' = v - w(t) · W ⊙ (Y - x̂)
//!
//! The minus sign is the paper's `v + w W (Y - x̂)` under t = 1 - τ, whose velocity
//! points the other way: a step then moves x̂ a fraction |dt| w of the way toward Y.
//! w(t) = min(β, (t² + (1-t)²) / (t (1-t)), 1/|dt|): the paper's ΠGDM weight
//! (1-τ)/(τ r²_τ) with r²_τ = (1-τ)²/((1-τ)² + τ²) rewritten in t, capped by the
//! guidance cap β, and by 1/|dt| so no step moves x̂ past the target (two-step's first
//! step spans 0.7 of the time; the paper's β = 5 with 5 steps is exactly this bound).
//!
//! The paper's own guidance ([`GuidanceMode::Vjp`]) carries the error back through the
//! model: g = (Y - x̂)ᵀ diag(W) ∂x̂/∂x, a vector-Jacobian product of the action expert's
//! velocity with respect to its input x (the prefix K/V held constant), and
//!
//!   v' = v - w(t) · g,   g = e - t · (∂v/∂x)ᵀ e,   e = W ⊙ (Y - x̂)
//!
//! since ∂x̂/∂x = I - t ∂v/∂x; taking ∂v/∂x = 0 gives the constant form. The same signs
//! and weight w(t) apply: the paper's v + w g in its time τ = 1 - t, where v points the
//! other way. One extra backward pass per evaluation, through the differentiable route
//! of `cpu::autodiff`.

mod guide;
mod options;
mod plan;

pub use guide::{guidance_weight, prefix_weights, Guide};
pub use options::{
    boundary_jump, ColdReason, Committed, GuidanceMode, Plan, Resolution, RtcFacts, RtcOptions,
    RtcStatus, Source, DEFAULT_MAX_GUIDANCE,
};
pub use plan::resolve;

#[cfg(test)]
mod tests;
