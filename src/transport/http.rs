//! The HTTP API (axum): health, readiness, metadata, sessions and Act with JSON bodies
//! (images as base64 RGB8 bytes).

use axum::body::Bytes;
use axum::extract::Request;
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post};
use axum::{Json, Router};
use base64::Engine as _;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;
use subtle::ConstantTimeEq;

use crate::engine::{ActRequest, ActResponse, Engine, EngineError};
use crate::metrics;
use crate::model::{OwnedObservation, Sampler};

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

fn invalid(field: impl Into<String>, message: impl Into<String>) -> EngineError {
    EngineError::InvalidInput {
        field: field.into(),
        message: message.into(),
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
    pub images: BTreeMap<String, ImageBody>,
    #[serde(default)]
    pub state: Vec<f32>,
    #[serde(default)]
    pub prompt: String,
    /// `two-step`, `euler` or `euler-N`; the server's default when absent.
    #[serde(default)]
    pub sampler: Option<String>,
    #[serde(default)]
    pub seed: Option<u64>,
}

/// Largest side of a compressed image the server decodes; bounds memory per request.
pub const MAX_DECODED_SIDE: u32 = 4096;

/// JPEG / PNG to RGB8 HWC. The declared size must match the image's (0 takes the image's).
fn decode_compressed(
    bytes: &[u8],
    img: &ImageBody,
    field: &str,
) -> Result<(usize, usize, Vec<u8>), EngineError> {
    let format = match img.encoding.to_ascii_lowercase().as_str() {
        "jpeg" => image::ImageFormat::Jpeg,
        _ => image::ImageFormat::Png,
    };
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_DECODED_SIDE);
    limits.max_image_height = Some(MAX_DECODED_SIDE);
    limits.max_alloc = Some(256 << 20);
    reader.limits(limits);
    let decoded = reader
        .decode()
        .map_err(|e| {
            invalid(
                format!("{field}.data"),
                format!("cannot decode {}: {e}", img.encoding),
            )
        })?
        .to_rgb8();
    let (w, h) = (decoded.width() as usize, decoded.height() as usize);
    for (name, declared, actual) in [("height", img.height, h), ("width", img.width, w)] {
        if declared != 0 && declared != actual {
            return Err(invalid(
                format!("{field}.{name}"),
                format!("declared {declared}, the image has {actual}"),
            ));
        }
    }
    Ok((h, w, decoded.into_raw()))
}

impl ActBody {
    fn into_request(self) -> Result<ActRequest, EngineError> {
        let mut images = Vec::with_capacity(self.images.len());
        for (camera, img) in self.images {
            let field = format!("images.{camera}");
            let bytes = base64::engine::general_purpose::STANDARD
                .decode(img.data.as_bytes())
                .map_err(|e| invalid(format!("{field}.data"), format!("not base64: {e}")))?;
            let (height, width, data) = match img.encoding.to_ascii_lowercase().as_str() {
                "rgb8" => (img.height, img.width, bytes),
                "jpeg" | "png" => decode_compressed(&bytes, &img, &field)?,
                other => {
                    return Err(invalid(
                        format!("{field}.encoding"),
                        format!("unknown encoding `{other}` (rgb8, jpeg or png)"),
                    ));
                }
            };
            images.push((camera, height, width, data));
        }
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
        })
    }
}

#[derive(Debug, Serialize, Deserialize)]
pub struct TimingsMs {
    pub queue: f64,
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
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl From<ActResponse> for ActReply {
    fn from(r: ActResponse) -> Self {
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
                vit: ms(t.vit),
                llm: ms(t.llm),
                action: ms(t.action),
                total: ms(t.total + r.queue),
            },
            reuse: ReuseBody {
                kind: o.reuse.kind.as_str().into(),
                tokens_recomputed: o.reuse.tokens_recomputed,
                tokens_total: o.reuse.tokens_total,
            },
            prompt_truncated: o.prompt_truncated,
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
    let d = e.config().defaults;
    // rho is an f32; printed through f64 it would show binary noise (0.4000000059…).
    let reuse = d.reuse.map(|r| {
        serde_json::json!({"rho": (r.rho as f64 * 1e6).round() / 1e6, "mode": r.mode, "refresh_every": r.refresh_every})
    });
    Json(serde_json::json!({
        "model": e.backend().metadata(),
        "sampler": d.sampler,
        "reuse": reuse,
    }))
}

async fn open_session(
    State(e): State<Arc<Engine>>,
) -> Result<(StatusCode, Json<serde_json::Value>), EngineError> {
    let entry = e.sessions().open()?;
    Ok((
        StatusCode::CREATED,
        Json(serde_json::json!({ "session_id": entry.id })),
    ))
}

async fn act(
    State(e): State<Arc<Engine>>,
    Path(id): Path<String>,
    body: Bytes,
) -> Result<Json<ActReply>, EngineError> {
    let started = std::time::Instant::now();
    let parsed = serde_json::from_slice::<ActBody>(&body)
        .map_err(|err| invalid("body", err.to_string()))
        .and_then(ActBody::into_request);
    let req = parsed.inspect_err(|err| metrics::record_rejected("http", err))?;
    let decode = started.elapsed();
    let result = e.act(Some(&id), req, None).await;
    metrics::record_act("http", decode, &result);
    Ok(Json(result?.into()))
}

async fn prometheus(State(e): State<Arc<Engine>>) -> impl IntoResponse {
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4",
        )],
        metrics::render(&e),
    )
}

async fn close_session(
    State(e): State<Arc<Engine>>,
    Path(id): Path<String>,
) -> Result<StatusCode, EngineError> {
    e.close_session(&id)?;
    Ok(StatusCode::NO_CONTENT)
}

/// Settings of the HTTP transport.
#[derive(Debug, Clone, Default)]
pub struct HttpOptions {
    /// Bodies over this many bytes get 413.
    pub max_request_bytes: usize,
    /// When set, every `/v1` route needs `authorization: Bearer KEY`.
    pub api_key: Option<Arc<str>>,
}

/// Rejects `/v1` requests without the API key; the comparison takes the same time
/// whatever prefix of the key matches.
async fn require_key(State(key): State<Option<Arc<str>>>, req: Request, next: Next) -> Response {
    if let Some(key) = key {
        let given = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok());
        let ok = given
            .and_then(|v| v.strip_prefix("Bearer "))
            .is_some_and(|got| bool::from(got.as_bytes().ct_eq(key.as_bytes())));
        if !ok {
            if req.uri().path().ends_with("/act") {
                metrics::record_rejected("http", &EngineError::Unauthenticated);
            }
            return EngineError::Unauthenticated.into_response();
        }
    }
    next.run(req).await
}

/// The HTTP routes over `engine`. Health, readiness and metrics stay open.
pub fn router(engine: Arc<Engine>, opts: HttpOptions) -> Router {
    metrics::handle();
    let api = Router::new()
        .route("/v1/metadata", get(metadata))
        .route("/v1/sessions", post(open_session))
        .route("/v1/sessions/{id}/act", post(act))
        .route("/v1/sessions/{id}", delete(close_session))
        .layer(middleware::from_fn_with_state(
            opts.api_key.clone(),
            require_key,
        ));
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(prometheus))
        .merge(api)
        .layer(DefaultBodyLimit::max(opts.max_request_bytes))
        .with_state(engine)
}
