//! Sessions and their reuse caches, with bounded memory: an idle TTL, a cap on the total
//! bytes of all caches (least recently used evicted first) and a cap on the number of
//! sessions. A session's `tokio::sync::Mutex` is fair, so its requests run in arrival
//! order, one at a time; a locked session is in use and never evicted.

use dashmap::DashMap;
use rand::Rng;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::backend::SessionState;
use super::error::EngineError;
use super::session_latency::SessionLatency;

/// Longest session id a client may choose.
pub const MAX_SESSION_ID_BYTES: usize = 128;

#[derive(Debug, Clone, Copy)]
pub struct SessionLimits {
    pub ttl: Duration,
    pub max_cache_bytes: usize,
    pub max_sessions: usize,
}

impl Default for SessionLimits {
    fn default() -> Self {
        SessionLimits {
            ttl: Duration::from_secs(300),
            max_cache_bytes: 2 << 30,
            max_sessions: 1024,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EvictionReason {
    Ttl,
    Capacity,
    Closed,
}

impl EvictionReason {
    pub const ALL: [EvictionReason; 3] = [
        EvictionReason::Ttl,
        EvictionReason::Capacity,
        EvictionReason::Closed,
    ];
}

/// What a request holds while it runs: the backend's state for the session (made on its
/// first Act), and its recent Act latencies for real-time chunking's delay estimate.
#[derive(Default)]
pub struct Session {
    pub state: Option<Box<dyn SessionState>>,
    pub latency: SessionLatency,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("state_bytes", &self.state.as_ref().map(|s| s.size_bytes()))
            .field("latency", &self.latency)
            .finish()
    }
}

#[derive(Debug)]
struct Meta {
    bytes: usize,
    last_used: Instant,
    removed: bool,
    /// The transport of its last request (`grpc`, `http`, `ws`), for the status page.
    transport: Option<&'static str>,
}

#[derive(Debug)]
pub struct Entry {
    pub id: String,
    pub session: Arc<tokio::sync::Mutex<Session>>,
    meta: Mutex<Meta>,
    opened: Instant,
    /// Its place in opening order: names a session on the status page without its id,
    /// which may be private.
    serial: u64,
    /// Action chunks the model produced for it.
    chunks: AtomicU64,
}

impl Entry {
    /// Counts a chunk the model produced for this session.
    pub(crate) fn count_chunk(&self) {
        self.chunks.fetch_add(1, Ordering::Relaxed);
    }
}

/// One session as the status page lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SessionInfo {
    pub id: String,
    pub serial: u64,
    /// Since it was opened.
    pub age: Duration,
    /// Since its last request (or its last connection closed).
    pub idle: Duration,
    pub chunks: u64,
    pub cache_bytes: usize,
    pub transport: Option<&'static str>,
    /// A websocket or gRPC stream serves it now.
    pub connected: bool,
}

/// A connection's hold on its session (see [`SessionStore::hold`]); released on drop.
///
/// It holds the session's id, not one entry of it: a session closed or evicted for
/// capacity under an open connection is opened again by the connection's next request,
/// and that new entry is held too.
#[derive(Debug)]
pub struct SessionHold {
    id: String,
    map: Arc<DashMap<String, Arc<Entry>>>,
    held: Arc<DashMap<String, usize>>,
}

impl Drop for SessionHold {
    fn drop(&mut self) {
        if let dashmap::mapref::entry::Entry::Occupied(mut count) = self.held.entry(self.id.clone())
        {
            *count.get_mut() -= 1;
            if *count.get() == 0 {
                count.remove();
            }
        }
        // The idle clock starts when the last connection goes, not at its last request.
        if let Some(e) = self.map.get(&self.id) {
            e.meta.lock().unwrap().last_used = Instant::now();
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StoreStats {
    pub sessions: usize,
    pub cache_bytes: usize,
    pub evicted: [u64; 3],
}

pub struct SessionStore {
    map: Arc<DashMap<String, Arc<Entry>>>,
    /// Open connections (websockets, gRPC streams) by the session id they serve: the TTL
    /// never evicts a held session, however long the robot pauses. At most one key per
    /// open connection.
    held: Arc<DashMap<String, usize>>,
    total_bytes: AtomicUsize,
    evicted: [AtomicU64; 3],
    limits: SessionLimits,
    opened: AtomicU64,
}

fn new_session_id() -> String {
    let v: u128 = rand::rng().random();
    format!("{v:032x}")
}

impl SessionStore {
    pub fn new(limits: SessionLimits) -> Self {
        SessionStore {
            map: Arc::new(DashMap::new()),
            held: Arc::new(DashMap::new()),
            total_bytes: AtomicUsize::new(0),
            evicted: Default::default(),
            limits,
            opened: AtomicU64::new(0),
        }
    }

    pub fn limits(&self) -> SessionLimits {
        self.limits
    }

    /// A new session with a server-chosen id.
    pub fn open(&self) -> Result<Arc<Entry>, EngineError> {
        self.get_or_open(&new_session_id())
    }

    /// The session `id`, opened cold if unknown. Opening beyond the session cap evicts
    /// the least recently used idle session, or fails when every session is busy.
    pub fn get_or_open(&self, id: &str) -> Result<Arc<Entry>, EngineError> {
        if id.is_empty() || id.len() > MAX_SESSION_ID_BYTES {
            return Err(EngineError::InvalidInput {
                field: "session_id".into(),
                message: format!(
                    "must be 1 to {MAX_SESSION_ID_BYTES} bytes, got {}",
                    id.len()
                ),
            });
        }
        if let Some(e) = self.map.get(id) {
            e.meta.lock().unwrap().last_used = Instant::now();
            return Ok(e.clone());
        }
        while self.map.len() >= self.limits.max_sessions {
            if !self.evict_lru(None, EvictionReason::Capacity) {
                return Err(EngineError::Overloaded(format!(
                    "all {} sessions are busy",
                    self.limits.max_sessions
                )));
            }
        }
        let entry = self.map.entry(id.to_string()).or_insert_with(|| {
            let now = Instant::now();
            Arc::new(Entry {
                id: id.to_string(),
                session: Arc::new(tokio::sync::Mutex::new(Session::default())),
                meta: Mutex::new(Meta {
                    bytes: 0,
                    last_used: now,
                    removed: false,
                    transport: None,
                }),
                opened: now,
                serial: self.opened.fetch_add(1, Ordering::Relaxed) + 1,
                chunks: AtomicU64::new(0),
            })
        });
        Ok(entry.clone())
    }

    pub fn contains(&self, id: &str) -> bool {
        self.map.contains_key(id)
    }

    /// Frees the session now; false if it was unknown.
    pub fn close(&self, id: &str) -> bool {
        match self.map.remove(id) {
            Some((_, e)) => {
                self.forget(&e, EvictionReason::Closed);
                true
            }
            None => false,
        }
    }

    fn forget(&self, entry: &Entry, reason: EvictionReason) {
        let mut m = entry.meta.lock().unwrap();
        if !m.removed {
            m.removed = true;
            self.total_bytes.fetch_sub(m.bytes, Ordering::SeqCst);
            m.bytes = 0;
            self.evicted[reason as usize].fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Removes the least recently used idle session other than `keep`; false if none.
    fn evict_lru(&self, keep: Option<&str>, reason: EvictionReason) -> bool {
        let mut candidates: Vec<(Instant, Arc<Entry>)> = self
            .map
            .iter()
            .filter(|e| Some(e.key().as_str()) != keep)
            .map(|e| (e.meta.lock().unwrap().last_used, e.value().clone()))
            .collect();
        candidates.sort_by_key(|(t, _)| *t);
        candidates
            .into_iter()
            .any(|(_, e)| self.remove_idle(&e, reason))
    }

    /// Removes `e` if no request holds it (a taken lock means running or queued).
    fn remove_idle(&self, e: &Arc<Entry>, reason: EvictionReason) -> bool {
        let Ok(_guard) = e.session.try_lock() else {
            return false;
        };
        let removed = self
            .map
            .remove_if(&e.id, |_, v| Arc::ptr_eq(v, e))
            .is_some();
        if removed {
            self.forget(e, reason);
        }
        removed
    }

    /// Records a finished request's cache size (the caller still holds the session), then
    /// evicts least recently used sessions while the caches exceed the byte cap. If this
    /// session alone exceeds it, its cache is dropped (returned true: the caller clears it).
    pub fn record(&self, entry: &Entry, bytes: usize) -> bool {
        {
            let mut m = entry.meta.lock().unwrap();
            m.last_used = Instant::now();
            if m.removed {
                return true;
            }
            if bytes >= m.bytes {
                self.total_bytes
                    .fetch_add(bytes - m.bytes, Ordering::SeqCst);
            } else {
                self.total_bytes
                    .fetch_sub(m.bytes - bytes, Ordering::SeqCst);
            }
            m.bytes = bytes;
        }
        while self.total_bytes.load(Ordering::SeqCst) > self.limits.max_cache_bytes {
            if !self.evict_lru(Some(&entry.id), EvictionReason::Capacity) {
                let mut m = entry.meta.lock().unwrap();
                self.total_bytes.fetch_sub(m.bytes, Ordering::SeqCst);
                m.bytes = 0;
                self.evicted[EvictionReason::Capacity as usize].fetch_add(1, Ordering::Relaxed);
                return true;
            }
        }
        false
    }

    /// Keeps session `id` from the TTL while the returned hold lives (a websocket or a
    /// gRPC stream holds its session for as long as it is open). None if unknown.
    pub fn hold(&self, id: &str) -> Option<SessionHold> {
        if !self.map.contains_key(id) {
            return None;
        }
        *self.held.entry(id.to_string()).or_insert(0) += 1;
        Some(SessionHold {
            id: id.to_string(),
            map: self.map.clone(),
            held: self.held.clone(),
        })
    }

    /// Removes sessions idle for longer than the TTL that no connection holds; returns
    /// how many.
    pub fn sweep_expired(&self) -> usize {
        let now = Instant::now();
        let expired: Vec<Arc<Entry>> = self
            .map
            .iter()
            .filter(|e| !self.held.contains_key(e.key()))
            .filter(|e| now.duration_since(e.meta.lock().unwrap().last_used) >= self.limits.ttl)
            .map(|e| e.value().clone())
            .collect();
        expired
            .iter()
            .filter(|e| self.remove_idle(e, EvictionReason::Ttl))
            .count()
    }

    /// Notes the transport session `id` was last used through (nothing if unknown).
    pub fn note_transport(&self, id: &str, transport: &'static str) {
        if let Some(e) = self.map.get(id) {
            e.meta.lock().unwrap().transport = Some(transport);
        }
    }

    /// The `limit` most recently used sessions, most recent first.
    pub fn list(&self, limit: usize) -> Vec<SessionInfo> {
        let now = Instant::now();
        let mut all: Vec<SessionInfo> = self
            .map
            .iter()
            .map(|e| {
                let m = e.meta.lock().unwrap();
                SessionInfo {
                    id: e.id.clone(),
                    serial: e.serial,
                    age: now.saturating_duration_since(e.opened),
                    idle: now.saturating_duration_since(m.last_used),
                    chunks: e.chunks.load(Ordering::Relaxed),
                    cache_bytes: m.bytes,
                    transport: m.transport,
                    connected: self.held.contains_key(e.key()),
                }
            })
            .collect();
        // Most recently used first; on a tie (one clock reading) the later opened.
        all.sort_by_key(|s| (s.idle, std::cmp::Reverse(s.serial)));
        all.truncate(limit);
        all
    }

    pub fn stats(&self) -> StoreStats {
        StoreStats {
            sessions: self.map.len(),
            cache_bytes: self.total_bytes.load(Ordering::SeqCst),
            evicted: [0, 1, 2].map(|i| self.evicted[i].load(Ordering::Relaxed)),
        }
    }
}

#[cfg(test)]
#[path = "sessions_tests.rs"]
mod tests;
