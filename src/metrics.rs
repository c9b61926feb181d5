//! Prometheus metrics (the `metrics` facade and its Prometheus exporter).
//!
//! Names follow Prometheus conventions: `_seconds` histograms, `_total` counters, labels
//! from small fixed sets, never a session id.

use metrics::{counter, gauge, histogram};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusRecorder};
use std::sync::Arc;
use std::time::Duration;

use crate::engine::{ActResponse, Engine, EngineError, EvictionReason};
use crate::model::FullReason;

/// Stage latency buckets, 0.5 ms to 10 s.
pub const STAGE_BUCKETS: [f64; 15] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.35, 0.5, 1.0, 2.5, 5.0, 10.0,
];
pub const RATIO_BUCKETS: [f64; 10] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0];
/// Boundary jump buckets in the robot's action units (L2), 0.001 to 10.
pub const JUMP_BUCKETS: [f64; 13] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
/// The `status` label of RTC chunks.
pub const RTC_STATUSES: [&str; 3] = ["guided", "measured", "cold"];

/// The Prometheus registry of one server. Each server owns its own (built by `serve`,
/// never installed process-wide), so two servers in one process, as the integration
/// tests run them, never count each other's requests.
#[derive(Clone)]
pub struct Metrics {
    recorder: Arc<PrometheusRecorder>,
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
            .expect("non-empty buckets")
            .build_recorder();
        let metrics = Metrics {
            recorder: Arc::new(recorder),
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
        self.scope(|| record_act(transport, decode, result));
    }

    /// Counts a request refused before it reached the engine (e.g. an unparsable body).
    pub fn record_rejected(&self, transport: Transport, err: &EngineError) {
        self.scope(|| count_request(transport, outcome(err)));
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
        "vla_rtc_chunks_total",
        "Chunks that asked for real-time chunking, by status (guided, measured, cold)"
    );
    for status in RTC_STATUSES {
        counter!("vla_rtc_chunks_total", "status" => status).increment(0);
    }
    // Every series exists from the start at 0, so dashboards and rate() see them before
    // the first request of each kind.
    for transport in Transport::ALL {
        for outcome in OUTCOMES {
            counter!("vla_requests_total", "transport" => transport.as_str(), "outcome" => outcome)
                .increment(0);
        }
    }
    for reason in FullReason::ALL {
        counter!("vla_chunks_total", "kind" => "full", "reason" => reason.as_str()).increment(0);
    }
    counter!("vla_chunks_total", "kind" => "reuse", "reason" => "none").increment(0);
}

/// The transport an Act came in on: the `transport` label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    Grpc,
    Http,
    /// The openpi websocket.
    Ws,
}

impl Transport {
    pub const ALL: [Transport; 3] = [Transport::Grpc, Transport::Http, Transport::Ws];

    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Grpc => "grpc",
            Transport::Http => "http",
            Transport::Ws => "ws",
        }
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

fn record_act(transport: Transport, decode: Duration, result: &Result<ActResponse, EngineError>) {
    let r = match result {
        Ok(r) => r,
        Err(e) => return count_request(transport, outcome(e)),
    };
    count_request(transport, "ok");
    let t = r.output.timings;
    let total = r.total(decode);
    for (stage, d) in [
        ("queue", r.queue),
        ("decode", decode),
        ("vit", t.vit),
        ("llm", t.llm),
        ("action", t.action),
        ("total", total),
    ] {
        histogram!("vla_stage_duration_seconds", "stage" => stage).record(d.as_secs_f64());
    }
    let facts = r.output.reuse;
    let reason = facts.full_reason.map_or("none", FullReason::as_str);
    counter!("vla_chunks_total", "kind" => facts.kind.as_str(), "reason" => reason).increment(1);
    histogram!("vla_tokens_recomputed_ratio")
        .record(facts.tokens_recomputed as f64 / facts.tokens_total.max(1) as f64);
    if let Some(rtc) = &r.output.rtc {
        counter!("vla_rtc_chunks_total", "status" => rtc.status).increment(1);
        if let Some(jump) = rtc.boundary_jump {
            histogram!("vla_rtc_boundary_jump", "status" => rtc.status).record(jump as f64);
        }
    }
}

fn set_gauges(engine: &Engine) {
    let s = engine.stats();
    gauge!("vla_sessions_active").set(s.store.sessions as f64);
    gauge!("vla_session_cache_bytes").set(s.store.cache_bytes as f64);
    gauge!("vla_inflight_requests").set(s.inflight as f64);
    gauge!("vla_queue_depth").set(s.queue_depth as f64);
    for reason in EvictionReason::ALL {
        counter!("vla_sessions_evicted_total", "reason" => reason.as_str())
            .absolute(s.store.evicted[reason as usize]);
    }
    let meta = engine.backend().metadata();
    let sampler = engine.config().defaults.sampler.to_string();
    gauge!("vla_model_info", "model" => meta.name, "variant" => meta.variant, "sampler" => sampler)
        .set(1.0);
}
