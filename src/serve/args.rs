//! `vla-serve serve`'s command line: every flag a clap option with an environment
//! variable, and how the flags become the engine's configuration.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use crate::cli::model_args::{AdaptorArgs, ModelArgs};
use crate::cli::values::{non_negative_f32, open_unit_f32, positive_secs};
use crate::engine::{Engine, EngineConfig, SessionLimits};
use crate::model::reuse::{DriftMetric, DriftPolicy, DriftRule};
use crate::model::sampling::rtc::GuidanceMode;
use crate::model::{InferOptions, ReuseConfig, ReuseMode, Sampler, WarmStart};
use crate::transport::listener::{self, ConnLimits};
use crate::transport::metrics::Metrics;
use crate::transport::openpi::{Layout, MappingOptions, OpenpiMapping};
use crate::transport::{wire, AppState, DecodePool};

#[derive(clap::Args, Debug, Clone)]
pub struct ServeArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    #[command(flatten)]
    pub adaptor: AdaptorArgs,
    /// HTTP API, metrics and the openpi websocket (openpi's port).
    #[arg(long, env = "VLA_HTTP_ADDR", default_value = "0.0.0.0:8000")]
    pub http_addr: SocketAddr,
    /// gRPC API, with the standard health service and server reflection.
    #[arg(long, env = "VLA_GRPC_ADDR", default_value = "0.0.0.0:50051")]
    pub grpc_addr: SocketAddr,
    /// Default sampler: `two-step`, `euler`, `euler-N`, or `warm-N` (N = 1 to 4 Euler
    /// steps from the session's last chunk, shifted by the actions executed since and
    /// noised to `--warm-start-time`; a chunk with nothing to continue is two-step).
    #[arg(long, env = "VLA_SAMPLER", default_value = "two-step", value_parser = wire::parse_sampler)]
    pub sampler: Sampler,
    /// The warm-start sampler's start time τ in (0, 1): how much of its start is fresh
    /// noise (the rest the shifted last chunk); 0.7 measured best on the demo policy.
    #[arg(long, env = "VLA_WARM_START_TIME", default_value_t = crate::model::sampling::warm::DEFAULT_WARM_START_TIME, value_parser = open_unit_f32)]
    pub warm_start_time: f32,
    /// Actions of the last chunk a robot executes before it sends its next observation
    /// (its replan interval), for warm-start requests that do not say (`executed`): what
    /// openpi and LeRobot clients, whose messages cannot say, need.
    #[arg(long, env = "VLA_WARM_EXECUTED")]
    pub warm_executed: Option<usize>,
    /// Turns temporal token reuse off.
    #[arg(long, env = "VLA_NO_REUSE")]
    pub no_reuse: bool,
    /// Fraction of the ViT's patch tokens recomputed on a reuse chunk, in (0, 1].
    #[arg(long, env = "VLA_REUSE_RHO", default_value_t = 0.4)]
    pub reuse_rho: f32,
    /// What a reuse chunk recomputes: `attention` (the paper: attention for the updated
    /// queries only, the MLP over every token) or `layer` (updated tokens alone go through
    /// attention and MLP; the others keep their cached layer outputs).
    #[arg(long, env = "VLA_REUSE_MODE", default_value = "attention", value_parser = wire::flag::<wire::ReuseMode, ReuseMode>())]
    pub reuse_mode: ReuseMode,
    /// A full chunk every this many chunks of a session (2: full and reuse alternate).
    #[arg(long, env = "VLA_REFRESH_EVERY", default_value_t = 2)]
    pub refresh_every: u32,
    /// Prefix-LLM token reuse: on a reuse chunk the Gemma prefix recomputes only the image
    /// tokens the ViT recomputed plus the language tokens (a request may override it). It
    /// comes with the drift rule at changed fraction 0.8 (see `--drift-threshold`): on the
    /// demo policy, prefix reuse at `--refresh-every 4` costs 10 points of task success
    /// without the rule and about 4 with it (docs/demo-policy.md).
    #[arg(long, env = "VLA_LLM_REUSE")]
    pub llm_reuse: bool,
    /// Drift rule: a reuse chunk whose drift from the cache exceeds this runs as a full
    /// chunk (`full_reason: drift`), with or without prefix reuse. Absent: 0.8 of
    /// `changed-fraction` on chunks with prefix reuse, none on the others.
    #[arg(long, env = "VLA_DRIFT_THRESHOLD", conflicts_with = "no_drift_rule")]
    pub drift_threshold: Option<f32>,
    /// What `--drift-threshold` measures: `changed-fraction` (the default; share of tokens
    /// whose first-layer key cosine is below 0.98) or `key-cosine` (1 - mean key cosine).
    #[arg(long, env = "VLA_DRIFT_METRIC", requires = "drift_threshold", value_parser = wire::flag::<wire::DriftMetric, DriftMetric>())]
    pub drift_metric: Option<DriftMetric>,
    /// No drift rule, not even with prefix reuse: reuse chunks refresh only every
    /// `--refresh-every` chunks (and when the prompt, cameras or image sizes change).
    #[arg(long, env = "VLA_NO_DRIFT_RULE")]
    pub no_drift_rule: bool,
    /// Real-time chunking's guidance weight cap β: how hard a request's `rtc` pulls the
    /// new chunk toward the last one (the paper's 5; 0 turns guidance off).
    #[arg(long, env = "VLA_RTC_MAX_GUIDANCE", default_value_t = crate::model::sampling::rtc::DEFAULT_MAX_GUIDANCE, value_parser = non_negative_f32)]
    pub rtc_max_guidance: f32,
    /// Real-time chunking's guidance: `constant` (the velocity taken as constant in x, no
    /// backward pass) or `vjp` (the paper's vector-Jacobian product through the action
    /// expert: one backward pass per velocity evaluation).
    #[arg(long, env = "VLA_RTC_GUIDANCE", default_value = "constant", value_parser = wire::flag::<wire::GuidanceMode, GuidanceMode>())]
    pub rtc_guidance: GuidanceMode,
    /// Idle sessions are dropped after this many seconds.
    #[arg(long, env = "VLA_SESSION_TTL_SECS", default_value_t = 300)]
    pub session_ttl_secs: u64,
    /// Cap on the bytes of all sessions' reuse caches (least recently used evicted).
    #[arg(long, env = "VLA_MAX_CACHE_BYTES", default_value_t = 2 << 30)]
    pub max_cache_bytes: usize,
    /// Open sessions at most; a new one past this evicts the least recently used idle
    /// session (and is refused as overloaded when every session is busy).
    #[arg(long, env = "VLA_MAX_SESSIONS", default_value_t = 1024)]
    pub max_sessions: usize,
    /// Acts the model runs at once. Each Act already spreads over every core, so more than
    /// one pays only where one Act leaves the machine idle part of the time (a GPU, a
    /// small model on many cores); a session's Acts still run one after another.
    #[arg(long, env = "VLA_WORKERS", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub workers: u16,
    /// Most requests (each a different session's) the model runs as one batch: their
    /// full ViT chunks, whole prefixes and sampler steps as one pass each, every chunk
    /// the one its request gets alone. 1 runs each request alone.
    #[arg(long, env = "VLA_MAX_BATCH", default_value_t = crate::engine::DEFAULT_MAX_BATCH as u16, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub max_batch: u16,
    /// How long (milliseconds) a worker with fewer than --max-batch requests waits for
    /// more before it runs them; 0 runs what is waiting at once (a batch forms only from
    /// requests that queued while the one before ran).
    #[arg(long, env = "VLA_BATCH_WAIT_MS", default_value_t = 0.0, value_parser = non_negative_f32)]
    pub batch_wait_ms: f32,
    /// Requests waiting for the model; more are answered 429 at once.
    #[arg(long, env = "VLA_QUEUE_DEPTH", default_value_t = 64)]
    pub queue_depth: usize,
    /// Largest HTTP body, gRPC message or websocket frame accepted (bytes); larger ones
    /// are refused with 413 / RESOURCE_EXHAUSTED / an error frame (an HTTP body at once
    /// from its content-length). Also what the bodies being received on one connection
    /// (HTTP/2 streams) may buffer together.
    #[arg(long, env = "VLA_MAX_REQUEST_BYTES", default_value_t = 16 << 20)]
    pub max_request_bytes: usize,
    /// Decoded bytes of one request's images together, at most (RGB8: 3 per pixel);
    /// checked from the declared sizes and JPEG / PNG headers before anything is decoded.
    #[arg(long, env = "VLA_MAX_DECODED_BYTES", default_value_t = 32 << 20)]
    pub max_decoded_bytes: usize,
    /// Decoded image bytes of all requests waiting or running together, at most; a
    /// request past it is answered 429 (an openpi websocket waits for room as for a full
    /// queue). At least `--max-decoded-bytes`.
    #[arg(long, env = "VLA_MAX_QUEUED_IMAGE_BYTES", default_value_t = crate::engine::DEFAULT_MAX_QUEUED_IMAGE_BYTES)]
    pub max_queued_image_bytes: usize,
    /// Requests decoded at once (JSON, base64, JPEG / PNG, msgpack), on blocking threads
    /// apart from the network's; 0: one per CPU core.
    #[arg(long, env = "VLA_DECODE_THREADS", default_value_t = 0)]
    pub decode_threads: usize,
    /// An openpi websocket observation that finds the queue full waits this long for
    /// room (a control loop would rather wait its turn than lose its connection), then
    /// gets the error and the close.
    #[arg(long, env = "VLA_WS_QUEUE_WAIT_MS", default_value_t = 10_000)]
    pub ws_queue_wait_ms: u64,
    /// Requires `authorization: Bearer KEY` on every /v1 route (health and metrics stay open).
    #[arg(long, env = "VLA_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// On SIGTERM / ctrl-c, in-flight requests get this long to finish.
    #[arg(long, env = "VLA_DRAIN_SECS", default_value_t = 10)]
    pub drain_secs: u64,
    /// Seconds a client has to send a whole request head once its first byte arrived
    /// (HTTP/1: every request; HTTP/2: the connection's setup and first request); a
    /// connection still short of it then is closed. Fractions allowed.
    #[arg(long, env = "VLA_HEADER_READ_TIMEOUT_SECS", default_value = "10", value_parser = positive_secs)]
    pub header_read_timeout_secs: Duration,
    /// Seconds a connection with no request in flight may go without a byte either way
    /// before it is closed (keep-alives, idle gRPC channels, silent websockets). A request,
    /// gRPC stream or websocket exchange in progress is never cut. Fractions allowed.
    #[arg(long, env = "VLA_IDLE_TIMEOUT_SECS", default_value = "60", value_parser = positive_secs)]
    pub idle_timeout_secs: Duration,
    /// Seconds a request body has to arrive whole once its head is in (a gRPC stream's
    /// message, once its first byte is in; between messages a stream may pause). A body
    /// still short of it then is answered 408 (the HTTP/1 connection closed) or
    /// DEADLINE_EXCEEDED, and what it buffered is freed. Fractions allowed.
    #[arg(long, env = "VLA_BODY_READ_TIMEOUT_SECS", default_value = "30", value_parser = positive_secs)]
    pub body_read_timeout_secs: Duration,
    /// Open connections at most on each listener (HTTP, gRPC). At the cap a new connection
    /// closes the one idle the longest (a connection whose requests all wait on the
    /// client, a body still coming or a stream between messages, counts as idle after
    /// those with none); when none is idle it is itself closed at once.
    /// Lowered at start to fit the open-file limit.
    #[arg(long, env = "VLA_MAX_CONNECTIONS", default_value_t = 1024,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub max_connections: u32,
    /// Observation layout of openpi clients (websocket and msgpack bodies).
    #[arg(long, env = "VLA_OPENPI_LAYOUT", value_enum, default_value = "auto")]
    pub openpi_layout: Layout,
    /// `KEY=CAMERA` (repeatable, or comma-separated in the env var): a custom openpi
    /// mapping from observation keys (nested maps joined by `/`) to model cameras.
    #[arg(
        long = "openpi-camera",
        env = "VLA_OPENPI_CAMERAS",
        value_delimiter = ','
    )]
    pub openpi_cameras: Vec<String>,
    /// State keys of the custom mapping, concatenated in order.
    #[arg(long = "openpi-state", env = "VLA_OPENPI_STATE", value_delimiter = ',')]
    pub openpi_state: Vec<String>,
    /// Trims openpi actions to this many dims (0: the layout's embodiment, e.g. 7 for LIBERO).
    #[arg(long, env = "VLA_OPENPI_ACTION_DIM", default_value_t = 0)]
    pub openpi_action_dim: usize,
    #[command(flatten)]
    pub lerobot: crate::transport::grpc::lerobot::LeRobotArgs,
    #[command(flatten)]
    pub tls: listener::TlsArgs,
}

impl ServeArgs {
    pub fn engine_config(&self) -> anyhow::Result<EngineConfig> {
        let reuse = (!self.no_reuse).then_some(ReuseConfig {
            rho: self.reuse_rho,
            mode: self.reuse_mode,
            refresh_every: self.refresh_every,
            llm: self.llm_reuse,
            drift: match (self.no_drift_rule, self.drift_threshold) {
                (true, _) => DriftPolicy::Off,
                (false, Some(threshold)) => DriftPolicy::Always(DriftRule {
                    metric: self.drift_metric.unwrap_or(DriftMetric::ChangedFraction),
                    threshold,
                }),
                (false, None) => DriftPolicy::default(),
            },
        });
        if let Some(r) = &reuse {
            r.validate().map_err(anyhow::Error::msg)?;
        }
        if self.max_queued_image_bytes < self.max_decoded_bytes {
            anyhow::bail!(
                "--max-queued-image-bytes ({}) is below --max-decoded-bytes ({}): a request \
                 the decoder accepts could never be admitted",
                self.max_queued_image_bytes,
                self.max_decoded_bytes
            );
        }
        Ok(EngineConfig {
            queue_depth: self.queue_depth,
            workers: usize::from(self.workers),
            max_batch: usize::from(self.max_batch),
            batch_wait: Duration::from_secs_f64(f64::from(self.batch_wait_ms) / 1000.0),
            limits: SessionLimits {
                ttl: Duration::from_secs(self.session_ttl_secs),
                max_cache_bytes: self.max_cache_bytes,
                max_sessions: self.max_sessions,
            },
            defaults: InferOptions {
                sampler: self.sampler,
                reuse,
                seed: None,
                noise: None,
                rtc: None,
                warm: WarmStart {
                    start_time: self.warm_start_time,
                    executed: self.warm_executed,
                },
            },
            rtc_max_guidance: self.rtc_max_guidance,
            rtc_guidance: self.rtc_guidance,
            max_queued_image_bytes: self.max_queued_image_bytes,
        })
    }

    /// The state every transport shares, for `engine`.
    pub fn app_state(&self, engine: Arc<Engine>) -> anyhow::Result<AppState> {
        let mapping = MappingOptions {
            layout: self.openpi_layout,
            cameras: self.openpi_cameras.clone(),
            state: self.openpi_state.clone(),
            action_dim: self.openpi_action_dim,
        };
        let model_metadata = engine.backend().metadata();
        let openpi = OpenpiMapping::new(&mapping, &model_metadata).map_err(anyhow::Error::msg)?;
        Ok(AppState {
            engine,
            openpi: Arc::new(openpi),
            api_key: self
                .api_key
                .as_deref()
                .filter(|k| !k.is_empty())
                .map(Arc::from),
            max_request_bytes: self.max_request_bytes,
            metrics: Metrics::new(),
            decode: DecodePool::new(match self.decode_threads {
                0 => std::thread::available_parallelism().map_or(2, |n| n.get()),
                n => n,
            }),
            max_decoded_bytes: self.max_decoded_bytes,
            ws_queue_wait: Duration::from_millis(self.ws_queue_wait_ms),
            lerobot: self
                .lerobot
                .options(&model_metadata, self.body_read_timeout_secs),
        })
    }

    /// The connection limits of each listener, as given.
    pub fn connection_limits(&self) -> ConnLimits {
        ConnLimits {
            header_read_timeout: self.header_read_timeout_secs,
            idle_timeout: self.idle_timeout_secs,
            body_read_timeout: self.body_read_timeout_secs,
            max_body_bytes: self.max_request_bytes,
            max_connections: self.max_connections as usize,
        }
    }

    /// Loads the model and starts the engine.
    pub fn engine(&self) -> anyhow::Result<Arc<Engine>> {
        let policy = self.model.load(&self.adaptor)?;
        tracing::info!(model = %self.model.name, weights = policy.weights_source(), adaptor = policy.adaptor().is_some(), two_step_mid_time = %policy.two_step_mid().time(), "model loaded");
        Ok(Arc::new(Engine::new(
            Arc::new(policy),
            self.engine_config()?,
        )?))
    }
}
