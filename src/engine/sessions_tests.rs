//! Unit tests of the session store: opening, caps, eviction, the TTL and connection holds.

use super::*;

fn store(max_cache_bytes: usize, max_sessions: usize) -> SessionStore {
    SessionStore::new(SessionLimits {
        ttl: Duration::from_secs(60),
        max_cache_bytes,
        max_sessions,
    })
}

#[test]
fn sessions_open_cold_and_close_frees_them() {
    let s = store(1000, 10);
    let a = s.get_or_open("a").unwrap();
    assert!(Arc::ptr_eq(&a, &s.get_or_open("a").unwrap()));
    s.record(&a, 300);
    assert_eq!(s.stats().cache_bytes, 300);
    assert!(s.close("a"));
    assert!(!s.close("a"));
    assert_eq!(
        s.stats(),
        StoreStats {
            sessions: 0,
            cache_bytes: 0,
            evicted: [0, 0, 1]
        }
    );
    let generated = s.open().unwrap();
    assert_eq!(generated.id.len(), 32);
    assert!(s.get_or_open("").is_err());
    assert!(s
        .get_or_open(&"x".repeat(MAX_SESSION_ID_BYTES + 1))
        .is_err());
}

#[test]
fn byte_cap_evicts_least_recently_used_idle_sessions() {
    let s = store(1000, 10);
    let a = s.get_or_open("a").unwrap();
    s.record(&a, 400);
    let b = s.get_or_open("b").unwrap();
    s.record(&b, 400);
    let c = s.get_or_open("c").unwrap();
    let _busy = c.session.try_lock().unwrap();
    assert!(!s.record(&c, 400), "a is evicted, c keeps its cache");
    assert!(!s.contains("a") && s.contains("b") && s.contains("c"));
    assert_eq!(s.stats().cache_bytes, 800);
    assert_eq!(s.stats().evicted[EvictionReason::Capacity as usize], 1);
    // One session larger than the cap on its own loses its cache.
    let d = s.get_or_open("d").unwrap();
    let _busy_b = b.session.try_lock().unwrap();
    assert!(s.record(&d, 5000));
    assert!(s.stats().cache_bytes <= 1000);
}

#[test]
fn session_cap_evicts_idle_and_refuses_when_all_are_busy() {
    let s = store(usize::MAX, 2);
    let a = s.get_or_open("a").unwrap();
    let b = s.get_or_open("b").unwrap();
    let _ga = a.session.try_lock().unwrap();
    s.get_or_open("c").unwrap();
    assert!(!s.contains("b") && s.contains("a"));
    let _gc = s
        .get_or_open("c")
        .unwrap()
        .session
        .clone()
        .try_lock_owned()
        .unwrap();
    assert!(matches!(
        s.get_or_open("d"),
        Err(EngineError::Overloaded(_))
    ));
    drop(b);
}

#[test]
fn ttl_sweep_removes_idle_sessions_only() {
    let s = SessionStore::new(SessionLimits {
        ttl: Duration::ZERO,
        max_cache_bytes: usize::MAX,
        max_sessions: 10,
    });
    let a = s.get_or_open("a").unwrap();
    s.record(&a, 10);
    let b = s.get_or_open("b").unwrap();
    let _busy = b.session.try_lock().unwrap();
    assert_eq!(s.sweep_expired(), 1);
    assert!(!s.contains("a") && s.contains("b"));
    assert_eq!(s.stats().evicted[EvictionReason::Ttl as usize], 1);
    assert_eq!(s.stats().cache_bytes, 0);
    // A request still holding an evicted entry finishes without counting its bytes.
    assert!(s.record(&a, 99));
    assert_eq!(s.stats().cache_bytes, 0);
}

#[test]
fn the_listing_shows_chunks_bytes_transport_and_connections_most_recent_first() {
    let s = store(usize::MAX, 10);
    let a = s.get_or_open("a").unwrap();
    a.count_chunk();
    a.count_chunk();
    s.record(&a, 300);
    s.note_transport("a", "grpc");
    s.note_transport("unknown", "http");
    // Everything `a` did happened before `b` opens: `b` is the more recent, also when
    // the clock reads the same for both.
    let b = s.get_or_open("b").unwrap();
    let _hold = s.hold("b").unwrap();
    let list = s.list(10);
    assert_eq!(list.len(), 2);
    let (first, second) = (&list[0], &list[1]);
    assert_eq!((first.id.as_str(), first.serial), ("b", 2));
    assert_eq!(
        (first.chunks, first.transport, first.connected),
        (0, None, true)
    );
    assert_eq!((second.id.as_str(), second.serial), ("a", 1));
    assert_eq!(
        (
            second.chunks,
            second.cache_bytes,
            second.transport,
            second.connected
        ),
        (2, 300, Some("grpc"), false)
    );
    // `a` opened before `b`, so it is at least as old; idle never exceeds age.
    assert!(second.age >= first.age && second.idle <= second.age);
    assert_eq!(s.list(1).len(), 1);
    // A reopened id is a new session with a new number.
    drop(b);
    s.close("a");
    assert_eq!(s.get_or_open("a").unwrap().serial, 3);
}

#[test]
fn a_held_session_outlives_the_ttl_until_its_connection_closes() {
    let s = SessionStore::new(SessionLimits {
        ttl: Duration::ZERO,
        max_cache_bytes: usize::MAX,
        max_sessions: 10,
    });
    s.get_or_open("ws").unwrap();
    let hold = s.hold("ws").unwrap();
    let second = s.hold("ws").unwrap();
    assert!(s.hold("unknown").is_none());
    assert_eq!(s.sweep_expired(), 0);
    drop(hold);
    assert_eq!(s.sweep_expired(), 0, "one connection still holds it");
    drop(second);
    assert_eq!(s.sweep_expired(), 1);
    assert!(!s.contains("ws"));
}

#[test]
fn a_hold_outlives_a_close_or_an_eviction_of_its_session() {
    let s = SessionStore::new(SessionLimits {
        ttl: Duration::ZERO,
        max_cache_bytes: 100,
        max_sessions: 10,
    });
    s.get_or_open("ws").unwrap();
    let hold = s.hold("ws").unwrap();
    // Closed (a DELETE) while the connection stays open: its next request opens the
    // session again, and the TTL leaves that one alone too.
    assert!(s.close("ws"));
    s.get_or_open("ws").unwrap();
    assert_eq!(s.sweep_expired(), 0);
    assert!(s.list(10)[0].connected);
    // Evicted for capacity, then opened again: still held.
    let ws = s.get_or_open("ws").unwrap();
    s.record(&ws, 80);
    let other = s.get_or_open("other").unwrap();
    let busy = other.session.try_lock().unwrap();
    s.record(&other, 80);
    assert!(!s.contains("ws"));
    s.get_or_open("ws").unwrap();
    drop(busy);
    assert_eq!(s.sweep_expired(), 1, "only the unheld session expires");
    assert!(s.contains("ws"));
    drop(hold);
    assert_eq!(s.sweep_expired(), 1);
    assert!(!s.contains("ws"));
    assert!(s.held.is_empty());
}
