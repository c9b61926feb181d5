//! The multi-session load tester behind `vla-load`: N sessions, each open loop at a
//! target control rate or closed loop, for a duration or a request count.

mod chart;
mod frames;
mod markdown;
mod report;
mod robot;

pub use chart::write_svg;
pub use frames::{load_dir, FrameSource, Frames};
pub use report::{Report, Sample, ServerSide};

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::{Client, ClientConfig, ClientError, Image, Observation, Sampler};

#[derive(Debug, Clone)]
pub struct LoadConfig {
    /// `http://HOST:PORT` of the server's gRPC port.
    pub endpoint: String,
    pub api_key: Option<String>,
    /// PEM certificates an `https://` endpoint must chain to (`ClientConfig::tls_ca`).
    pub tls_ca: Option<Vec<u8>>,
    pub sessions: usize,
    /// Open loop at this many requests per second per session; closed loop when None.
    pub rate_hz: Option<f64>,
    /// Stop after this long...
    pub duration: Option<Duration>,
    /// ...or after this many requests per session (whichever comes first).
    pub requests: Option<u64>,
    /// One gRPC connection shared by all sessions instead of one each.
    pub shared_channel: bool,
    /// Use the `StreamAct` control loop instead of unary Act.
    pub stream: bool,
    pub frames: FrameSource,
    /// Cameras to send; empty takes the model's from its metadata.
    pub cameras: Vec<String>,
    /// Send JPEG at this quality instead of raw RGB8.
    pub jpeg_quality: Option<u8>,
    pub prompt: String,
    pub sampler: Option<Sampler>,
    pub progress: bool,
    /// Session ids are `{prefix}-{index}`; default `load-{pid}`.
    pub session_prefix: Option<String>,
    /// Robot mode: each session executes its chunk at this many actions per second
    /// while the next request is in flight, and asks for real-time chunking.
    pub execute_hz: Option<f64>,
    /// Robot mode: the next request goes out after this many actions of the current
    /// chunk (default half the horizon).
    pub replan_every: Option<usize>,
    /// Robot mode: the server pulls each new chunk toward the one executing (off: it
    /// only reports the boundary jump).
    pub rtc_guidance: bool,
}

impl LoadConfig {
    pub fn new(endpoint: impl Into<String>) -> LoadConfig {
        LoadConfig {
            endpoint: endpoint.into(),
            api_key: None,
            tls_ca: None,
            sessions: 4,
            rate_hz: None,
            duration: Some(Duration::from_secs(10)),
            requests: None,
            shared_channel: false,
            stream: false,
            frames: FrameSource::Synthetic {
                change_fraction: 0.3,
                seed: 0,
            },
            cameras: Vec::new(),
            jpeg_quality: None,
            prompt: "pick up the cube".into(),
            sampler: None,
            progress: false,
            session_prefix: None,
            execute_hz: None,
            replan_every: None,
            rtc_guidance: true,
        }
    }
}

/// What one session's task needs.
pub(crate) struct SessionJob {
    index: usize,
    client: Client,
    frames: Frames,
    cameras: Vec<String>,
    state_dim: usize,
    image_size: u32,
    start: Instant,
    until: Option<Instant>,
    bar: Option<indicatif::ProgressBar>,
}

/// Runs the load and returns every request's record.
pub async fn run(cfg: &LoadConfig) -> anyhow::Result<Report> {
    anyhow::ensure!(cfg.sessions > 0, "--sessions must be at least 1");
    anyhow::ensure!(
        cfg.duration.is_some() || cfg.requests.is_some(),
        "give a duration or a request count"
    );
    if let Some(r) = cfg.rate_hz {
        anyhow::ensure!(r > 0.0 && r.is_finite(), "--rate-hz must be positive");
    }
    if let Some(r) = cfg.execute_hz {
        anyhow::ensure!(r > 0.0 && r.is_finite(), "--execute-hz must be positive");
        anyhow::ensure!(
            cfg.rate_hz.is_none() && !cfg.stream,
            "--execute-hz paces the requests itself: drop --rate-hz and --stream"
        );
    }
    let client_cfg = |cfg: &LoadConfig| {
        let mut c = ClientConfig::new(cfg.endpoint.clone());
        c.api_key = cfg.api_key.clone();
        c.tls_ca = cfg.tls_ca.clone();
        c
    };
    let shared = Client::connect(client_cfg(cfg)).await?;
    let meta = shared.metadata().await?;
    let cameras = if cfg.cameras.is_empty() {
        meta.cameras.clone()
    } else {
        cfg.cameras.clone()
    };
    let files = match &cfg.frames {
        FrameSource::Dir(dir) => Some(Arc::new(load_dir(dir, meta.image_size)?)),
        FrameSource::Synthetic { .. } => None,
    };
    let bars = cfg.progress.then(indicatif::MultiProgress::new);
    let start = Instant::now();
    let until = cfg.duration.map(|d| start + d);
    let mut tasks = Vec::new();
    for index in 0..cfg.sessions {
        let client = if cfg.shared_channel {
            shared.clone()
        } else {
            Client::connect(client_cfg(cfg)).await?
        };
        let frames = match (&cfg.frames, &files) {
            (_, Some(files)) => Frames::files(files.clone(), cameras.len(), index * 7),
            (
                FrameSource::Synthetic {
                    change_fraction,
                    seed,
                },
                None,
            ) => Frames::synthetic(
                meta.image_size as usize,
                cameras.len(),
                *change_fraction,
                seed.wrapping_add(index as u64),
            ),
            (FrameSource::Dir(_), None) => unreachable!("directory frames are loaded above"),
        };
        let bar = bars.as_ref().map(|m| {
            let total = cfg.requests.unwrap_or(0);
            let bar = m.add(if total > 0 {
                indicatif::ProgressBar::new(total)
            } else {
                indicatif::ProgressBar::new_spinner()
            });
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "session {prefix:>3} {bar:30} {pos:>6} req  {msg}",
                )
                .expect("a valid template"),
            );
            bar.set_prefix(index.to_string());
            bar
        });
        let job = SessionJob {
            index,
            client,
            frames,
            cameras: cameras.clone(),
            state_dim: meta.state_dim as usize,
            image_size: meta.image_size,
            start,
            until,
            bar,
        };
        tasks.push(match cfg.execute_hz {
            Some(hz) => tokio::spawn(robot::robot_loop(job, cfg.clone(), hz)),
            None => tokio::spawn(session_loop(job, cfg.clone())),
        });
    }
    let mut samples = Vec::new();
    let mut missed = vec![0u64; cfg.sessions];
    for t in tasks {
        let (index, s, m) = t.await?;
        missed[index] = m;
        samples.extend(s);
    }
    Ok(Report::new(cfg, &meta, start.elapsed(), samples, missed))
}

pub(crate) fn observation(
    job: &mut SessionJob,
    cfg: &LoadConfig,
    step: u64,
) -> Result<Observation, ClientError> {
    let images = job.frames.next_frame();
    let size = job.image_size;
    let mut obs = Observation::new(cfg.prompt.clone());
    for (camera, img) in job.cameras.iter().zip(images) {
        let image = match cfg.jpeg_quality {
            Some(q) => Image::jpeg_from_rgb8(size, size, &img, q)?,
            None => Image::rgb8(size, size, &img),
        };
        obs = obs.image(camera.clone(), image);
    }
    // A slowly varying state, as a robot's joints would be.
    let state: Vec<f32> = (0..job.state_dim)
        .map(|i| ((step as f32) * 0.05 + i as f32).sin() * 0.5)
        .collect();
    obs = obs.state(&state);
    if let Some(s) = cfg.sampler {
        obs = obs.sampler(s);
    }
    Ok(obs)
}

/// Session `index`'s id: `{prefix}-{index}`, the prefix `load-{pid}` by default.
fn session_id(cfg: &LoadConfig, index: usize) -> String {
    let prefix = cfg
        .session_prefix
        .clone()
        .unwrap_or_else(|| format!("load-{}", std::process::id()));
    format!("{prefix}-{index}")
}

/// One session's requests: (session index, samples, missed deadlines).
async fn session_loop(mut job: SessionJob, cfg: LoadConfig) -> (usize, Vec<Sample>, u64) {
    let period = cfg.rate_hz.map(|r| Duration::from_secs_f64(1.0 / r));
    let mut samples = Vec::new();
    let mut missed = 0u64;
    let mut control = None;
    let mut session_id = session_id(&cfg, job.index);
    let mut next_tick = Instant::now();
    let mut step = 0u64;
    loop {
        if cfg.requests.is_some_and(|n| step >= n) || job.until.is_some_and(|u| Instant::now() >= u)
        {
            break;
        }
        if period.is_some() && next_tick > Instant::now() {
            tokio::time::sleep_until(next_tick.into()).await;
        }
        let sent = Instant::now();
        let result = match observation(&mut job, &cfg, step) {
            Err(e) => Err(e),
            Ok(obs) if cfg.stream => {
                if control.is_none() {
                    control = job.client.control_loop(Some(&session_id)).await.ok();
                }
                match control.as_mut() {
                    Some(c) => c.step(&obs).await,
                    None => Err(ClientError::Unavailable("cannot open the stream".into())),
                }
            }
            Ok(obs) => job.client.act(&session_id, &obs).await,
        };
        let latency = sent.elapsed();
        let sample = Sample::new(job.index, sent - job.start, latency, &result);
        if let Ok(r) = &result {
            session_id.clone_from(&r.session_id);
        }
        if let Some(bar) = &job.bar {
            bar.inc(1);
            bar.set_message(format!("{:.1} ms", latency.as_secs_f64() * 1e3));
        }
        samples.push(sample);
        step += 1;
        if let Some(p) = period {
            // Open loop: a chunk that arrives after the next control tick missed its
            // deadline. Ticks it overran are skipped, not sent late in a burst.
            if latency > p {
                missed += 1;
            }
            next_tick += p;
            let now = Instant::now();
            if now > next_tick {
                let behind = ((now - next_tick).as_secs_f64() / p.as_secs_f64()).ceil();
                next_tick += p.mul_f64(behind);
            }
        }
    }
    if let Some(bar) = &job.bar {
        bar.finish();
    }
    // Free the server's cache now rather than at its idle timeout.
    let _ = job.client.close_session(&session_id).await;
    (job.index, samples, missed)
}
