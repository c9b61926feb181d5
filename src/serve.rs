//! `vla-serve serve`: the long-running server.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use crate::engine::{Engine, EngineConfig, SessionLimits};
use crate::model::{
    policy::default_device, InferOptions, LoadOptions, Policy, ReuseConfig, ReuseMode, Sampler,
};
use crate::transport::http;

#[derive(clap::Args, Debug, Clone)]
pub struct ServeArgs {
    /// Preset name (tiny, small, pi0, pi05) or model directory.
    #[arg(long, env = "VLA_MODEL", default_value = "small")]
    pub model: String,
    #[arg(long, env = "VLA_TOKENIZER")]
    pub tokenizer: Option<PathBuf>,
    #[arg(long, env = "VLA_ADAPTER")]
    pub adapter: Option<PathBuf>,
    #[arg(long, env = "VLA_HTTP_ADDR", default_value = "0.0.0.0:8000")]
    pub http_addr: SocketAddr,
    /// Default sampler: `two-step`, `euler` or `euler-N`.
    #[arg(long, env = "VLA_SAMPLER", default_value = "two-step")]
    pub sampler: Sampler,
    /// Turns temporal token reuse off.
    #[arg(long, env = "VLA_NO_REUSE")]
    pub no_reuse: bool,
    #[arg(long, env = "VLA_REUSE_RHO", default_value_t = 0.4)]
    pub reuse_rho: f32,
    #[arg(long, env = "VLA_REUSE_MODE", default_value = "attention")]
    pub reuse_mode: ReuseMode,
    #[arg(long, env = "VLA_REFRESH_EVERY", default_value_t = 2)]
    pub refresh_every: u32,
    /// Idle sessions are dropped after this many seconds.
    #[arg(long, env = "VLA_SESSION_TTL_SECS", default_value_t = 300)]
    pub session_ttl_secs: u64,
    /// Cap on the bytes of all sessions' reuse caches (least recently used evicted).
    #[arg(long, env = "VLA_MAX_CACHE_BYTES", default_value_t = 2 << 30)]
    pub max_cache_bytes: usize,
    #[arg(long, env = "VLA_MAX_SESSIONS", default_value_t = 1024)]
    pub max_sessions: usize,
    /// Requests waiting for the model; more are answered 429 at once.
    #[arg(long, env = "VLA_QUEUE_DEPTH", default_value_t = 64)]
    pub queue_depth: usize,
    #[arg(long, env = "VLA_MAX_REQUEST_BYTES", default_value_t = 16 << 20)]
    pub max_request_bytes: usize,
    /// Requires `authorization: Bearer KEY` on every /v1 route (health and metrics stay open).
    #[arg(long, env = "VLA_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// On SIGTERM / ctrl-c, in-flight requests get this long to finish.
    #[arg(long, env = "VLA_DRAIN_SECS", default_value_t = 10)]
    pub drain_secs: u64,
}

impl ServeArgs {
    pub fn engine_config(&self) -> anyhow::Result<EngineConfig> {
        let reuse = (!self.no_reuse).then_some(ReuseConfig {
            rho: self.reuse_rho,
            mode: self.reuse_mode,
            refresh_every: self.refresh_every,
        });
        if let Some(r) = &reuse {
            r.validate().map_err(anyhow::Error::msg)?;
        }
        Ok(EngineConfig {
            queue_depth: self.queue_depth,
            workers: 1,
            limits: SessionLimits {
                ttl: Duration::from_secs(self.session_ttl_secs),
                max_cache_bytes: self.max_cache_bytes,
                max_sessions: self.max_sessions,
            },
            defaults: InferOptions {
                sampler: self.sampler,
                reuse,
                seed: None,
            },
        })
    }

    pub fn http_options(&self) -> http::HttpOptions {
        http::HttpOptions {
            max_request_bytes: self.max_request_bytes,
            api_key: self
                .api_key
                .as_deref()
                .filter(|k| !k.is_empty())
                .map(Arc::from),
        }
    }

    /// Loads the model and starts the engine.
    pub fn engine(&self) -> anyhow::Result<Arc<Engine>> {
        let load = LoadOptions {
            adapter: self.adapter.clone(),
            tokenizer: self.tokenizer.clone(),
            no_adapter: false,
        };
        let policy = Policy::load(&self.model, &load, &default_device()?)
            .with_context(|| format!("loading `{}`", self.model))?;
        tracing::info!(model = %self.model, weights = policy.weights_source(), adaptor = policy.adaptor().is_some(), "model loaded");
        Ok(Arc::new(Engine::new(
            Arc::new(policy),
            self.engine_config()?,
        )?))
    }
}

/// Drops idle sessions every few seconds.
pub fn spawn_sweeper(engine: Arc<Engine>) -> tokio::task::JoinHandle<()> {
    let period = (engine.sessions().limits().ttl / 4)
        .clamp(Duration::from_millis(100), Duration::from_secs(5));
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(period).await;
            engine.sessions().sweep_expired();
        }
    })
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("SIGTERM handler");
        tokio::select! { _ = ctrl_c => {}, _ = term.recv() => {} }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let engine = args.engine()?;
        spawn_sweeper(engine.clone());
        let listener = tokio::net::TcpListener::bind(args.http_addr)
            .await
            .with_context(|| format!("binding {}", args.http_addr))?;
        tracing::info!("HTTP on {}", listener.local_addr()?);
        let app = http::router(engine.clone(), args.http_options());
        let drain = Duration::from_secs(args.drain_secs);
        let stopping = engine.clone();
        axum::serve(listener, app)
            .with_graceful_shutdown(async move {
                shutdown_signal().await;
                tracing::info!("shutting down: draining in-flight requests");
                let drained = stopping.shutdown(drain).await;
                tracing::info!(drained, "engine stopped");
            })
            .await?;
        Ok(())
    })
}
