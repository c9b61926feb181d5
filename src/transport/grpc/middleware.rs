//! What every gRPC call passes through before its service: the API key, the deadline
//! from `grpc-timeout`, the request body's framing check and the size cap's status code;
//! and the one mapping of the engine's errors to gRPC status codes.

use axum::extract::{Request, State};
use axum::middleware::Next;
use axum::response::Response;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::{Code, Status};

use crate::engine::EngineError;
use crate::transport::convert::invalid;
use crate::transport::grpc_codec::FramedBody;
use crate::transport::metrics::Transport;
use crate::transport::{auth, AppState};

impl From<EngineError> for Status {
    fn from(e: EngineError) -> Status {
        let code = match &e {
            EngineError::InvalidInput { .. } => Code::InvalidArgument,
            EngineError::SessionNotFound(_) => Code::NotFound,
            EngineError::Overloaded(_) => Code::ResourceExhausted,
            EngineError::DeadlineExceeded => Code::DeadlineExceeded,
            EngineError::Unauthenticated => Code::Unauthenticated,
            EngineError::ShuttingDown => Code::Unavailable,
            EngineError::Internal(_) => Code::Internal,
        };
        Status::new(code, e.client_message())
    }
}

/// The absolute deadline of a call, from its `grpc-timeout` header at arrival.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Deadline(pub Instant);

/// Whether an Act or StreamAct call's refusal before the engine (bad framing, a message
/// that does not parse or is over the cap, a body not received in time) is counted in
/// `vla_requests_total` yet: each is counted once, as `invalid`. A unary Act that
/// reaches its handler is counted there, with the engine's outcome.
#[derive(Clone, Default)]
pub(crate) struct Counted(pub(crate) Arc<AtomicBool>);

impl Counted {
    pub(crate) fn reject(&self, app: &AppState, status: &Status) {
        if !self.0.swap(true, Ordering::AcqRel) {
            let e = invalid("body", status.message());
            app.metrics.record_rejected(Transport::Grpc, &e);
        }
    }
}

/// `grpc-timeout`: at most 8 digits and a unit (H, M, S, m, u, n).
fn parse_timeout(v: &str) -> Option<Duration> {
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (n, unit) = v.split_at(v.len() - 1);
    let n: u64 = n.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

const SERVICE_PREFIX: &str = "/vla.v1.PolicyService/";
/// LeRobot's async-inference service.
const LEROBOT_PREFIX: &str = "/transport.AsyncInference/";
/// Server reflection, v1 and v1alpha.
const REFLECTION_PREFIX: &str = "/grpc.reflection.";

/// API key on the policy service and reflection (health stays open), the deadline, the
/// request body's framing (INVALID_ARGUMENT rather than tonic's INTERNAL), and
/// RESOURCE_EXHAUSTED for a message over the size cap (tonic says OUT_OF_RANGE; this
/// service sends OUT_OF_RANGE for nothing else).
pub(crate) async fn middleware(State(app): State<AppState>, req: Request, next: Next) -> Response {
    let path = req.uri().path();
    // Reflection describes the API, so it needs the key too; health stays open for probes.
    let guarded = path.starts_with(SERVICE_PREFIX)
        || path.starts_with(LEROBOT_PREFIX)
        || path.starts_with(REFLECTION_PREFIX);
    if guarded && !auth::authorized(app.api_key.as_deref(), req.headers(), false) {
        if path.ends_with("/Act") || path.ends_with("/StreamAct") {
            app.metrics
                .record_rejected(Transport::Grpc, &EngineError::Unauthenticated);
        }
        return Status::from(EngineError::Unauthenticated)
            .into_http::<tonic::body::Body>()
            .map(axum::body::Body::new);
    }
    let timeout = req
        .headers()
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_timeout);
    let unary_act = path == "/vla.v1.PolicyService/Act";
    let act = unary_act || path == "/vla.v1.PolicyService/StreamAct";
    let counted = Counted::default();
    let mut req = {
        let (app, counted) = (app.clone(), counted.clone());
        req.map(move |body| {
            axum::body::Body::new(FramedBody::new(body, move |status: &Status| {
                if act {
                    counted.reject(&app, status);
                }
            }))
        })
    };
    if let Some(t) = timeout {
        req.extensions_mut().insert(Deadline(Instant::now() + t));
    }
    if act {
        req.extensions_mut().insert(counted.clone());
    }
    let mut resp = next.run(req).await;
    let status = resp.headers().get("grpc-status").cloned();
    if status.as_ref().is_some_and(|s| s == "11") {
        resp.headers_mut()
            .insert("grpc-status", (Code::ResourceExhausted as i32).into());
    }
    // A unary Act answered with an error status in its headers without its handler
    // having run: its message was refused while being read.
    if let Some(code) = status.filter(|s| unary_act && s != "0") {
        let code = code.to_str().ok().and_then(|c| c.parse().ok()).unwrap_or(2);
        let message = resp
            .headers()
            .get("grpc-message")
            .and_then(|m| m.to_str().ok())
            .unwrap_or_default();
        counted.reject(&app, &Status::new(Code::from_i32(code), message));
    }
    resp
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_header_forms() {
        assert_eq!(parse_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_timeout("5u"), Some(Duration::from_micros(5)));
        assert_eq!(parse_timeout("123456789S"), None, "over 8 digits");
        assert_eq!(parse_timeout("10x"), None);
        assert_eq!(parse_timeout("S"), None);
    }
}
