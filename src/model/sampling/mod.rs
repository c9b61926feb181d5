//! Turning the action expert's velocity field into an action chunk: the Euler and
//! two-step samplers, the fitted two-step adaptor, warm starts from the session's last
//! chunk, and real-time chunking's guidance.

pub mod adaptor;
pub mod rtc;
pub mod sampler;
pub mod schedule;
pub mod steps;
pub mod warm;
