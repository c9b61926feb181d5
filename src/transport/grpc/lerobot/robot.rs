//! One connected LeRobot robot: its vla-serve session, its setup, and the observation
//! waiting to be served, with LeRobot's policy server's rules for which observations wait
//! (the newest wins; one whose timestep was already served, or whose joint state barely
//! moved since the last one served, is skipped unless `must_go`).

use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::Notify;

use super::mapping::Setup;
use crate::engine::{ActRequest, Engine, EngineError, ImageHold, SessionHold};

/// Timesteps remembered as served, at most (the oldest forgotten first): a robot's
/// timesteps only grow, so only recent ones can come again.
const SERVED_TIMESTEPS: usize = 4096;

/// An observation read and mapped, waiting for `GetActions`.
pub struct Pending {
    pub timestamp: f64,
    pub timestep: i64,
    pub state: Vec<f32>,
    pub request: ActRequest,
    /// How long reading and mapping it took.
    pub decode: Duration,
    /// The setup it was mapped with.
    pub setup: Arc<Setup>,
    /// Its images' bytes, held from the engine's image budget while it waits.
    pub images: ImageHold,
}

/// What [`Robot::offer`] did with an observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, strum::IntoStaticStr)]
#[strum(serialize_all = "lowercase")]
pub enum Offered {
    Queued,
    /// Queued in place of an older observation not served yet.
    Replaced,
    /// Already served at this timestep, or too close to the last one served.
    Skipped,
}

impl Offered {
    pub fn as_str(self) -> &'static str {
        self.into()
    }
}

#[derive(Default)]
struct Inbox {
    pending: Option<Pending>,
    /// The joint state of the last observation served.
    last_state: Option<Vec<f32>>,
    served: BTreeSet<i64>,
    /// The timestep of the observation the last chunk answered: that chunk's first
    /// action's, so a later observation's timestep tells how much of it was executed.
    last_chunk: Option<i64>,
}

pub struct Robot {
    pub session: String,
    engine: Arc<Engine>,
    _hold: Option<SessionHold>,
    setup: Mutex<Option<Arc<Setup>>>,
    inbox: Mutex<Inbox>,
    arrived: Notify,
}

impl Robot {
    /// A robot on a new session of `engine`, kept from the idle TTL while it is connected.
    pub fn open(engine: Arc<Engine>) -> Result<Robot, crate::engine::EngineError> {
        let sessions = engine.sessions();
        let entry = sessions.open()?;
        let hold = sessions.hold(&entry.id);
        Ok(Robot {
            session: entry.id.clone(),
            engine,
            _hold: hold,
            setup: Mutex::new(None),
            inbox: Mutex::new(Inbox::default()),
            arrived: Notify::new(),
        })
    }

    pub fn setup(&self) -> Option<Arc<Setup>> {
        self.setup.lock().unwrap().clone()
    }

    /// A new setup starts over: nothing waiting, nothing served.
    pub fn set_setup(&self, setup: Setup) {
        *self.setup.lock().unwrap() = Some(Arc::new(setup));
        *self.inbox.lock().unwrap() = Inbox::default();
    }

    /// Offers an observation; `similar` is the joint-state distance under which one is
    /// skipped (LeRobot's 1.0). One that is taken has its images held by `hold` first,
    /// once the observation it replaces has let go of its own: when the budget has no
    /// room it is refused, and the robot has none waiting.
    pub fn offer(
        &self,
        mut p: Pending,
        must_go: bool,
        similar: f32,
        hold: impl FnOnce(&mut ImageHold) -> Result<(), EngineError>,
    ) -> Result<Offered, EngineError> {
        let mut inbox = self.inbox.lock().unwrap();
        let take = must_go
            || match &inbox.last_state {
                None => true,
                Some(last) => {
                    !inbox.served.contains(&p.timestep) && distance(last, &p.state) >= similar
                }
            };
        if !take {
            return Ok(Offered::Skipped);
        }
        let replaced = inbox.pending.take().is_some();
        hold(&mut p.images)?;
        inbox.pending = Some(p);
        drop(inbox);
        self.arrived.notify_one();
        Ok(if replaced {
            Offered::Replaced
        } else {
            Offered::Queued
        })
    }

    /// The waiting observation, once one is there, marked as served.
    pub async fn next(&self) -> Pending {
        loop {
            let arrived = self.arrived.notified();
            tokio::pin!(arrived);
            arrived.as_mut().enable();
            if let Some(p) = self.take() {
                return p;
            }
            arrived.await;
        }
    }

    /// The observation served at `timestep` got no chunk (the queue was full, the model
    /// failed): the robot's next observation is taken whatever its state, so a robot
    /// waiting for actions is not left with every observation skipped as unchanged.
    pub fn not_served(&self, timestep: i64) {
        let mut inbox = self.inbox.lock().unwrap();
        inbox.served.remove(&timestep);
        inbox.last_state = None;
    }

    /// A chunk answered the observation at `timestep`.
    pub fn chunk_served(&self, timestep: i64) {
        self.inbox.lock().unwrap().last_chunk = Some(timestep);
    }

    /// Actions of the last chunk the robot had executed when it took the observation at
    /// `timestep` (what the warm-start sampler shifts it by), from LeRobot's timesteps:
    /// that chunk's action i is for timestep `last + i`. 0 before the first chunk (there
    /// is nothing to shift), and for a timestep before it (a robot that started over).
    pub fn executed_at(&self, timestep: i64) -> usize {
        match self.inbox.lock().unwrap().last_chunk {
            Some(last) => usize::try_from(timestep.saturating_sub(last)).unwrap_or(0),
            None => 0,
        }
    }

    fn take(&self) -> Option<Pending> {
        let mut inbox = self.inbox.lock().unwrap();
        let p = inbox.pending.take()?;
        inbox.served.insert(p.timestep);
        while inbox.served.len() > SERVED_TIMESTEPS {
            inbox.served.pop_first();
        }
        inbox.last_state = Some(p.state.clone());
        Some(p)
    }
}

impl Drop for Robot {
    /// A robot that is gone (its connection closed, or it called `Ready` again) frees its
    /// session's caches at once.
    fn drop(&mut self) {
        let _ = self.engine.close_session(&self.session);
    }
}

fn distance(a: &[f32], b: &[f32]) -> f32 {
    if a.len() != b.len() {
        return f32::INFINITY;
    }
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}
