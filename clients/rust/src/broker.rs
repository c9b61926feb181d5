//! An action broker for a robot served over a network: it hands out one action per
//! control tick from the current chunk while the next one is computed, tells the server
//! how many actions of the current chunk were executed (real-time chunking), and takes
//! the new chunk up at the action the robot has reached when it arrives.

use std::time::Duration;
use tokio::task::JoinHandle;
use tokio::time::Instant;

use crate::{pb, ActResult, Client, ClientError, Observation};

/// One chunk taken over from the previous one.
#[derive(Debug, Clone)]
pub struct Switch {
    /// Actions of the previous chunk executed when the observation was taken.
    pub executed: usize,
    /// Actions executed from the previous chunk while the call ran.
    pub meanwhile: usize,
    /// What the server reported (status, boundary jump, …).
    pub rtc: Option<pb::RtcFacts>,
}

/// The request in flight: its task, and the chunk index the robot was on when it left.
struct Pending {
    call: JoinHandle<Result<ActResult, ClientError>>,
    sent_at: usize,
}

/// Hands out one action per control tick, paced at `hz`.
///
/// ```no_run
/// # async fn demo(client: vla_client::Client, observe: impl Fn() -> vla_client::Observation) -> Result<(), vla_client::ClientError> {
/// let mut broker = vla_client::ActionBroker::new(client, "robot-1", 50.0)?;
/// loop {
///     let action = broker.action(&observe).await?;
///     // apply `action` on the robot
/// #   let _ = action; break;
/// }
/// # Ok(()) }
/// ```
///
/// The first call waits for a cold chunk. After that, once `replan_every` actions of
/// the current chunk are done (default half the horizon), the next observation is
/// taken and sent in the background with `rtc {executed, hz}`; the robot keeps executing
/// the current chunk meanwhile, and when the answer comes it continues with the new one
/// at the index it reached (the new chunk's action i stands for the old one's
/// executed + i). A chunk that runs out before the next arrives makes `action` wait for
/// it (`starved` counts those).
pub struct ActionBroker {
    client: Client,
    session: String,
    hz: f64,
    replan_every: Option<usize>,
    guidance: bool,
    chunk: Option<ActResult>,
    index: usize,
    pending: Option<Pending>,
    next_tick: Option<Instant>,
    /// Every chunk taken over, oldest first.
    pub switches: Vec<Switch>,
    /// Times the robot ran out of actions before the next chunk arrived.
    pub starved: u64,
}

impl ActionBroker {
    pub fn new(
        client: Client,
        session: impl Into<String>,
        hz: f64,
    ) -> Result<ActionBroker, ClientError> {
        if !(hz > 0.0 && hz.is_finite()) {
            return Err(ClientError::Protocol(format!(
                "the control rate must be positive, got {hz}"
            )));
        }
        Ok(ActionBroker {
            client,
            session: session.into(),
            hz,
            replan_every: None,
            guidance: true,
            chunk: None,
            index: 0,
            pending: None,
            next_tick: None,
            switches: Vec::new(),
            starved: 0,
        })
    }

    /// Asks for the next chunk after this many actions of the current one.
    pub fn replan_every(mut self, actions: usize) -> ActionBroker {
        self.replan_every = Some(actions.max(1));
        self
    }

    /// `false`: the server only measures the jump at each switch, without pulling the new
    /// chunk toward the executing one.
    pub fn guidance(mut self, on: bool) -> ActionBroker {
        self.guidance = on;
        self
    }

    pub fn session(&self) -> &str {
        &self.session
    }

    fn rtc(&self, executed: Option<usize>) -> pb::RtcRequest {
        pb::RtcRequest {
            executed: executed.map(|e| e as u32),
            delay: None,
            horizon: None,
            hz: Some(self.hz as f32),
            guidance: Some(self.guidance),
        }
    }

    /// The action for this control tick (it waits for the tick). `observe` gives the
    /// robot's observation when a new chunk is asked for.
    pub async fn action(
        &mut self,
        observe: impl Fn() -> Observation,
    ) -> Result<Vec<f32>, ClientError> {
        if let Some(t) = self.next_tick {
            tokio::time::sleep_until(t).await;
        }
        if self.chunk.is_none() {
            let obs = observe().rtc(self.rtc(None));
            let r = self.client.act(&self.session, &obs).await?;
            self.session.clone_from(&r.session_id);
            self.chunk = Some(r);
            self.index = 0;
        }
        let horizon = self.chunk.as_ref().map_or(0, |c| c.horizon);
        if let Some(p) = &self.pending {
            let ran_out = self.index >= horizon;
            if ran_out && !p.call.is_finished() {
                self.starved += 1;
            }
            if p.call.is_finished() || ran_out {
                let p = self.pending.take().expect("checked above");
                let r = p
                    .call
                    .await
                    .map_err(|e| ClientError::Unavailable(format!("the request task: {e}")))??;
                let meanwhile = self.index - p.sent_at;
                self.switches.push(Switch {
                    executed: p.sent_at,
                    meanwhile,
                    rtc: r.rtc.clone(),
                });
                self.index = meanwhile.min(r.horizon.saturating_sub(1));
                self.chunk = Some(r);
            }
        }
        let chunk = self.chunk.as_ref().expect("a chunk is in hand");
        let every = self.replan_every.unwrap_or(chunk.horizon / 2).max(1);
        if self.pending.is_none() && self.index >= every {
            let obs = observe().rtc(self.rtc(Some(self.index)));
            let (client, session) = (self.client.clone(), self.session.clone());
            self.pending = Some(Pending {
                call: tokio::spawn(async move { client.act(&session, &obs).await }),
                sent_at: self.index,
            });
        }
        let action = chunk.action(self.index.min(chunk.horizon - 1)).to_vec();
        self.index += 1;
        // The next tick is one period on, or now when the robot fell behind.
        let period = Duration::from_secs_f64(1.0 / self.hz);
        let now = Instant::now();
        let behind = now.checked_sub(period).unwrap_or(now);
        self.next_tick = Some(self.next_tick.map_or(now, |t| t.max(behind)) + period);
        Ok(action)
    }
}
