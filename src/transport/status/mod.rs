//! The live status page: `GET /` without a websocket upgrade (and `/status`) answers one
//! embedded HTML file, which polls `GET /v1/stats` (behind the API key) every second.
//! Its numbers come from the metrics' rolling window, the engine's gauges and the session
//! store, the sources `/metrics` reads.

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue};
use axum::response::{Html, IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};
use std::time::{Duration, Instant};

use super::listener::ConnActivity;
use super::metadata::metadata_json;
use super::{websocket, AppState};
use crate::engine::{EvictionReason, SessionInfo};
use crate::transport::wire::WireName;
use axum::Extension;

/// The page: HTML, CSS and script in one file, nothing fetched but `/v1/stats`.
const PAGE: &str = include_str!("page.html");

/// Sessions the page lists at most (the most recently used); `sessions.active` counts all.
pub const MAX_LISTED: usize = 100;

/// `GET /`: openpi's websocket for a client that asks for one, the page for a browser.
/// A request that asks for a websocket and gets the handshake wrong is refused as before,
/// never answered with the page.
pub(super) async fn root(
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
    state: State<AppState>,
    activity: Option<Extension<ConnActivity>>,
    headers: HeaderMap,
) -> Response {
    match ws {
        Ok(ws) => websocket::upgrade(state, activity, headers, ws).await,
        Err(rejection) if asks_for_websocket(&headers) => rejection.into_response(),
        Err(_) => page().await,
    }
}

fn asks_for_websocket(headers: &HeaderMap) -> bool {
    headers
        .get_all(header::UPGRADE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.to_ascii_lowercase().contains("websocket"))
}

/// The page itself (`/status`). It holds no data, so it needs no key: the script asks for
/// one when `/v1/stats` answers 401.
pub(super) async fn page() -> Response {
    let mut resp = Html(PAGE).into_response();
    let h = resp.headers_mut();
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    // Nothing but this origin's `/v1/stats` may be reached from the page: it works
    // offline and no CDN or injected script can load.
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; \
             connect-src 'self'; img-src data:; base-uri 'none'; form-action 'none'; \
             frame-ancestors 'none'",
        ),
    );
    resp
}

fn secs(d: Duration) -> f64 {
    (d.as_secs_f64() * 10.0).round() / 10.0
}

/// A session's row. Its `label` ("session 3") names it on any server: the session's place
/// in the opening order, kept while it lives, and nothing of its id (a counter, not a
/// hash: no id can be recovered or confirmed from it).
fn session_row(s: SessionInfo, ids_shown: bool) -> Value {
    let mut row = json!({
        "serial": s.serial,
        "label": format!("session {}", s.serial),
        "transport": s.transport,
        "chunks": s.chunks,
        "age_secs": secs(s.age),
        "idle_secs": secs(s.idle),
        "cache_bytes": s.cache_bytes,
        "connected": s.connected,
    });
    if ids_shown {
        row["id"] = s.id.into();
    }
    row
}

/// `GET /v1/stats`. Session ids are listed only on a server that has an API key (this
/// route then needs it, so the caller gave it): without one anyone may open the page, and
/// an id is all it takes to act on or close another robot's session.
pub(super) async fn stats(State(app): State<AppState>) -> Response {
    let e = &app.engine;
    let now = Instant::now();
    let window = app.metrics.window();
    let (last_minute, totals) = window.snapshot(now);
    let s = e.stats();
    let limits = e.sessions().limits();
    let ids_shown = app.api_key.is_some();
    // The most recently used sessions, in opening order: a row stays in its place while
    // the sessions take turns being the latest.
    let mut listed = e.sessions().list(MAX_LISTED);
    listed.sort_by_key(|info| info.serial);
    let list: Vec<Value> = listed
        .into_iter()
        .map(|info| session_row(info, ids_shown))
        .collect();
    let evicted: serde_json::Map<String, Value> = EvictionReason::ALL
        .iter()
        .map(|&r| {
            (
                r.wire_name().to_string(),
                s.store.evicted[r as usize].into(),
            )
        })
        .collect();
    let mut body = metadata_json(e);
    let extra = json!({
        "uptime_secs": secs(now.saturating_duration_since(window.start())),
        "accepting": e.is_accepting(),
        "engine": {
            "queue_depth": s.queue_depth,
            "queue_capacity": e.config().queue_depth,
            "inflight": s.inflight,
        },
        "sessions": {
            "active": s.store.sessions,
            "max": limits.max_sessions,
            "cache_bytes": s.store.cache_bytes,
            "max_cache_bytes": limits.max_cache_bytes,
            "ttl_secs": limits.ttl.as_secs(),
            "evicted": evicted,
            "ids_shown": ids_shown,
            "listed": list.len(),
            "list": list,
        },
        "window": last_minute,
        "totals": totals,
    });
    if let (Value::Object(b), Value::Object(x)) = (&mut body, extra) {
        b.extend(x);
    }
    let mut resp = Json(body).into_response();
    resp.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    resp
}
