//! The load test's records and their summary: FPS, client latency percentiles, the
//! server's per-stage means, full / reuse chunk counts, errors by kind.

use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Duration;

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

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub model: String,
    pub sessions: usize,
    /// `closed` or the open-loop rate per session.
    pub mode: String,
    pub transport: &'static str,
    pub wall_s: f64,
    pub requests: usize,
    pub ok: usize,
    /// Successful chunks per second, all sessions together.
    pub total_fps: f64,
    pub latency_ms: Percentiles,
    /// Means over successful requests of the server's stage timings.
    pub server_mean_ms: BTreeMap<&'static str, f64>,
    pub full_chunks: usize,
    pub reuse_chunks: usize,
    /// Tokens recomputed over tokens total, over reuse chunks.
    pub reuse_token_ratio: f64,
    pub errors: BTreeMap<&'static str, usize>,
    /// Open loop: chunks that arrived after their tick. Robot mode: times a robot ran
    /// out of actions before its next chunk arrived.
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
        Report {
            model: meta.model.clone(),
            sessions: cfg.sessions,
            mode: match (cfg.execute_hz, cfg.rate_hz) {
                (Some(hz), _) => format!(
                    "robots executing at {hz} Hz, real-time chunking guidance {}",
                    if cfg.rtc_guidance { "on" } else { "off" }
                ),
                (None, Some(r)) => format!("open loop at {r} Hz"),
                (None, None) => "closed loop".into(),
            },
            transport: if cfg.stream { "StreamAct" } else { "Act" },
            wall_s,
            requests: samples.len(),
            ok: ok.len(),
            total_fps: ok.len() as f64 / wall_s,
            latency_ms: percentiles(&mut latencies),
            server_mean_ms,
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

    pub fn markdown(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let l = &self.latency_ms;
        let _ = writeln!(
            s,
            "## vla-load: {} sessions, {}, {} on `{}`, {:.1} s\n",
            self.sessions, self.mode, self.transport, self.model, self.wall_s
        );
        let _ = writeln!(s, "| metric | value |\n|---|---|");
        let _ = writeln!(s, "| requests (ok) | {} ({}) |", self.requests, self.ok);
        let _ = writeln!(s, "| total FPS | {:.2} |", self.total_fps);
        let _ = writeln!(
            s,
            "| client latency p50 / p90 / p99 / max | {:.1} / {:.1} / {:.1} / {:.1} ms |",
            l.p50, l.p90, l.p99, l.max
        );
        let _ = writeln!(
            s,
            "| chunks full / reuse | {} / {} (reuse chunks recompute {:.0} % of tokens) |",
            self.full_chunks,
            self.reuse_chunks,
            self.reuse_token_ratio * 100.0
        );
        let _ = writeln!(s, "| missed deadlines | {} |", self.missed_deadlines);
        for (status, j) in &self.boundary_jump {
            let _ = writeln!(
                s,
                "| boundary jump ({status}) p50 / p99 / max | {:.4} / {:.4} / {:.4} |",
                j.p50, j.p99, j.max
            );
        }
        let errors: Vec<String> = self
            .errors
            .iter()
            .map(|(k, v)| format!("{k}: {v}"))
            .collect();
        let errors = if errors.is_empty() {
            "none".to_string()
        } else {
            errors.join(", ")
        };
        let _ = writeln!(s, "| errors | {errors} |");
        let _ = writeln!(s, "\n| server stage | mean ms |\n|---|---|");
        for stage in ["queue", "decode", "vit", "llm", "action", "total"] {
            let _ = writeln!(s, "| {stage} | {:.2} |", self.server_mean_ms[stage]);
        }
        let _ = writeln!(
            s,
            "\n| session | requests | ok | FPS | missed |\n|---|---|---|---|---|"
        );
        for p in &self.per_session {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.2} | {} |",
                p.session, p.requests, p.ok, p.fps, p.missed_deadlines
            );
        }
        s
    }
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
}
