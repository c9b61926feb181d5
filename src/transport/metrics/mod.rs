//! Prometheus metrics (the `metrics` facade and its Prometheus exporter).
//!
//! Names follow Prometheus conventions: `_seconds` histograms, `_total` counters, labels
//! from small fixed sets, never a session id. The same calls feed the status page's
//! rolling window ([`window`]), so `/metrics` and `/v1/stats` count alike.

mod histogram;
pub mod window;

use metrics::{counter, gauge, histogram};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusRecorder};
use std::sync::Arc;
use std::time::{Duration, Instant};

use strum::VariantArray;

use crate::engine::{ActResponse, Engine, EngineError, EvictionReason};
use crate::model::sampling::warm::ColdReason as WarmColdReason;
use crate::model::{ChunkKind, FullReason, RtcFacts};
use crate::transport::wire::{self, WireName};
use window::{ActSample, Window};

/// Stage latency buckets, 0.5 ms to 10 s.
pub const STAGE_BUCKETS: [f64; 15] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.35, 0.5, 1.0, 2.5, 5.0, 10.0,
];
pub const RATIO_BUCKETS: [f64; 10] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0];
/// Batch size buckets (requests a batch ran together), 1 to 256.
pub const BATCH_BUCKETS: [f64; 12] = [
    1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 32.0, 64.0, 128.0, 256.0,
];
/// Batch wait buckets, 0.1 ms to 100 ms.
pub const BATCH_WAIT_BUCKETS: [f64; 10] = [
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1,
];
/// Boundary jump buckets in the robot's action units (L2), 0.001 to 10.
pub const JUMP_BUCKETS: [f64; 13] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];

/// The Prometheus registry of one server. Each server owns its own (built by `serve`,
/// never installed process-wide), so two servers in one process, as the integration
/// tests run them, never count each other's requests. Its rolling window for the status
/// page starts with it.
#[derive(Clone)]
pub struct Metrics {
    recorder: Arc<PrometheusRecorder>,
    window: Arc<Window>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// A registry with every series described and at 0.
    pub fn new() -> Metrics {
        let recorder = PrometheusBuilder::new()
            .set_buckets_for_metric(
                Matcher::Full("vla_stage_duration_seconds".into()),
                &STAGE_BUCKETS,
            )
            .and_then(|b| {
                b.set_buckets_for_metric(
                    Matcher::Full("vla_tokens_recomputed_ratio".into()),
                    &RATIO_BUCKETS,
                )
            })
            .and_then(|b| {
                b.set_buckets_for_metric(
                    Matcher::Full("vla_rtc_boundary_jump".into()),
                    &JUMP_BUCKETS,
                )
            })
            .and_then(|b| {
                b.set_buckets_for_metric(Matcher::Full("vla_batch_size".into()), &BATCH_BUCKETS)
            })
            .and_then(|b| {
                b.set_buckets_for_metric(
                    Matcher::Full("vla_batch_wait_seconds".into()),
                    &BATCH_WAIT_BUCKETS,
                )
            })
            .expect("non-empty buckets")
            .build_recorder();
        let metrics = Metrics {
            recorder: Arc::new(recorder),
            window: Arc::new(Window::new(Instant::now())),
        };
        metrics.scope(describe);
        metrics
    }

    /// Runs `f` with this registry as the `metrics` macros' recorder. The macros are
    /// synchronous, so a thread-local scope is enough on a multi-threaded runtime.
    fn scope<T>(&self, f: impl FnOnce() -> T) -> T {
        metrics::with_local_recorder(self.recorder.as_ref(), f)
    }

    /// Counts one Act on `transport` and, when it succeeded, its stage timings and reuse
    /// facts. `decode` is the transport's own parsing time.
    pub fn record_act(
        &self,
        transport: Transport,
        decode: Duration,
        result: &Result<ActResponse, EngineError>,
    ) {
        let now = Instant::now();
        let r = match result {
            Ok(r) => r,
            Err(e) => return self.count_request(now, transport, outcome(e)),
        };
        self.count_request(now, transport, "ok");
        let sample = sample(decode, r);
        let reason = r.output.reuse.full_reason;
        self.scope(|| {
            record_sample(&sample, reason);
            histogram!("vla_batch_size").record(r.batch.size as f64);
            histogram!("vla_batch_wait_seconds").record(r.batch.wait.as_secs_f64());
            if let Some(rtc) = &r.output.rtc {
                record_rtc(rtc);
            }
            if let Some(w) = &r.output.warm {
                let outcome = w.cold_reason.map_or("warm", |c| c.as_str());
                counter!("vla_warm_start_chunks_total", "outcome" => outcome).increment(1);
            }
        });
        self.window.record_act(now, transport, &sample);
    }

    /// Counts a request refused before it reached the engine (e.g. an unparsable body).
    pub fn record_rejected(&self, transport: Transport, err: &EngineError) {
        self.count_request(Instant::now(), transport, outcome(err));
    }

    /// An observation from a LeRobot robot: `queued`, `replaced` (a newer one took the
    /// place of one not served yet) or `skipped` (served already, or unchanged).
    pub fn record_lerobot_observation(&self, outcome: &'static str) {
        self.scope(|| {
            counter!("vla_lerobot_observations_total", "outcome" => outcome).increment(1)
        });
    }

    /// A LeRobot robot's policy setup accepted.
    pub fn record_lerobot_setup(&self) {
        self.scope(|| counter!("vla_lerobot_setups_total").increment(1));
    }

    /// A LeRobot `GetActions` that no observation came for in time (answered empty).
    pub fn record_lerobot_empty(&self) {
        self.scope(|| counter!("vla_lerobot_empty_replies_total").increment(1));
    }

    fn count_request(&self, now: Instant, transport: Transport, outcome: &'static str) {
        self.scope(|| count_request(transport, outcome));
        self.window.record_request(now, transport, outcome);
    }

    /// The status window's last minute and the totals since the start.
    pub fn window(&self) -> &Window {
        &self.window
    }

    /// The exposition text, with the engine's gauges brought up to date first.
    pub fn render(&self, engine: &Engine) -> String {
        self.scope(|| set_gauges(engine));
        self.recorder.handle().render()
    }
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_histogram!(
        "vla_stage_duration_seconds",
        Unit::Seconds,
        "Time per Act stage"
    );
    describe_histogram!(
        "vla_batch_size",
        "Per served Act: requests of different sessions in the batch it ran in (itself included)"
    );
    describe_histogram!(
        "vla_batch_wait_seconds",
        Unit::Seconds,
        "Per served Act: how long its batch was held open for more requests (part of the queue stage)"
    );
    describe_counter!(
        "vla_requests_total",
        "Act requests by transport and outcome"
    );
    describe_counter!(
        "vla_chunks_total",
        "Action chunks by ViT kind (full or reuse) and why a full chunk ran"
    );
    describe_counter!("vla_sessions_evicted_total", "Sessions removed, by reason");
    describe_gauge!("vla_sessions_active", "Open sessions");
    describe_gauge!(
        "vla_session_cache_bytes",
        Unit::Bytes,
        "Bytes of all sessions' reuse caches"
    );
    describe_gauge!("vla_inflight_requests", "Act requests being served");
    describe_gauge!("vla_queue_depth", "Act requests waiting for the model");
    describe_histogram!(
        "vla_tokens_recomputed_ratio",
        "Fraction of ViT tokens recomputed per chunk"
    );
    describe_gauge!("vla_model_info", "The loaded model (always 1)");
    describe_histogram!(
        "vla_rtc_boundary_jump",
        "Real-time chunking: L2 (robot units) between the committed action the robot is on \
         when a new chunk arrives and the new chunk's action for that step, by status \
         (guided, or measured with guidance off)"
    );
    describe_counter!(
        "vla_warm_start_chunks_total",
        "Chunks asked of the warm-start sampler, by outcome: warm (started from the \
         session's last chunk) or why it was cold"
    );
    counter!("vla_warm_start_chunks_total", "outcome" => "warm").increment(0);
    for reason in WarmColdReason::VARIANTS {
        counter!("vla_warm_start_chunks_total", "outcome" => reason.as_str()).increment(0);
    }
    describe_counter!(
        "vla_rtc_chunks_total",
        "Chunks that asked for real-time chunking, by status (guided, measured, cold)"
    );
    for status in wire::RtcStatus::VARIANTS {
        counter!("vla_rtc_chunks_total", "status" => status.as_str()).increment(0);
    }
    describe_counter!(
        "vla_rtc_delay_total",
        "Real-time chunking: chunks that followed the last one, by where their delay came \
         from (request, estimated, or clamped: an estimate cut to what the chunk can \
         overlap, so the robot likely runs past the guided prefix; ask more often)"
    );
    for source in wire::RtcSource::VARIANTS {
        counter!("vla_rtc_delay_total", "source" => source.as_str()).increment(0);
    }
    describe_counter!(
        "vla_lerobot_observations_total",
        "Observations from LeRobot robot clients, by what became of them (queued, replaced \
         by a newer one before being served, skipped as served already or unchanged)"
    );
    for outcome in ["queued", "replaced", "skipped"] {
        counter!("vla_lerobot_observations_total", "outcome" => outcome).increment(0);
    }
    describe_counter!(
        "vla_lerobot_setups_total",
        "LeRobot robot clients' policy setups accepted"
    );
    counter!("vla_lerobot_setups_total").increment(0);
    describe_counter!(
        "vla_lerobot_empty_replies_total",
        "LeRobot GetActions answered empty: no observation came in time"
    );
    counter!("vla_lerobot_empty_replies_total").increment(0);
    // Every series exists from the start at 0, so dashboards and rate() see them before
    // the first request of each kind.
    for &transport in Transport::VARIANTS {
        for outcome in OUTCOMES {
            counter!("vla_requests_total", "transport" => transport.as_str(), "outcome" => outcome)
                .increment(0);
        }
    }
    for reason in wire::FullReason::VARIANTS {
        let full = wire::ChunkKind::Full.as_str();
        counter!("vla_chunks_total", "kind" => full, "reason" => reason.as_str()).increment(0);
    }
    let reuse = wire::ChunkKind::Reuse.as_str();
    counter!("vla_chunks_total", "kind" => reuse, "reason" => "none").increment(0);
}

/// The transport an Act came in on: the `transport` label.
#[derive(Debug, Clone, Copy, PartialEq, Eq, strum::IntoStaticStr, strum::VariantArray)]
#[strum(serialize_all = "lowercase")]
pub enum Transport {
    Grpc,
    Http,
    /// The openpi websocket.
    Ws,
    /// LeRobot's async-inference gRPC service (its `robot_client`).
    LeRobot,
}

impl Transport {
    pub fn as_str(self) -> &'static str {
        self.into()
    }
}

/// The `outcome` label's values.
pub const OUTCOMES: [&str; 5] = ["ok", "invalid", "unauthenticated", "overloaded", "error"];

/// `outcome` label of a failed request.
pub fn outcome(err: &EngineError) -> &'static str {
    match err {
        EngineError::InvalidInput { .. } | EngineError::SessionNotFound(_) => "invalid",
        EngineError::Overloaded(_) | EngineError::ShuttingDown | EngineError::DeadlineExceeded => {
            "overloaded"
        }
        EngineError::Unauthenticated => "unauthenticated",
        EngineError::Internal(_) => "error",
    }
}

fn count_request(transport: Transport, outcome: &'static str) {
    counter!("vla_requests_total", "transport" => transport.as_str(), "outcome" => outcome)
        .increment(1);
}

/// A served Act's stage timings and reuse facts, as both the registry and the window take
/// them.
fn sample(decode: Duration, r: &ActResponse) -> ActSample {
    let t = r.output.timings;
    let facts = r.output.reuse;
    ActSample {
        stages: [r.queue, decode, t.vit, t.llm, t.action, r.total(decode)],
        reuse_chunk: facts.kind == ChunkKind::Reuse,
        tokens: (facts.tokens_recomputed, facts.tokens_total),
        prefix_tokens: (facts.prefix_tokens_recomputed, facts.prefix_tokens_total),
        batch_size: r.batch.size,
    }
}

/// A chunk's real-time chunking facts: its status, where a followed chunk's delay came
/// from and, when measured, the boundary jump.
fn record_rtc(rtc: &RtcFacts) {
    counter!("vla_rtc_chunks_total", "status" => rtc.status.wire_name()).increment(1);
    if rtc.cold_reason.is_none() {
        counter!("vla_rtc_delay_total", "source" => rtc.delay_source.wire_name()).increment(1);
    }
    if let Some(jump) = rtc.boundary_jump {
        histogram!("vla_rtc_boundary_jump", "status" => rtc.status.wire_name()).record(jump as f64);
    }
}

fn record_sample(s: &ActSample, full_reason: Option<FullReason>) {
    for (stage, d) in window::STAGES.into_iter().zip(s.stages) {
        histogram!("vla_stage_duration_seconds", "stage" => stage).record(d.as_secs_f64());
    }
    let kind = if s.reuse_chunk {
        ChunkKind::Reuse
    } else {
        ChunkKind::Full
    }
    .wire_name();
    let reason = full_reason.map_or("none", FullReason::wire_name);
    counter!("vla_chunks_total", "kind" => kind, "reason" => reason).increment(1);
    let (recomputed, total) = s.tokens;
    histogram!("vla_tokens_recomputed_ratio").record(recomputed as f64 / total.max(1) as f64);
}

fn set_gauges(engine: &Engine) {
    let s = engine.stats();
    gauge!("vla_sessions_active").set(s.store.sessions as f64);
    gauge!("vla_session_cache_bytes").set(s.store.cache_bytes as f64);
    gauge!("vla_inflight_requests").set(s.inflight as f64);
    gauge!("vla_queue_depth").set(s.queue_depth as f64);
    for reason in EvictionReason::ALL {
        counter!("vla_sessions_evicted_total", "reason" => reason.wire_name())
            .absolute(s.store.evicted[reason as usize]);
    }
    let meta = engine.backend().metadata();
    let sampler = wire::sampler_name(engine.config().defaults.sampler);
    let variant = meta.variant.wire_name();
    gauge!("vla_model_info", "model" => meta.name, "variant" => variant, "sampler" => sampler)
        .set(1.0);
}
