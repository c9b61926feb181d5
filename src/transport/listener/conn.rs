//! One connection as its socket and its service both see it: its state bits (requests in
//! flight, waiting on the client, evicted, upgraded), its clocks, and what a service may
//! hold of it ([`ConnActivity`]).

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use hyper::Version;
use tokio::sync::Notify;
use tokio::time::Instant;

/// The knobs of one listener.
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    pub header_read_timeout: Duration,
    pub idle_timeout: Duration,
    /// A request body (a gRPC message) must be received whole within this.
    pub body_read_timeout: Duration,
    /// Bytes of the request bodies being received on one connection, together, at most.
    pub max_body_bytes: usize,
    pub max_connections: usize,
}

/// `Conn::state`: the requests in flight (low bits), how many of them wait on the client
/// (a body or a gRPC message still to come), and the EVICTED and UPGRADED bits.
const COUNT_MASK: u64 = (1 << 24) - 1;
const WAITING_SHIFT: u32 = 24;
const WAITING_ONE: u64 = 1 << WAITING_SHIFT;
const EVICTED: u64 = 1 << 63;
pub(super) const UPGRADED: u64 = 1 << 62;

/// A connection in state `s` may be closed to make room: not upgraded, and every
/// request in flight waits on the client.
pub(super) fn evictable(s: u64) -> bool {
    s & (EVICTED | UPGRADED) == 0 && (s >> WAITING_SHIFT) & COUNT_MASK >= s & COUNT_MASK
}

/// An upgraded websocket in state `s` may be closed to make room once it has gone a
/// while without an observation (see [`super::registry::Registry::evict_one`]): not
/// evicted already, and no observation being served.
pub(super) fn websocket_evictable(s: u64) -> bool {
    s & (EVICTED | UPGRADED) == UPGRADED && s & COUNT_MASK == 0
}

/// What a connection's socket and its service share.
pub(super) struct Conn {
    pub(super) id: u64,
    pub(super) epoch: Instant,
    /// See [`COUNT_MASK`].
    pub(super) state: AtomicU64,
    /// Bytes buffered by the request bodies being received (see [`ReceivedBody`]).
    pub(super) body_bytes: AtomicUsize,
    /// Requests begun on this connection.
    pub(super) requests: AtomicU64,
    /// Set by the first request: an HTTP/2 connection.
    pub(super) http2: AtomicBool,
    /// Milliseconds since `epoch` of the last byte either way or the end of a request.
    pub(super) last_activity: AtomicU64,
    /// Milliseconds since `epoch` since when the server works on no request (eviction
    /// order): no request in flight, or all of them waiting on the client.
    pub(super) idle_since: AtomicU64,
    /// Notified once, when the registry closes this connection to make room.
    pub(super) evicted: Arc<Notify>,
    /// Run when the connection is gone (its socket closed and its last request done).
    pub(super) on_close: Mutex<Vec<Box<dyn FnOnce() + Send>>>,
}

impl Drop for Conn {
    fn drop(&mut self) {
        let hooks = std::mem::take(self.on_close.get_mut().unwrap_or_else(|e| e.into_inner()));
        for hook in hooks {
            hook();
        }
    }
}

impl Conn {
    pub(super) fn now_ms(&self) -> u64 {
        Instant::now().duration_since(self.epoch).as_millis() as u64
    }

    pub(super) fn at(&self, ms: u64) -> Instant {
        self.epoch + Duration::from_millis(ms)
    }

    pub(super) fn touch(&self) {
        self.last_activity.store(self.now_ms(), Ordering::Relaxed);
    }

    pub(super) fn in_flight(&self) -> u64 {
        self.state.load(Ordering::Acquire) & COUNT_MASK
    }

    pub(super) fn upgraded(&self) -> bool {
        self.state.load(Ordering::Acquire) & UPGRADED != 0
    }

    pub(super) fn evictable(&self) -> bool {
        evictable(self.state.load(Ordering::Acquire))
    }

    /// Claims the connection for eviction if it is still evictable; its socket then fails.
    pub(super) fn evict(&self) -> bool {
        self.claim(evictable)
    }

    /// Claims an upgraded websocket serving nothing for eviction (its pings are no
    /// observations); its socket then fails.
    pub(super) fn evict_websocket(&self) -> bool {
        self.claim(websocket_evictable)
    }

    fn claim(&self, may: fn(u64) -> bool) -> bool {
        let claimed = self
            .state
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |s| {
                may(s).then_some(s | EVICTED)
            })
            .is_ok();
        if claimed {
            self.evicted.notify_one();
        }
        claimed
    }

    /// One request in flight starts (`true`) or stops waiting on the client.
    pub(super) fn waiting(&self, waiting: bool) {
        if waiting {
            let before = self.state.fetch_add(WAITING_ONE, Ordering::AcqRel);
            if evictable(before + WAITING_ONE) {
                self.idle_since.store(self.now_ms(), Ordering::Relaxed);
            }
        } else {
            self.state.fetch_sub(WAITING_ONE, Ordering::AcqRel);
        }
    }

    pub(super) fn begin(self: &Arc<Self>, version: Version) -> InFlight {
        self.state.fetch_add(1, Ordering::AcqRel);
        self.requests.fetch_add(1, Ordering::AcqRel);
        if version == Version::HTTP_2 {
            self.http2.store(true, Ordering::Relaxed);
        }
        InFlight(self.clone())
    }
}

/// The connection a request came in on (a request extension), so that an upgraded
/// websocket can count the time it serves an observation as a request in flight: the
/// idle timeout never cuts it while the model works, though the socket is quiet.
#[derive(Clone)]
pub struct ConnActivity(pub(super) Arc<Conn>);

impl ConnActivity {
    /// The connection's number, unique among the listener's connections.
    pub fn id(&self) -> u64 {
        self.0.id
    }

    /// Runs `hook` once the connection is gone: what a service keeps per connection (the
    /// LeRobot robot's session) lives exactly as long as the connection.
    pub fn on_close(&self, hook: impl FnOnce() + Send + 'static) {
        let mut hooks = self.0.on_close.lock().unwrap_or_else(|e| e.into_inner());
        hooks.push(Box::new(hook));
    }

    /// In flight until the returned guard is dropped.
    pub fn busy(&self) -> Busy {
        Busy {
            _in_flight: self.0.begin(Version::HTTP_11),
        }
    }
}

impl ConnActivity {
    /// Bytes a service buffers for a request beyond one message (LeRobot's observations,
    /// reassembled from several), counted in the connection's body budget with the
    /// bodies being received, until the returned guard is dropped.
    pub fn body_bytes(&self) -> BodyBytes {
        BodyBytes {
            conn: self.0.clone(),
            held: 0,
        }
    }
}

/// See [`ConnActivity::body_bytes`].
pub struct BodyBytes {
    conn: Arc<Conn>,
    held: usize,
}

impl BodyBytes {
    /// Counts `held` bytes instead of the last count; false if the connection's bodies
    /// then take more than `limit` together (the count stays, for the caller to drop).
    pub fn hold(&mut self, held: usize, limit: usize) -> bool {
        let total = &self.conn.body_bytes;
        if held >= self.held {
            let now = total.fetch_add(held - self.held, Ordering::AcqRel) + held - self.held;
            self.held = held;
            now <= limit
        } else {
            total.fetch_sub(self.held - held, Ordering::AcqRel);
            self.held = held;
            true
        }
    }
}

impl Drop for BodyBytes {
    fn drop(&mut self) {
        self.hold(0, usize::MAX);
    }
}

/// See [`ConnActivity::busy`].
pub struct Busy {
    pub(super) _in_flight: InFlight,
}

/// One request in flight, until its response body is done or dropped.
pub(super) struct InFlight(pub(super) Arc<Conn>);

impl Drop for InFlight {
    fn drop(&mut self) {
        let conn = &self.0;
        let now = conn.now_ms();
        conn.last_activity.store(now, Ordering::Relaxed);
        conn.idle_since.store(now, Ordering::Relaxed);
        conn.state.fetch_sub(1, Ordering::AcqRel);
    }
}
