//! The load test's records and their summary: FPS, client latency percentiles, the
//! server's per-stage means, full / reuse chunk counts, errors by kind.

use serde::Serialize;
use std::collections::BTreeMap;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use super::LoadConfig;
use crate::{ActResult, ClientError, Metadata};

/// What the server reported for a successful request.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ServerSide {
    /// The session's chunk index on the server (0: a cold start).
    pub chunk_index: u64,
    pub queue_ms: f64,
    pub decode_ms: f64,
    pub vit_ms: f64,
    pub llm_ms: f64,
    pub action_ms: f64,
    pub total_ms: f64,
    pub reuse: bool,
    pub tokens_recomputed: u32,
    pub tokens_total: u32,
    /// Requests of different sessions the server ran as one pass with this one.
    pub batch_size: u32,
    /// How long the server held that batch open for more requests.
    pub batch_wait_ms: f64,
}

/// What real-time chunking did for one chunk, as the server reported it.
#[derive(Debug, Clone, Serialize)]
pub struct RtcSide {
    /// `guided`, `measured` (guidance off) or `cold`.
    pub status: String,
    pub executed: u32,
    pub delay: u32,
    /// L2 (robot units) between the action the robot was on and the new chunk's.
    pub boundary_jump: Option<f32>,
}

/// One request as the client saw it.
#[derive(Debug, Clone, Serialize)]
pub struct Sample {
    pub session: usize,
    /// Seconds from the start of the run to sending.
    pub sent_s: f64,
    /// Latency measured at the client.
    pub latency_ms: f64,
    pub server: Option<ServerSide>,
    pub error: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rtc: Option<RtcSide>,
}

impl Sample {
    pub fn new(
        session: usize,
        sent: Duration,
        latency: Duration,
        result: &Result<ActResult, ClientError>,
    ) -> Sample {
        let (server, error) = match result {
            Ok(r) => {
                let t = &r.timings;
                let side = ServerSide {
                    chunk_index: r.chunk_index,
                    queue_ms: t.queue_ms,
                    decode_ms: t.decode_ms,
                    vit_ms: t.vit_ms,
                    llm_ms: t.llm_ms,
                    action_ms: t.action_ms,
                    total_ms: t.total_ms,
                    reuse: r.is_reuse(),
                    tokens_recomputed: r.reuse.tokens_recomputed,
                    tokens_total: r.reuse.tokens_total,
                    batch_size: r.batch.size,
                    batch_wait_ms: r.batch.wait_ms,
                };
                (Some(side), None)
            }
            Err(e) => (None, Some(e.kind())),
        };
        let rtc = result
            .as_ref()
            .ok()
            .and_then(|r| r.rtc.as_ref())
            .map(|f| RtcSide {
                status: f.status.clone(),
                executed: f.executed,
                delay: f.delay,
                boundary_jump: f.boundary_jump,
            });
        Sample {
            session,
            sent_s: sent.as_secs_f64(),
            latency_ms: latency.as_secs_f64() * 1e3,
            server,
            error,
            rtc,
        }
    }
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p95: f64,
    pub p99: f64,
    pub max: f64,
}

/// Nearest-rank percentiles of `values` (sorted here).
fn percentiles(values: &mut [f64]) -> Percentiles {
    if values.is_empty() {
        return Percentiles::default();
    }
    values.sort_by(f64::total_cmp);
    let at =
        |q: f64| values[((q * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1];
    Percentiles {
        p50: at(0.5),
        p90: at(0.9),
        p95: at(0.95),
        p99: at(0.99),
        max: values[values.len() - 1],
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SessionSummary {
    pub session: usize,
    pub requests: usize,
    pub ok: usize,
    pub fps: f64,
    pub missed_deadlines: u64,
}

/// How the sessions pace their requests, and so what a missed deadline means.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Pacing {
    /// The next request goes out when the last returns: there is no deadline.
    Closed,
    /// One request per tick at `hz`: a chunk later than the next tick misses it.
    Open { hz: f64 },
    /// Robots executing at `hz`: a robot that runs out of actions before the next
    /// chunk arrives misses it (how long that takes varies with the chunk).
    Robot { hz: f64 },
}

impl Pacing {
    /// The latency past which a chunk misses its deadline, where one latency does.
    pub fn deadline_ms(&self) -> Option<f64> {
        match self {
            Pacing::Open { hz } => Some(1e3 / hz),
            Pacing::Closed | Pacing::Robot { .. } => None,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub model: String,
    pub sessions: usize,
    /// The pacing in words: closed loop, open loop at a rate, or robot mode.
    pub mode: String,
    pub pacing: Pacing,
    /// When the run started, UTC (`YYYY-MM-DD HH:MM:SS UTC`).
    pub started_utc: String,
    pub transport: &'static str,
    pub wall_s: f64,
    pub requests: usize,
    pub ok: usize,
    /// Successful chunks per second, all sessions together.
    pub total_fps: f64,
    pub latency_ms: Percentiles,
    /// Means over successful requests of the server's stage timings.
    pub server_mean_ms: BTreeMap<&'static str, f64>,
    /// Mean over successful requests of the size of the batch each ran in (1: every
    /// request ran alone).
    pub mean_batch_size: f64,
    pub full_chunks: usize,
    pub reuse_chunks: usize,
    /// Tokens recomputed over tokens total, over reuse chunks.
    pub reuse_token_ratio: f64,
    pub errors: BTreeMap<&'static str, usize>,
    /// Open loop: chunks that arrived after their tick. Robot mode: times a robot ran
    /// out of actions before its next chunk arrived. Closed loop: always 0 (no deadline).
    pub missed_deadlines: u64,
    /// Robot mode with real-time chunking: the boundary jump's percentiles by status
    /// (`guided`, `measured`).
    pub boundary_jump: BTreeMap<String, Percentiles>,
    pub per_session: Vec<SessionSummary>,
    pub samples: Vec<Sample>,
}

impl Report {
    pub fn new(
        cfg: &LoadConfig,
        meta: &Metadata,
        wall: Duration,
        mut samples: Vec<Sample>,
        missed: Vec<u64>,
    ) -> Report {
        samples.sort_by(|a, b| a.sent_s.total_cmp(&b.sent_s));
        let wall_s = wall.as_secs_f64().max(1e-9);
        let ok: Vec<&ServerSide> = samples.iter().filter_map(|s| s.server.as_ref()).collect();
        let mean = |f: fn(&ServerSide) -> f64| {
            if ok.is_empty() {
                0.0
            } else {
                ok.iter().map(|s| f(s)).sum::<f64>() / ok.len() as f64
            }
        };
        let server_mean_ms = BTreeMap::from([
            ("queue", mean(|s| s.queue_ms)),
            ("decode", mean(|s| s.decode_ms)),
            ("vit", mean(|s| s.vit_ms)),
            ("llm", mean(|s| s.llm_ms)),
            ("action", mean(|s| s.action_ms)),
            ("total", mean(|s| s.total_ms)),
            ("batch_wait", mean(|s| s.batch_wait_ms)),
        ]);
        let reuse: Vec<&&ServerSide> = ok.iter().filter(|s| s.reuse).collect();
        let (rec, tot) = reuse.iter().fold((0u64, 0u64), |(r, t), s| {
            (r + s.tokens_recomputed as u64, t + s.tokens_total as u64)
        });
        let mut errors = BTreeMap::new();
        for e in samples.iter().filter_map(|s| s.error) {
            *errors.entry(e).or_insert(0) += 1;
        }
        let mut latencies: Vec<f64> = samples
            .iter()
            .filter(|s| s.server.is_some())
            .map(|s| s.latency_ms)
            .collect();
        let mut jumps: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        for r in samples.iter().filter_map(|s| s.rtc.as_ref()) {
            if let Some(j) = r.boundary_jump {
                jumps.entry(r.status.clone()).or_default().push(j as f64);
            }
        }
        let boundary_jump = jumps
            .into_iter()
            .map(|(status, mut v)| (status, percentiles(&mut v)))
            .collect();
        let per_session = (0..cfg.sessions)
            .map(|i| {
                let mine = samples.iter().filter(|s| s.session == i);
                let requests = mine.clone().count();
                let ok = mine.filter(|s| s.server.is_some()).count();
                SessionSummary {
                    session: i,
                    requests,
                    ok,
                    fps: ok as f64 / wall_s,
                    missed_deadlines: missed.get(i).copied().unwrap_or(0),
                }
            })
            .collect();
        let pacing = match (cfg.execute_hz, cfg.rate_hz) {
            (Some(hz), _) => Pacing::Robot { hz },
            (None, Some(hz)) => Pacing::Open { hz },
            (None, None) => Pacing::Closed,
        };
        Report {
            model: meta.model.clone(),
            sessions: cfg.sessions,
            mode: match pacing {
                Pacing::Robot { hz } => format!(
                    "robots executing at {hz} Hz, real-time chunking guidance {}",
                    if cfg.rtc_guidance { "on" } else { "off" }
                ),
                Pacing::Open { hz } => format!("open loop at {hz} Hz"),
                Pacing::Closed => "closed loop".into(),
            },
            pacing,
            started_utc: utc(SystemTime::now().checked_sub(wall).unwrap_or(UNIX_EPOCH)),
            transport: if cfg.stream { "StreamAct" } else { "Act" },
            wall_s,
            requests: samples.len(),
            ok: ok.len(),
            total_fps: ok.len() as f64 / wall_s,
            latency_ms: percentiles(&mut latencies),
            server_mean_ms,
            mean_batch_size: mean(|s| f64::from(s.batch_size)),
            full_chunks: ok.iter().filter(|s| !s.reuse).count(),
            reuse_chunks: reuse.len(),
            reuse_token_ratio: if tot == 0 {
                0.0
            } else {
                rec as f64 / tot as f64
            },
            errors,
            missed_deadlines: missed.iter().sum(),
            boundary_jump,
            per_session,
            samples,
        }
    }
}

/// `t` as `YYYY-MM-DD HH:MM:SS UTC` (the proleptic Gregorian calendar, from the days
/// since 1970).
pub fn utc(t: SystemTime) -> String {
    let secs = t.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    // Howard Hinnant's days-to-civil conversion.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02} UTC",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let mut v: Vec<f64> = (1..=100).map(f64::from).collect();
        let p = percentiles(&mut v);
        assert_eq!((p.p50, p.p90, p.p99, p.max), (50.0, 90.0, 99.0, 100.0));
        let mut one = vec![7.0];
        assert_eq!(percentiles(&mut one).p99, 7.0);
        assert_eq!(percentiles(&mut []).max, 0.0);
    }

    fn report(rate_hz: Option<f64>, execute_hz: Option<f64>, missed: u64) -> Report {
        let mut cfg = LoadConfig::new("http://127.0.0.1:1");
        cfg.sessions = 1;
        cfg.rate_hz = rate_hz;
        cfg.execute_hz = execute_hz;
        let sample = Sample {
            session: 0,
            sent_s: 0.0,
            latency_ms: 120.0,
            server: None,
            error: Some("unavailable"),
            rtc: None,
        };
        Report::new(
            &cfg,
            &Metadata::default(),
            Duration::from_secs(1),
            vec![sample],
            vec![missed],
        )
    }

    #[test]
    fn a_deadline_is_reported_only_where_there_is_one() {
        let closed = report(None, None, 0);
        assert_eq!(closed.pacing, Pacing::Closed);
        assert_eq!(closed.pacing.deadline_ms(), None);
        let md = closed.markdown();
        assert!(
            md.contains("| missed deadlines | no deadline (closed loop) |"),
            "{md}"
        );
        assert!(md.contains("| 0 | 1 | 0 | 0.00 | – |"), "{md}");
        assert!(!md.contains("missed deadlines | 0"), "{md}");

        let open = report(Some(20.0), None, 1);
        assert_eq!(open.pacing.deadline_ms(), Some(50.0));
        let md = open.markdown();
        assert!(
            md.contains("| missed deadlines (chunk later than the 50 ms tick at 20 Hz) | 1 |"),
            "{md}"
        );
        assert!(md.contains("| 0 | 1 | 0 | 0.00 | 1 |"), "{md}");

        let robot = report(None, Some(50.0), 2);
        assert_eq!(robot.pacing.deadline_ms(), None);
        assert!(robot
            .markdown()
            .contains("| missed deadlines (robot ran out of actions) | 2 |"));
    }

    #[test]
    fn utc_dates() {
        let at = |s: u64| utc(UNIX_EPOCH + Duration::from_secs(s));
        assert_eq!(at(0), "1970-01-01 00:00:00 UTC");
        assert_eq!(at(951_782_400), "2000-02-29 00:00:00 UTC");
        assert_eq!(at(1_767_225_599), "2025-12-31 23:59:59 UTC");
        assert_eq!(at(4_107_542_400), "2100-03-01 00:00:00 UTC");
    }
}
