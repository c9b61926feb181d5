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
use base64::Engine as _;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;

use super::act::{serve_act, Call};
use super::convert::{decode_images, invalid, EncodedImage, ImageBudget, ImageEncoding};
use super::map_only::Object;
use super::metadata::metadata_json;
use super::{auth, ms, msgpack, openpi, status, AppState};
use crate::engine::{ActRequest, ActResponse, Engine, EngineError, ReuseOverride};
use crate::metrics::Transport;
use crate::model::{OwnedObservation, RtcFacts, RtcOptions, Sampler};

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
            Json(serde_json::json!({ "error": self.to_string() })),
        )
            .into_response()
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageBody {
    /// For jpeg / png, 0 (or absent) takes the image's own size.
    #[serde(default)]
    pub height: usize,
    #[serde(default)]
    pub width: usize,
    /// `rgb8` (raw HWC bytes), `jpeg` or `png`.
    #[serde(default = "rgb8")]
    pub encoding: String,
    /// Base64 of the image bytes.
    pub data: String,
}

fn rgb8() -> String {
    "rgb8".into()
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActBody {
    pub images: BTreeMap<String, Object<ImageBody>>,
    #[serde(default)]
    pub state: Vec<f32>,
    #[serde(default)]
    pub prompt: String,
    /// `two-step`, `euler` or `euler-N`; the server's default when absent.
    #[serde(default)]
    pub sampler: Option<String>,
    #[serde(default)]
    pub seed: Option<u64>,
    /// `false` recomputes every vision token; a number in (0, 1] is this request's rho.
    #[serde(default)]
    pub reuse: Option<ReuseField>,
    /// Prefix-LLM token reuse for this request; the server's setting when absent.
    #[serde(default)]
    pub llm_reuse: Option<bool>,
    /// Real-time chunking against the session's last chunk; off when absent or null.
    #[serde(default, deserialize_with = "super::map_only::optional_object")]
    pub rtc: Option<RtcBody>,
}

/// `rtc` of a JSON body (`{}` turns it on with every number estimated).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtcBody {
    /// Actions of the last chunk the robot had executed when it took this observation.
    #[serde(default)]
    pub executed: Option<u32>,
    /// Actions it will execute from the last chunk while this one is computed.
    #[serde(default)]
    pub delay: Option<u32>,
    /// The execution horizon, where guidance ends.
    #[serde(default)]
    pub horizon: Option<u32>,
    /// The control rate in actions per second, for the estimates.
    #[serde(default)]
    pub hz: Option<f32>,
    /// false: report the boundary jump without guiding.
    #[serde(default)]
    pub guidance: Option<bool>,
}

impl RtcBody {
    pub(crate) fn options(&self) -> RtcOptions {
        RtcOptions::requested(
            self.executed,
            self.delay,
            self.horizon,
            self.hz,
            self.guidance,
        )
    }
}

impl ActBody {
    /// The body of `bytes`; a failure names the field path it stopped at.
    pub(crate) fn parse(bytes: &[u8]) -> Result<ActBody, EngineError> {
        let de = &mut serde_json::Deserializer::from_slice(bytes);
        let mut track = serde_path_to_error::Track::new();
        let de = serde_path_to_error::Deserializer::new(de, &mut track);
        super::map_only::object(de).map_err(|e| {
            let e = serde_path_to_error::Error::new(track.path(), e);
            let path = e.path().to_string();
            let field = match path.as_str() {
                "." | "?" => "body".to_string(),
                _ => path,
            };
            invalid(field, e.into_inner().to_string())
        })
    }

    pub(crate) fn into_request(self, budget: &ImageBudget<'_>) -> Result<ActRequest, EngineError> {
        let images = decode_images(self.images, budget, |Object(img), field| {
            Ok(EncodedImage {
                encoding: ImageEncoding::parse(&img.encoding, &format!("{field}.encoding"))?,
                height: img.height,
                width: img.width,
                bytes: base64::engine::general_purpose::STANDARD
                    .decode(img.data.as_bytes())
                    .map_err(|e| invalid(format!("{field}.data"), format!("not base64: {e}")))?,
            })
        })?;
        let sampler = match self.sampler {
            Some(s) => Some(s.parse::<Sampler>().map_err(|m| invalid("sampler", m))?),
            None => None,
        };
        Ok(ActRequest {
            observation: OwnedObservation {
                images,
                state: self.state,
                prompt: self.prompt,
            },
            sampler,
            seed: self.seed,
            reuse: reuse_override(self.reuse)?,
            llm_reuse: self.llm_reuse,
            rtc: self.rtc.as_ref().map(RtcBody::options),
        })
    }
}

/// `reuse` of a JSON body as sent: `true`, `false` or a number. Read by its own visitor
/// so that anything else (an array of a million zeros) is refused at its first byte
/// instead of being built into a JSON value first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ReuseField {
    Flag(bool),
    Rho(f64),
}

impl<'de> Deserialize<'de> for ReuseField {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = ReuseField;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("true, false or a rho")
            }
            fn visit_bool<E>(self, v: bool) -> Result<ReuseField, E> {
                Ok(ReuseField::Flag(v))
            }
            fn visit_f64<E>(self, v: f64) -> Result<ReuseField, E> {
                Ok(ReuseField::Rho(v))
            }
            fn visit_u64<E>(self, v: u64) -> Result<ReuseField, E> {
                Ok(ReuseField::Rho(v as f64))
            }
            fn visit_i64<E>(self, v: i64) -> Result<ReuseField, E> {
                Ok(ReuseField::Rho(v as f64))
            }
        }
        d.deserialize_any(Visitor)
    }
}

/// `reuse` of a JSON body: absent or `true` keeps the server's settings, `false` turns
/// reuse off, a number is this request's rho (in (0, 1]), as gRPC's `ReuseOverride`.
fn reuse_override(v: Option<ReuseField>) -> Result<ReuseOverride, EngineError> {
    match v {
        None | Some(ReuseField::Flag(true)) => ReuseOverride::parse(true, None),
        Some(ReuseField::Flag(false)) => ReuseOverride::parse(false, None),
        // A rho too large for f32 becomes inf and fails the range check.
        Some(ReuseField::Rho(rho)) => ReuseOverride::parse(true, Some(rho as f32)),
    }
}

#[derive(Debug, Serialize, Deserialize)]
pub struct TimingsMs {
    pub queue: f64,
    pub decode: f64,
    pub vit: f64,
    pub llm: f64,
    pub action: f64,
    pub total: f64,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct ReuseBody {
    pub kind: String,
    pub tokens_recomputed: usize,
    pub tokens_total: usize,
    pub prefix_tokens_recomputed: usize,
    pub prefix_tokens_total: usize,
    /// Why the chunk ran in full (absent on a reuse chunk).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub full_reason: Option<String>,
    /// How far the scene moved from the session's cache, measured on every planned
    /// reuse chunk (absent when none was planned).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift: Option<DriftBody>,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct DriftBody {
    /// 1 - the mean first-layer key cosine (the worst camera's).
    pub key_cosine: f32,
    /// Share of tokens whose key cosine is below the changed threshold.
    pub changed_fraction: f32,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct ActReply {
    pub session_id: String,
    pub chunk_index: u64,
    pub horizon: usize,
    pub action_dim: usize,
    /// [horizon][action_dim]
    pub actions: Vec<Vec<f32>>,
    pub timings_ms: TimingsMs,
    pub reuse: ReuseBody,
    pub prompt_truncated: bool,
    /// What real-time chunking did; absent when the request did not ask for it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rtc: Option<RtcReply>,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct RtcReply {
    /// `guided`, `measured` (guidance off) or `cold`.
    pub status: String,
    /// Why the chunk is cold: `no_committed_chunk`, `prompt_changed` or
    /// `committed_chunk_exhausted`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cold_reason: Option<String>,
    pub executed: usize,
    /// `request` or `estimated`.
    pub executed_source: String,
    pub delay: usize,
    pub delay_source: String,
    pub horizon: usize,
    /// L2 (robot units) between the last chunk's action the robot is on when it switches
    /// and this chunk's action at that time; absent on a cold chunk.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub boundary_jump: Option<f32>,
}

impl From<&RtcFacts> for RtcReply {
    fn from(f: &RtcFacts) -> Self {
        RtcReply {
            status: f.status.into(),
            cold_reason: f.cold_reason.map(|r| r.as_str().into()),
            executed: f.executed,
            executed_source: f.executed_source.as_str().into(),
            delay: f.delay,
            delay_source: f.delay_source.as_str().into(),
            horizon: f.horizon,
            boundary_jump: f.boundary_jump,
        }
    }
}

impl ActReply {
    fn new(r: ActResponse, decode: std::time::Duration) -> Self {
        let total = r.total(decode);
        let o = r.output;
        let t = o.timings;
        ActReply {
            session_id: r.session_id,
            chunk_index: o.chunk_index,
            horizon: o.horizon,
            action_dim: o.action_dim,
            actions: o
                .actions
                .chunks(o.action_dim)
                .map(<[f32]>::to_vec)
                .collect(),
            timings_ms: TimingsMs {
                queue: ms(r.queue),
                decode: ms(decode),
                vit: ms(t.vit),
                llm: ms(t.llm),
                action: ms(t.action),
                total: ms(total),
            },
            reuse: ReuseBody {
                kind: o.reuse.kind.as_str().into(),
                tokens_recomputed: o.reuse.tokens_recomputed,
                tokens_total: o.reuse.tokens_total,
                prefix_tokens_recomputed: o.reuse.prefix_tokens_recomputed,
                prefix_tokens_total: o.reuse.prefix_tokens_total,
                full_reason: o.reuse.full_reason.map(|r| r.as_str().into()),
                drift: o.reuse.drift.map(|d| DriftBody {
                    key_cosine: d.key_cosine,
                    changed_fraction: d.changed_fraction,
                }),
            },
            prompt_truncated: o.prompt_truncated,
            rtc: o.rtc.as_ref().map(RtcReply::from),
        }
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
