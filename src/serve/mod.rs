//! `vla-serve serve`: the long-running server.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use crate::engine::Engine;
use crate::transport::listener::{self, ConnLimits, Tls};
// The open-file limit and the cap that fits it, as the server sets them at start.
pub use crate::transport::listener::{fit_open_files, raise_open_file_limit};
use crate::transport::{grpc, http, AppState};

mod args;
pub use args::ServeArgs;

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

/// Resolves on SIGTERM or ctrl-c. The handlers are installed here, before the server
/// announces its addresses, so a signal sent right after that is never lost.
fn shutdown_signal() -> anyhow::Result<impl std::future::Future<Output = ()> + Send + 'static> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;
        let mut int = signal(SignalKind::interrupt()).context("installing the SIGINT handler")?;
        Ok(async move {
            tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
        })
    }
    #[cfg(not(unix))]
    Ok(async {
        let _ = tokio::signal::ctrl_c().await;
    })
}

/// Serves HTTP (with the openpi websocket) and gRPC on the given listeners, each under
/// `limits` and over `tls` if given, until `shutdown` resolves; then readiness and gRPC
/// health go false, in-flight requests get `drain` to finish, open streams and websockets
/// close, and the future returns.
pub async fn serve(
    app: AppState,
    http_listener: tokio::net::TcpListener,
    grpc_listener: tokio::net::TcpListener,
    drain: Duration,
    limits: ConnLimits,
    tls: Option<Tls>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let engine = app.engine.clone();
    let sweeper = spawn_sweeper(engine.clone());
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_service_status("", tonic_health::ServingStatus::Serving)
        .await;
    for name in [
        grpc::SERVICE_NAME,
        crate::transport::grpc::lerobot::SERVICE_NAME,
    ] {
        health
            .set_service_status(name, tonic_health::ServingStatus::Serving)
            .await;
    }
    let http_app = http::router(app.clone());
    let grpc_app = grpc::router(app, health_service);
    // Both servers stop accepting once the engine has drained.
    let (done_tx, done_rx) = tokio::sync::watch::channel(false);
    let stopped = move || {
        let mut rx = done_rx.clone();
        async move {
            let _ = rx.wait_for(|d| *d).await;
        }
    };
    let serve_on = |l, app| tokio::spawn(listener::serve(l, app, limits, tls.clone(), stopped()));
    let (http_task, grpc_task) = (
        serve_on(http_listener, http_app),
        serve_on(grpc_listener, grpc_app),
    );
    shutdown.await;
    tracing::info!("shutting down: draining in-flight requests");
    for name in [
        "",
        grpc::SERVICE_NAME,
        crate::transport::grpc::lerobot::SERVICE_NAME,
    ] {
        health
            .set_service_status(name, tonic_health::ServingStatus::NotServing)
            .await;
    }
    // The whole shutdown fits in `drain`: the engine gets most of it, and the last part
    // (a quarter, at most a second) is for writing the answers of requests it could not
    // finish (503 / UNAVAILABLE) and closing connections.
    let grace = (drain / 4).min(Duration::from_secs(1));
    let drained = engine.shutdown(drain - grace).await;
    sweeper.abort();
    tracing::info!(drained, "engine stopped");
    let _ = done_tx.send(true);
    // Connections still open after that (idle keep-alives, a client that never reads)
    // do not hold the process: the servers are dropped when the grace runs out.
    let _ = tokio::time::timeout(grace, async {
        let _ = http_task.await;
        let _ = grpc_task.await;
    })
    .await;
    Ok(())
}

/// Binds both addresses.
pub async fn bind(
    args: &ServeArgs,
) -> anyhow::Result<(tokio::net::TcpListener, tokio::net::TcpListener)> {
    let http_listener = tokio::net::TcpListener::bind(args.http_addr)
        .await
        .with_context(|| format!("binding the HTTP address {}", args.http_addr))?;
    let grpc_listener = tokio::net::TcpListener::bind(args.grpc_addr)
        .await
        .with_context(|| format!("binding the gRPC address {}", args.grpc_addr))?;
    Ok((http_listener, grpc_listener))
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let served = rt.block_on(async move {
        let open_files = raise_open_file_limit();
        let limits = fit_open_files(args.connection_limits(), open_files);
        // Before the model loads: a bad certificate is refused at once.
        let tls = args.tls.load()?;
        let engine = args.engine()?;
        let app = args.app_state(engine)?;
        let shutdown = shutdown_signal()?;
        let (http_listener, grpc_listener) = bind(&args).await?;
        for (name, l, serves) in [
            ("HTTP", &http_listener, "/v1 and the openpi websocket"),
            ("gRPC", &grpc_listener, "the policy and LeRobot services"),
        ] {
            listener::warn_if_open(name, l.local_addr()?, app.api_key.is_some(), serves);
        }
        // Tests and scripts read these two lines to find ephemeral ports (after the
        // warnings, so all of those are in by then).
        tracing::info!("HTTP listening on {}", http_listener.local_addr()?);
        tracing::info!("gRPC listening on {}", grpc_listener.local_addr()?);
        let drain = Duration::from_secs(args.drain_secs);
        serve(
            app,
            http_listener,
            grpc_listener,
            drain,
            limits,
            tls,
            shutdown,
        )
        .await
    });
    // Whatever is still running (a connection's task, a decode) does not hold the exit.
    rt.shutdown_timeout(Duration::from_millis(100));
    served
}

#[cfg(test)]
mod tests;
