//! `vla-load`: many concurrent sessions against a vla-serve gRPC port.

use anyhow::Context;
use clap::Parser;
use std::path::PathBuf;
use std::time::Duration;
use vla_client::load::{self, FrameSource, LoadConfig};
use vla_client::Sampler;

#[derive(Parser, Debug)]
#[command(
    name = "vla-load",
    version,
    about = "Load-tests a vla-serve server with many sessions"
)]
struct Args {
    /// The server's gRPC address (`https://` for a server with `--tls-cert`).
    #[arg(long, env = "VLA_LOAD_ADDR", default_value = "http://127.0.0.1:50051")]
    addr: String,
    /// PEM certificate(s) an `https://` server's certificate must chain to (its own, when
    /// self-signed); without it, the system's roots.
    #[arg(long, env = "VLA_LOAD_TLS_CA", value_name = "FILE")]
    tls_ca: Option<PathBuf>,
    #[arg(long, env = "VLA_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Concurrent sessions (robots).
    #[arg(long, env = "VLA_LOAD_SESSIONS", default_value_t = 4)]
    sessions: usize,
    /// Open loop: requests per second per session (missed deadlines are reported).
    /// Without it each session sends its next request when the last returns.
    #[arg(long, env = "VLA_LOAD_RATE_HZ")]
    rate_hz: Option<f64>,
    /// Seconds to run (default 10 unless --requests is given).
    #[arg(long, env = "VLA_LOAD_DURATION_SECS")]
    duration_secs: Option<f64>,
    /// Requests per session.
    #[arg(long, env = "VLA_LOAD_REQUESTS")]
    requests: Option<u64>,
    /// All sessions share one gRPC connection (default: one each).
    #[arg(long, env = "VLA_LOAD_SHARED_CHANNEL")]
    shared_channel: bool,
    /// Drive each session over one StreamAct stream instead of unary Act calls.
    #[arg(long, env = "VLA_LOAD_STREAM")]
    stream: bool,
    /// Fraction of ViT patches that change between consecutive synthetic frames.
    #[arg(long, env = "VLA_LOAD_CHANGE_FRACTION", default_value_t = 0.3)]
    change_fraction: f32,
    #[arg(long, env = "VLA_LOAD_SEED", default_value_t = 0)]
    seed: u64,
    /// PNG / JPEG frames from this directory instead of synthetic ones.
    #[arg(long, env = "VLA_LOAD_FRAMES_DIR")]
    frames_dir: Option<PathBuf>,
    /// Cameras to send (comma-separated); default: the model's.
    #[arg(long, env = "VLA_LOAD_CAMERAS", value_delimiter = ',')]
    cameras: Vec<String>,
    /// Send JPEG at this quality instead of raw RGB8.
    #[arg(long, env = "VLA_LOAD_JPEG_QUALITY")]
    jpeg_quality: Option<u8>,
    #[arg(long, env = "VLA_LOAD_PROMPT", default_value = "pick up the cube")]
    prompt: String,
    /// Sampler override: `two-step`, `euler` or `euler-N`.
    #[arg(long, env = "VLA_LOAD_SAMPLER")]
    sampler: Option<Sampler>,
    /// Writes the full report (every request) as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Writes an SVG chart of latency over time and the per-stage breakdown.
    #[arg(long)]
    svg: Option<PathBuf>,
    /// Session ids are PREFIX-0, PREFIX-1, ... (default: load-PID).
    #[arg(long, env = "VLA_LOAD_SESSION_PREFIX")]
    session_prefix: Option<String>,
    /// Robot mode: each session executes its chunk at this many actions per second
    /// while its next request is in flight, and asks for real-time chunking; the report
    /// gives the boundary jump at the switches.
    #[arg(long, env = "VLA_LOAD_EXECUTE_HZ")]
    execute_hz: Option<f64>,
    /// Robot mode at 50 actions per second (a common arm control rate) unless
    /// --execute-hz gives another: the chunk executes while the next request is in flight.
    #[arg(long = "async", env = "VLA_LOAD_ASYNC")]
    async_robots: bool,
    /// Robot mode: ask for the next chunk after this many actions (default: half the
    /// horizon).
    #[arg(long, env = "VLA_LOAD_REPLAN_EVERY")]
    replan_every: Option<usize>,
    /// Robot mode: the server only measures the boundary jump, without pulling the new
    /// chunk toward the executing one (to compare with guidance on).
    #[arg(long, env = "VLA_LOAD_NO_RTC_GUIDANCE")]
    no_rtc_guidance: bool,
    /// No live progress bars.
    #[arg(long)]
    quiet: bool,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let mut cfg = LoadConfig::new(a.addr);
    cfg.api_key = a.api_key;
    if let Some(path) = &a.tls_ca {
        let pem = std::fs::read(path);
        cfg.tls_ca = Some(pem.with_context(|| format!("reading --tls-ca {}", path.display()))?);
    }
    cfg.sessions = a.sessions;
    cfg.rate_hz = a.rate_hz;
    cfg.requests = a.requests;
    cfg.duration = match (a.duration_secs, a.requests) {
        (Some(s), _) => Some(Duration::from_secs_f64(s)),
        (None, Some(_)) => None,
        (None, None) => Some(Duration::from_secs(10)),
    };
    cfg.shared_channel = a.shared_channel;
    cfg.stream = a.stream;
    cfg.frames = match a.frames_dir {
        Some(dir) => FrameSource::Dir(dir),
        None => FrameSource::Synthetic {
            change_fraction: a.change_fraction,
            seed: a.seed,
        },
    };
    cfg.cameras = a.cameras;
    cfg.jpeg_quality = a.jpeg_quality;
    cfg.prompt = a.prompt;
    cfg.sampler = a.sampler;
    cfg.progress = !a.quiet;
    cfg.session_prefix = a.session_prefix;
    cfg.execute_hz = robot_rate(a.execute_hz, a.async_robots);
    cfg.replan_every = a.replan_every;
    cfg.rtc_guidance = !a.no_rtc_guidance;
    let report = load::run(&cfg).await?;
    print!("{}", report.markdown());
    if let Some(path) = a.json {
        std::fs::write(&path, serde_json::to_vec_pretty(&report)?)?;
    }
    if let Some(path) = a.svg {
        load::write_svg(&report, &path)?;
    }
    Ok(())
}

/// The robot mode's control rate: --execute-hz, else 50 Hz with --async, else off.
fn robot_rate(execute_hz: Option<f64>, async_robots: bool) -> Option<f64> {
    match (execute_hz, async_robots) {
        (None, true) => Some(50.0),
        (hz, _) => hz,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn async_is_robot_mode_at_50_hz_unless_a_rate_is_given() {
        let parse = |argv: &[&str]| {
            let a = Args::parse_from([&["vla-load"], argv].concat());
            robot_rate(a.execute_hz, a.async_robots)
        };
        assert_eq!(parse(&[]), None);
        assert_eq!(parse(&["--async"]), Some(50.0));
        assert_eq!(parse(&["--async", "--execute-hz", "20"]), Some(20.0));
        assert_eq!(parse(&["--execute-hz", "15"]), Some(15.0));
    }
}
