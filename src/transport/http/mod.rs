//! The HTTP API (axum): health, readiness, metadata, sessions and Act with JSON bodies
//! (images as base64 RGB8, JPEG or PNG) or openpi msgpack bodies, the openpi websocket
//! on `/` and the status page.

use axum::body::Bytes;
use axum::extract::Request;
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::{header, HeaderMap, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post};
use axum::{Json, Router};
use std::sync::Arc;

use crate::engine::{Engine, EngineError};
use crate::transport::act::{serve_act, Call};
use crate::transport::convert::invalid;
use crate::transport::metadata::metadata_json;
use crate::transport::metrics::Transport;
use crate::transport::{auth, msgpack, openpi, status, AppState};
mod json;
pub use json::{
    ActBody, ActReply, DriftBody, ImageBody, ReuseBody, ReuseField, RtcBody, RtcReply, TimingsMs,
};

impl IntoResponse for EngineError {
    fn into_response(self) -> Response {
        let status = match &self {
            EngineError::InvalidInput { .. } => StatusCode::BAD_REQUEST,
            EngineError::SessionNotFound(_) => StatusCode::NOT_FOUND,
            EngineError::Overloaded(_) => StatusCode::TOO_MANY_REQUESTS,
            EngineError::DeadlineExceeded => StatusCode::GATEWAY_TIMEOUT,
            EngineError::Unauthenticated => StatusCode::UNAUTHORIZED,
            EngineError::ShuttingDown => StatusCode::SERVICE_UNAVAILABLE,
            EngineError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        (
            status,
            Json(serde_json::json!({ "error": self.client_message() })),
        )
            .into_response()
    }
}

async fn healthz() -> &'static str {
    "OK\n"
}

async fn readyz(State(e): State<Arc<Engine>>) -> (StatusCode, &'static str) {
    if e.is_accepting() {
        (StatusCode::OK, "ready\n")
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "shutting down\n")
    }
}

async fn metadata(State(e): State<Arc<Engine>>) -> Json<serde_json::Value> {
    Json(metadata_json(&e))
}

async fn open_session(
    State(e): State<Arc<Engine>>,
) -> Result<(StatusCode, Json<serde_json::Value>), EngineError> {
    let entry = e.sessions().open()?;
    e.sessions()
        .note_transport(&entry.id, Transport::Http.as_str());
    Ok((
        StatusCode::CREATED,
        Json(serde_json::json!({ "session_id": entry.id })),
    ))
}

/// Whether the body is openpi's msgpack-numpy observation rather than JSON.
fn is_msgpack(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|v| {
            let v = v.trim();
            v.eq_ignore_ascii_case("application/msgpack")
                || v.eq_ignore_ascii_case("application/x-msgpack")
        })
}

/// JSON in, JSON out; or an openpi msgpack observation in, the openpi result dict out
/// (with `session_id` added).
async fn act(
    State(app): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Response, EngineError> {
    let call = Call {
        session: Some(&id),
        ..Call::default()
    };
    if !is_msgpack(&headers) {
        let served = serve_act(&app, Transport::Http, call, move |budget| {
            Ok((ActBody::parse(&body)?.into_request(budget)?, ()))
        })
        .await?;
        return Ok(Json(ActReply::new(served.response, served.decode)).into_response());
    }
    let openpi = app.openpi.clone();
    let served = serve_act(&app, Transport::Http, call, move |_| {
        openpi.request(&msgpack::decode(&body)?)
    })
    .await?;
    let mut reply = openpi::result(
        &served.response,
        served.extra.action_dim,
        served.elapsed_ms(),
        None,
    );
    if let rmpv::Value::Map(m) = &mut reply {
        m.push((
            "session_id".into(),
            served.response.session_id.as_str().into(),
        ));
    }
    Ok((
        [(header::CONTENT_TYPE, "application/msgpack")],
        msgpack::encode(&reply),
    )
        .into_response())
}

async fn prometheus(State(app): State<AppState>) -> impl IntoResponse {
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4",
        )],
        app.metrics.render(&app.engine),
    )
}

async fn close_session(
    State(e): State<Arc<Engine>>,
    Path(id): Path<String>,
) -> Result<StatusCode, EngineError> {
    e.close_session(&id)?;
    Ok(StatusCode::NO_CONTENT)
}

/// Rejects `/v1` requests without the API key.
async fn require_key(State(app): State<AppState>, req: Request, next: Next) -> Response {
    if !auth::authorized(app.api_key.as_deref(), req.headers(), false) {
        if req.uri().path().ends_with("/act") {
            app.metrics
                .record_rejected(Transport::Http, &EngineError::Unauthenticated);
        }
        return EngineError::Unauthenticated.into_response();
    }
    next.run(req).await
}

/// What a request body must be, before any of it is read (a content-length over
/// `--max-request-bytes` is refused earlier, by the listener): a body must declare JSON
/// or msgpack (an empty one need not). That keeps web pages away: a browser sends a
/// cross-origin POST without asking first only as `text/plain`, a form type or with no
/// type at all, so a page a user visits cannot drive a robot on the user's network.
async fn body_checks(State(app): State<AppState>, req: Request, next: Next) -> Response {
    use axum::body::HttpBody as _;
    // Only the methods whose bodies the routes read (GET, HEAD and DELETE bodies are
    // ignored; a browser sends none on them).
    let with_body = matches!(*req.method(), Method::POST | Method::PUT | Method::PATCH);
    if !with_body || req.body().is_end_stream() {
        return next.run(req).await;
    }
    let kind = req
        .headers()
        .get(header::CONTENT_TYPE)
        .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned());
    let essence = kind
        .as_deref()
        .map(|k| k.split(';').next().unwrap_or("").trim());
    let accepted = essence.is_some_and(|e| {
        [
            "application/json",
            "application/msgpack",
            "application/x-msgpack",
        ]
        .iter()
        .any(|a| e.eq_ignore_ascii_case(a))
    });
    if accepted {
        return next.run(req).await;
    }
    let message = match kind {
        Some(k) => format!(
            "unsupported content-type `{}`: a body must be application/json or \
             application/msgpack",
            msgpack::shown(&k)
        ),
        None => "a body needs a content-type: application/json or application/msgpack".to_string(),
    };
    if req.uri().path().ends_with("/act") {
        let err = invalid("content-type", message.clone());
        app.metrics.record_rejected(Transport::Http, &err);
    }
    let mut res = (
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        Json(serde_json::json!({ "error": message })),
    )
        .into_response();
    if req.version() < axum::http::Version::HTTP_2 {
        // The body is not used, so the connection cannot carry another request; it is
        // read and dropped meanwhile, so a client still sending it gets this answer, not
        // a reset.
        res.headers_mut().insert(
            header::CONNECTION,
            header::HeaderValue::from_static("close"),
        );
        super::listener::linger(req.into_body());
    }
    res
}

/// Every error answer is JSON (`{"error": "..."}`), also those axum writes itself: an
/// unknown route, a wrong method, a body over the cap, a path segment it cannot read.
async fn json_errors(req: Request, next: Next) -> Response {
    let resp = next.run(req).await;
    let status = resp.status();
    let is_json = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return resp;
    }
    // axum's own rejection texts are short; anything longer is cut, not buffered.
    let text = match axum::body::to_bytes(resp.into_body(), 4096).await {
        Ok(b) => String::from_utf8_lossy(&b).trim().to_string(),
        Err(_) => String::new(),
    };
    let message = match text.is_empty() {
        true => status
            .canonical_reason()
            .unwrap_or("error")
            .to_ascii_lowercase(),
        false => text,
    };
    (status, Json(serde_json::json!({ "error": message }))).into_response()
}

/// The HTTP routes over `app.engine`: the openpi websocket on `/`, which answers a
/// browser with the status page (also on `/status`). Health, readiness, metrics and the
/// page stay open; the page's data, `/v1/stats`, needs the key as every `/v1` route.
pub fn router(app: AppState) -> Router {
    let api = Router::new()
        .route("/v1/metadata", get(metadata))
        .route("/v1/stats", get(status::stats))
        .route("/v1/sessions", post(open_session))
        .route("/v1/sessions/{id}/act", post(act))
        .route("/v1/sessions/{id}", delete(close_session))
        .layer(middleware::from_fn_with_state(app.clone(), require_key));
    Router::new()
        .route("/", get(status::root))
        .route("/status", get(status::page))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(prometheus))
        .merge(api)
        .fallback(|| async { (StatusCode::NOT_FOUND, "no such route") })
        .layer(DefaultBodyLimit::max(app.max_request_bytes))
        .layer(middleware::from_fn_with_state(app.clone(), body_checks))
        .layer(middleware::from_fn(json_errors))
        .with_state(app)
}
