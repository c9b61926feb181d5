//! A server started in-process on ephemeral loopback ports with the `tiny` model, shared
//! by the transport tests.
#![allow(dead_code)]

pub mod openpi;

use clap::Parser;
use std::net::SocketAddr;
use std::sync::Arc;
use vla_serve::engine::Engine;
use vla_serve::serve::{self, ServeArgs};

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    serve: ServeArgs,
}

pub struct TestServer {
    pub http: SocketAddr,
    pub grpc: SocketAddr,
    pub engine: Arc<Engine>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    done: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
    rt: tokio::runtime::Runtime,
}

/// `serve` flags: the tiny model, ephemeral ports, a 200 kB request cap (the model, the
/// gRPC address and the cap unless `extra` sets them), then `extra`.
pub fn args(extra: &[&str]) -> ServeArgs {
    let mut argv = vec!["test", "--http-addr", "127.0.0.1:0"];
    if !extra.contains(&"--model") {
        argv.extend(["--model", "tiny"]);
    }
    if !extra.contains(&"--grpc-addr") {
        argv.extend(["--grpc-addr", "127.0.0.1:0"]);
    }
    if !extra.contains(&"--max-request-bytes") {
        argv.extend(["--max-request-bytes", "200000"]);
    }
    argv.extend_from_slice(extra);
    Cli::parse_from(argv).serve
}

/// A runtime for a test's clients, apart from the server's.
pub fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

impl TestServer {
    pub fn start(extra: &[&str]) -> TestServer {
        let args = args(extra);
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let engine = args.engine().unwrap();
        let app = args.app_state(engine.clone()).unwrap();
        let (http_l, grpc_l) = rt.block_on(serve::bind(&args)).unwrap();
        let (http, grpc) = (http_l.local_addr().unwrap(), grpc_l.local_addr().unwrap());
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let drain = std::time::Duration::from_secs(args.drain_secs);
        let limits = args.connection_limits();
        let done = rt.spawn(async move {
            serve::serve(app, http_l, grpc_l, drain, limits, async {
                let _ = stopped.await;
            })
            .await
        });
        TestServer {
            http,
            grpc,
            engine,
            stop: Some(stop),
            done: Some(done),
            rt,
        }
    }

    pub fn base(&self) -> String {
        format!("http://{}", self.http)
    }

    /// Starts the graceful shutdown (as SIGTERM does) without waiting for it.
    pub fn begin_shutdown(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }

    /// Waits for the server to finish shutting down.
    pub fn wait(&mut self) -> anyhow::Result<()> {
        self.begin_shutdown();
        match self.done.take() {
            Some(done) => self.rt.block_on(done)?,
            None => Ok(()),
        }
    }
}
