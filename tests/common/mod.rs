//! A server started in-process on ephemeral loopback ports with the `tiny` model, shared
//! by the transport tests.
#![allow(dead_code)]

pub mod model;
pub mod openpi;
pub mod pickle;

use vla_serve::transport::grpc::pb;

/// A JSON Act body's `images` for the tiny model: both its 32 x 32 cameras showing `rgb8`.
pub fn tiny_images_json(rgb8: &[u8]) -> serde_json::Value {
    use base64::Engine as _;
    let data = base64::engine::general_purpose::STANDARD.encode(rgb8);
    serde_json::json!({
        "base_0_rgb": {"height": 32, "width": 32, "data": data},
        "left_wrist_0_rgb": {"height": 32, "width": 32, "data": data},
    })
}

/// An HTTP client that returns 4xx / 5xx answers instead of failing on them.
pub fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into()
}

/// POSTs a JSON `body`: the status and the answer's text.
pub fn post_text(url: &str, body: &str) -> (u16, String) {
    let mut r = agent()
        .post(url)
        .header("content-type", "application/json")
        .send(body)
        .unwrap();
    let status = r.status().as_u16();
    (status, r.body_mut().read_to_string().unwrap())
}

/// A gRPC Act for `session`: one 32 x 32 camera, a fixed picture, seed 1.
pub fn grpc_act(session: &str, sampler: Option<pb::SamplerOverride>) -> pb::ActRequest {
    let img = pb::Image {
        height: 32,
        width: 32,
        encoding: pb::ImageEncoding::Rgb8 as i32,
        data: (0..32 * 32 * 3).map(|i| (i % 251) as u8).collect(),
    };
    pb::ActRequest {
        session_id: session.into(),
        observation: Some(pb::Observation {
            images: [("base_0_rgb".to_string(), img)].into_iter().collect(),
            state: vec![0.5],
            prompt: "wipe the table".into(),
        }),
        sampler,
        seed: Some(1),
        reuse: None,
        llm_reuse: None,
        rtc: None,
        noise: vec![],
        executed: None,
    }
}

/// A memory figure of process `pid` (`self` for this one) from Linux's
/// /proc/PID/status, e.g. `VmRSS` or `VmHWM` (the peak), in bytes.
pub fn proc_memory(pid: &str, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or_else(|| panic!("no {field} in /proc/{pid}/status"));
    kb * 1024
}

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
        let tls = args.tls.load().unwrap();
        let done = rt.spawn(async move {
            serve::serve(app, http_l, grpc_l, drain, limits, tls, async {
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

/// Polls `what` until it holds, for at most 20 s.
pub fn wait_for(what: &str, cond: impl Fn() -> bool) {
    let until = std::time::Instant::now() + std::time::Duration::from_secs(20);
    while !cond() {
        assert!(
            std::time::Instant::now() < until,
            "timed out waiting for {what}"
        );
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}
