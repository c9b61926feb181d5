//! The open connections of one listener: slots under the cap, and the choice of which
//! connection to close to make room.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore};
use tokio::time::Instant;

use crate::transport::listener::conn::{websocket_evictable, Conn};

/// How long the accept loop waits for a connection it closed to make room to let go.
/// Normally well under a millisecond (the victim's next poll fails); the bound keeps a
/// stuck victim from stalling the accept loop.
const EVICTION_WAIT: Duration = Duration::from_secs(1);

/// The open connections of one listener.
pub(super) struct Registry {
    pub(super) slots: Arc<Semaphore>,
    pub(super) conns: Mutex<HashMap<u64, Arc<Conn>>>,
    pub(super) next_id: AtomicU64,
    pub(super) epoch: Instant,
    /// An upgraded websocket without an observation for this long may be closed to make
    /// room (the listener's idle timeout).
    websocket_idle: Duration,
}

impl Registry {
    pub(super) fn new(max_connections: usize, websocket_idle: Duration) -> Registry {
        Registry {
            slots: Arc::new(Semaphore::new(max_connections.max(1))),
            conns: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(0),
            epoch: Instant::now(),
            websocket_idle,
        }
    }

    /// A slot for a new connection: a free one, else the one of the connection closed to
    /// make room; `None` when every open connection is busy.
    pub(super) async fn admit(&self) -> Option<OwnedSemaphorePermit> {
        if let Ok(slot) = self.slots.clone().try_acquire_owned() {
            return Some(slot);
        }
        if !self.evict_one() {
            return None;
        }
        let slot = tokio::time::timeout(EVICTION_WAIT, self.slots.clone().acquire_owned());
        slot.await.ok()?.ok()
    }

    /// Closes the connection that has gone longest without the server working on a
    /// request: one with no request in flight first, then one whose requests all wait on
    /// the client (ties: the earliest accepted); failing those, the upgraded websocket
    /// that has gone longest, and at least the idle timeout, without an observation: a
    /// client that only pings holds its socket while the server has room, not against
    /// new clients. Busy connections are never chosen.
    pub(super) fn evict_one(&self) -> bool {
        let (mut idle, mut sockets): (Vec<Arc<Conn>>, Vec<Arc<Conn>>) = {
            let conns = self.conns.lock().unwrap();
            let now = Instant::now().duration_since(self.epoch).as_millis() as u64;
            let quiet = |c: &Conn| {
                let since = c.idle_since.load(Ordering::Relaxed);
                now.saturating_sub(since) >= self.websocket_idle.as_millis() as u64
            };
            let idle = conns.values().filter(|c| c.evictable()).cloned().collect();
            let sockets = conns
                .values()
                .filter(|c| websocket_evictable(c.state.load(Ordering::Acquire)) && quiet(c))
                .cloned()
                .collect();
            (idle, sockets)
        };
        idle.sort_by_key(|c| {
            let since = c.idle_since.load(Ordering::Relaxed);
            (c.in_flight() > 0, since, c.id)
        });
        sockets.sort_by_key(|c| (c.idle_since.load(Ordering::Relaxed), c.id));
        // A request may begin between the scan and the claim: `evict` then fails and the
        // next candidate is tried.
        idle.iter().any(|c| c.evict()) || sockets.iter().any(|c| c.evict_websocket())
    }

    pub(super) fn register(&self) -> Arc<Conn> {
        let now = Instant::now().duration_since(self.epoch).as_millis() as u64;
        let conn = Arc::new(Conn {
            id: self.next_id.fetch_add(1, Ordering::Relaxed),
            epoch: self.epoch,
            state: AtomicU64::new(0),
            body_bytes: AtomicUsize::new(0),
            requests: AtomicU64::new(0),
            http2: AtomicBool::new(false),
            last_activity: AtomicU64::new(now),
            idle_since: AtomicU64::new(now),
            evicted: Arc::new(Notify::new()),
            on_close: Mutex::new(Vec::new()),
        });
        self.conns.lock().unwrap().insert(conn.id, conn.clone());
        conn
    }
}
