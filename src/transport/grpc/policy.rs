//! The policy service (`vla.v1.PolicyService`): Act, StreamAct, sessions and metadata,
//! over the one Act path every transport shares.

use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Status, Streaming};

use crate::engine::{ActRequest, ActResponse, EngineError, RequestNoise, ReuseOverride};
use crate::model::sampling::warm::MAX_WARM_STEPS;
use crate::model::{OwnedObservation, Sampler, MAX_EULER_STEPS};
use crate::transport::act::{serve_act, Call};
use crate::transport::convert::{decode_images, invalid, EncodedImage, ImageBudget, ImageEncoding};
use crate::transport::grpc::middleware::{Counted, Deadline};
use crate::transport::grpc::pb;
use crate::transport::metrics::Transport;
use crate::transport::wire::{self, WireName};
use crate::transport::{ms, AppState};

use pb::policy_service_server::PolicyService;

/// The fully qualified name the health service reports the policy service under.
pub const SERVICE_NAME: &str = "vla.v1.PolicyService";

pub(crate) struct PolicyGrpc {
    pub(crate) app: AppState,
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
        Some(Kind::WarmSteps(n)) if (1..=MAX_WARM_STEPS as u32).contains(&n) => {
            Ok(Some(Sampler::Warm { steps: n as usize }))
        }
        Some(Kind::WarmSteps(n)) => Err(invalid(
            "sampler.warm_steps",
            format!("{n} is outside 1..={MAX_WARM_STEPS}"),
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
        // Flat and row-major; proto3 cannot tell an empty list from none.
        noise: (!msg.noise.is_empty()).then_some(RequestNoise {
            values: msg.noise,
            shape: None,
        }),
        reuse: match msg.reuse {
            None => ReuseOverride::Default,
            Some(r) => ReuseOverride::parse(r.enabled, r.rho)?,
        },
        llm_reuse: msg.llm_reuse,
        rtc: msg.rtc.map(|r| {
            crate::model::RtcOptions::requested(r.executed, r.delay, r.horizon, r.hz, r.guidance)
        }),
        executed: msg.executed.map(|e| e as usize),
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
        batch: Some(pb::BatchFacts {
            size: r.batch.size as u32,
            wait_ms: ms(r.batch.wait),
        }),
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
            full_reason: o.reuse.full_reason.map_or("", |r| r.wire_name()).into(),
            prefix_tokens_recomputed: o.reuse.prefix_tokens_recomputed as u32,
            prefix_tokens_total: o.reuse.prefix_tokens_total as u32,
            drift: o.reuse.drift.map(|d| pb::Drift {
                key_cosine: d.key_cosine,
                changed_fraction: d.changed_fraction,
            }),
        }),
        prompt_truncated: o.prompt_truncated,
        rtc: o.rtc.map(|f| pb::RtcFacts {
            status: f.status.wire_name().into(),
            cold_reason: f.cold_reason.map_or("", |r| r.wire_name()).into(),
            executed: f.executed as u32,
            executed_source: f.executed_source.wire_name().into(),
            delay: f.delay as u32,
            delay_source: f.delay_source.wire_name().into(),
            horizon: f.horizon as u32,
            boundary_jump: f.boundary_jump,
        }),
        warm: o.warm.map(|w| pb::WarmFacts {
            warm: w.warm,
            cold_reason: w.cold_reason.map_or("", |r| r.as_str()).into(),
            executed: w.executed as u32,
            start_time: w.start_time,
            evaluations: w.evaluations as u32,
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
        let noise_shape = e.backend().noise_shape();
        let d = &e.config().defaults;
        Ok(tonic::Response::new(pb::Metadata {
            model: m.name,
            variant: m.variant.wire_name().into(),
            cameras: m.cameras,
            image_size: m.image_size as u32,
            action_horizon: m.action_horizon as u32,
            action_dim: m.action_dim as u32,
            noise_shape: noise_shape.iter().map(|&d| d as u32).collect(),
            state_dim: m.state_dim as u32,
            max_prompt_tokens: m.max_prompt_tokens as u32,
            sampler: wire::sampler_name(d.sampler),
            adaptor_fitted: m.adaptor_fitted,
            two_step_mid_time: m.two_step_mid_time,
            action_steps: m.action_steps as u32,
            reuse: Some(match d.reuse {
                Some(r) => pb::ReuseSettings {
                    enabled: true,
                    rho: r.rho,
                    mode: r.mode.wire_name().into(),
                    refresh_every: r.refresh_every,
                    llm_reuse: r.llm,
                    drift_metric: r.drift_rule().map_or("", |d| d.metric.wire_name()).into(),
                    drift_threshold: r.drift_rule().map_or(0.0, |d| d.threshold),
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
