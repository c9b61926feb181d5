//! The gRPC API (`proto/vla/v1/policy.proto`), with the standard health service and
//! server reflection. Served through axum, so one middleware stack handles the API key,
//! deadlines (`grpc-timeout`), the request framing check and the size cap's status code.

use axum::extract::{Request, State};
use axum::middleware::{self, Next};
use axum::response::Response;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Status, Streaming};

use super::act::{serve_act, Call};
use super::convert::{decode_images, invalid, EncodedImage, ImageBudget, ImageEncoding};
use super::grpc_codec::FramedBody;
use super::{auth, ms, AppState};
use crate::engine::{ActRequest, ActResponse, EngineError, ReuseOverride};
use crate::metrics::Transport;
use crate::model::{OwnedObservation, Sampler, MAX_EULER_STEPS};

/// Code generated from `proto/` at build time.
pub mod pb {
    tonic::include_proto!("vla.v1");
}

/// The encoded descriptor set of `proto/`, served by reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/descriptor_set.bin"));

use pb::policy_service_server::{PolicyService, PolicyServiceServer};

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
        Status::new(code, e.to_string())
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
struct Counted(Arc<AtomicBool>);

impl Counted {
    fn reject(&self, app: &AppState, status: &Status) {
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
async fn middleware(State(app): State<AppState>, req: Request, next: Next) -> Response {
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

/// The policy service and LeRobot's async-inference service, with health and reflection,
/// as one axum router.
pub fn router(
    app: AppState,
    health: tonic_health::pb::health_server::HealthServer<
        impl tonic_health::pb::health_server::Health,
    >,
) -> axum::Router {
    let policy = PolicyServiceServer::new(PolicyGrpc { app: app.clone() })
        .max_decoding_message_size(app.max_request_bytes);
    // grpcurl and most tools speak reflection v1; older ones only v1alpha.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let v1 = reflection()
        .build_v1()
        .expect("the descriptor sets are valid");
    let v1alpha = reflection()
        .build_v1alpha()
        .expect("the descriptor sets are valid");
    tonic::service::Routes::new(policy)
        .add_service(super::lerobot::service(app.clone()))
        .add_service(health)
        .add_service(v1)
        .add_service(v1alpha)
        .prepare()
        .into_axum_router()
        .layer(middleware::from_fn_with_state(app, middleware))
}

/// The fully qualified name the health service reports the policy service under.
pub const SERVICE_NAME: &str = "vla.v1.PolicyService";

struct PolicyGrpc {
    app: AppState,
}

fn sampler(o: Option<pb::SamplerOverride>) -> Result<Option<Sampler>, EngineError> {
    use pb::sampler_override::Kind;
    match o.and_then(|o| o.kind) {
        None | Some(Kind::TwoStep(false)) => Ok(None),
        Some(Kind::TwoStep(true)) => Ok(Some(Sampler::TwoStep)),
        Some(Kind::EulerSteps(n)) if (1..=MAX_EULER_STEPS as u32).contains(&n) => {
            Ok(Some(Sampler::Euler { steps: n as usize }))
        }
        Some(Kind::EulerSteps(n)) => Err(invalid(
            "sampler.euler_steps",
            format!("{n} is outside 1..={MAX_EULER_STEPS}"),
        )),
    }
}

pub(crate) fn act_request(
    msg: pb::ActRequest,
    budget: &ImageBudget<'_>,
) -> Result<ActRequest, EngineError> {
    let obs = msg
        .observation
        .ok_or_else(|| invalid("observation", "missing"))?;
    let images = decode_images(obs.images, budget, |img, field| {
        let encoding = match pb::ImageEncoding::try_from(img.encoding) {
            Ok(pb::ImageEncoding::Rgb8) => ImageEncoding::Rgb8,
            Ok(pb::ImageEncoding::Jpeg) => ImageEncoding::Jpeg,
            Ok(pb::ImageEncoding::Png) => ImageEncoding::Png,
            Err(_) => {
                return Err(invalid(
                    format!("{field}.encoding"),
                    format!("unknown encoding {}", img.encoding),
                ))
            }
        };
        Ok(EncodedImage {
            encoding,
            height: img.height as usize,
            width: img.width as usize,
            bytes: img.data,
        })
    })?;
    Ok(ActRequest {
        observation: OwnedObservation {
            images,
            state: obs.state,
            prompt: obs.prompt,
        },
        sampler: sampler(msg.sampler)?,
        seed: msg.seed,
        reuse: match msg.reuse {
            None => ReuseOverride::Default,
            Some(r) => ReuseOverride::parse(r.enabled, r.rho)?,
        },
        llm_reuse: msg.llm_reuse,
        rtc: msg.rtc.map(|r| {
            crate::model::RtcOptions::requested(r.executed, r.delay, r.horizon, r.hz, r.guidance)
        }),
    })
}

fn act_response(r: ActResponse, decode: Duration) -> pb::ActResponse {
    let total = r.total(decode);
    let o = r.output;
    let t = o.timings;
    pb::ActResponse {
        session_id: r.session_id,
        chunk_index: o.chunk_index,
        horizon: o.horizon as u32,
        action_dim: o.action_dim as u32,
        actions: o.actions.iter().flat_map(|v| v.to_le_bytes()).collect(),
        timings: Some(pb::StageTimings {
            queue_ms: ms(r.queue),
            decode_ms: ms(decode),
            vit_ms: ms(t.vit),
            llm_ms: ms(t.llm),
            action_ms: ms(t.action),
            total_ms: ms(total),
        }),
        reuse: Some(pb::ReuseFacts {
            kind: match o.reuse.kind {
                crate::model::ChunkKind::Full => pb::ChunkKind::Full,
                crate::model::ChunkKind::Reuse => pb::ChunkKind::Reuse,
            } as i32,
            tokens_recomputed: o.reuse.tokens_recomputed as u32,
            tokens_total: o.reuse.tokens_total as u32,
            full_reason: o.reuse.full_reason.map_or("", |r| r.as_str()).into(),
            prefix_tokens_recomputed: o.reuse.prefix_tokens_recomputed as u32,
            prefix_tokens_total: o.reuse.prefix_tokens_total as u32,
            drift: o.reuse.drift.map(|d| pb::Drift {
                key_cosine: d.key_cosine,
                changed_fraction: d.changed_fraction,
            }),
        }),
        prompt_truncated: o.prompt_truncated,
        rtc: o.rtc.map(|f| pb::RtcFacts {
            status: f.status.into(),
            cold_reason: f.cold_reason.map_or("", |r| r.as_str()).into(),
            executed: f.executed as u32,
            executed_source: f.executed_source.as_str().into(),
            delay: f.delay as u32,
            delay_source: f.delay_source.as_str().into(),
            horizon: f.horizon as u32,
            boundary_jump: f.boundary_jump,
        }),
    }
}

/// A session id from the message, else from `x-session-id` metadata (for proxies that
/// route by it), else none (a new session).
fn session_of(msg_id: &str, md: &tonic::metadata::MetadataMap) -> Option<String> {
    if !msg_id.is_empty() {
        return Some(msg_id.to_string());
    }
    md.get("x-session-id")
        .and_then(|v| v.to_str().ok())
        .filter(|s| !s.is_empty())
        .map(str::to_string)
}

impl PolicyGrpc {
    /// One Act through the shared path, bounded by the call's deadline.
    async fn act_one(
        &self,
        session: Option<&str>,
        msg: pb::ActRequest,
        deadline: Option<Instant>,
    ) -> Result<pb::ActResponse, Status> {
        let call = Call {
            session,
            deadline,
            room_until: None,
        };
        let served = serve_act(&self.app, Transport::Grpc, call, move |budget| {
            Ok((act_request(msg, budget)?, ()))
        })
        .await?;
        Ok(act_response(served.response, served.decode))
    }
}

type ActStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<pb::ActResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for PolicyGrpc {
    async fn get_metadata(
        &self,
        _: tonic::Request<pb::GetMetadataRequest>,
    ) -> Result<tonic::Response<pb::Metadata>, Status> {
        let e = &self.app.engine;
        let m = e.backend().metadata();
        let d = e.config().defaults;
        Ok(tonic::Response::new(pb::Metadata {
            model: m.name,
            variant: m.variant.into(),
            cameras: m.cameras,
            image_size: m.image_size as u32,
            action_horizon: m.action_horizon as u32,
            action_dim: m.action_dim as u32,
            state_dim: m.state_dim as u32,
            max_prompt_tokens: m.max_prompt_tokens as u32,
            sampler: d.sampler.to_string(),
            adaptor_fitted: m.adaptor_fitted,
            action_steps: m.action_steps as u32,
            reuse: Some(match d.reuse {
                Some(r) => pb::ReuseSettings {
                    enabled: true,
                    rho: r.rho,
                    mode: r.mode.as_str().into(),
                    refresh_every: r.refresh_every,
                    llm_reuse: r.llm,
                    drift_metric: r.drift.map_or("", |d| d.metric.as_str()).into(),
                    drift_threshold: r.drift.map_or(0.0, |d| d.threshold),
                },
                None => pb::ReuseSettings::default(),
            }),
            weights: m.weights,
            tokenizer: m.tokenizer.into(),
            dtype: m.dtype.into(),
            device: m.device,
        }))
    }

    async fn open_session(
        &self,
        _: tonic::Request<pb::OpenSessionRequest>,
    ) -> Result<tonic::Response<pb::OpenSessionResponse>, Status> {
        let sessions = self.app.engine.sessions();
        let entry = sessions.open()?;
        sessions.note_transport(&entry.id, Transport::Grpc.as_str());
        Ok(tonic::Response::new(pb::OpenSessionResponse {
            session_id: entry.id.clone(),
        }))
    }

    async fn act(
        &self,
        req: tonic::Request<pb::ActRequest>,
    ) -> Result<tonic::Response<pb::ActResponse>, Status> {
        let deadline = req.extensions().get::<Deadline>().map(|d| d.0);
        // From here the engine's outcome is what is counted.
        if let Some(c) = req.extensions().get::<Counted>() {
            c.0.store(true, Ordering::Release);
        }
        let session = session_of(&req.get_ref().session_id, req.metadata());
        let msg = req.into_inner();
        let resp = self.act_one(session.as_deref(), msg, deadline).await?;
        Ok(tonic::Response::new(resp))
    }

    type StreamActStream = ActStream;

    async fn stream_act(
        &self,
        req: tonic::Request<Streaming<pb::ActRequest>>,
    ) -> Result<tonic::Response<ActStream>, Status> {
        let deadline = req.extensions().get::<Deadline>().map(|d| d.0);
        let header_session = session_of("", req.metadata());
        let counted = req
            .extensions()
            .get::<Counted>()
            .cloned()
            .unwrap_or_default();
        let mut inbound = req.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        let this = PolicyGrpc {
            app: self.app.clone(),
        };
        tokio::spawn(async move {
            let mut stopping = std::pin::pin!(this.app.engine.stopping());
            let mut session = header_session;
            let mut hold = None;
            loop {
                let next = tokio::select! {
                    m = inbound.message() => m,
                    _ = &mut stopping => {
                        let _ = tx.send(Err(EngineError::ShuttingDown.into())).await;
                        return;
                    }
                };
                let msg = match next {
                    Ok(Some(m)) => m,
                    Ok(None) => return, // the client finished the stream
                    Err(s) => {
                        let s = match s.code() {
                            Code::OutOfRange => Status::resource_exhausted(s.message()),
                            _ => s,
                        };
                        // Refused while being read (a client that went away is not).
                        if matches!(
                            s.code(),
                            Code::InvalidArgument
                                | Code::Internal
                                | Code::ResourceExhausted
                                | Code::DeadlineExceeded
                        ) {
                            counted.reject(&this.app, &s);
                        }
                        let _ = tx.send(Err(s)).await;
                        return;
                    }
                };
                if !msg.session_id.is_empty()
                    && session.as_deref().is_some_and(|s| s != msg.session_id)
                {
                    let e = invalid(
                        "session_id",
                        "a stream serves one session; open another stream",
                    );
                    this.app.metrics.record_rejected(Transport::Grpc, &e);
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
                let id = session
                    .clone()
                    .or_else(|| (!msg.session_id.is_empty()).then(|| msg.session_id.clone()));
                let result = this.act_one(id.as_deref(), msg, deadline).await;
                let failed = result.is_err();
                if let Ok(r) = &result {
                    session.get_or_insert_with(|| r.session_id.clone());
                    // An open stream keeps its session from the TTL.
                    if hold.is_none() {
                        hold = this.app.engine.sessions().hold(&r.session_id);
                    }
                }
                if tx.send(result).await.is_err() || failed {
                    return; // the client went away, or the stream ends with the error
                }
            }
        });
        Ok(tonic::Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn close_session(
        &self,
        req: tonic::Request<pb::CloseSessionRequest>,
    ) -> Result<tonic::Response<pb::CloseSessionResponse>, Status> {
        self.app.engine.close_session(&req.get_ref().session_id)?;
        Ok(tonic::Response::new(pb::CloseSessionResponse {}))
    }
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

    #[test]
    fn sampler_override_is_bounded() {
        use pb::sampler_override::Kind;
        let o = |k| Some(pb::SamplerOverride { kind: Some(k) });
        assert_eq!(sampler(None).unwrap(), None);
        assert_eq!(
            sampler(o(Kind::TwoStep(true))).unwrap(),
            Some(Sampler::TwoStep)
        );
        assert_eq!(
            sampler(o(Kind::EulerSteps(4))).unwrap(),
            Some(Sampler::Euler { steps: 4 })
        );
        assert!(sampler(o(Kind::EulerSteps(0))).is_err());
        assert!(sampler(o(Kind::EulerSteps(100_000))).is_err());
    }
}
