//! The rolling window behind `/v1/stats`: the last minute of requests in per-second
//! buckets, fed by the same calls that count them for Prometheus, so the status page and
//! `/metrics` agree. Its memory is fixed when the server starts: a ring of
//! [`SPAN_SECS`] + 1 seconds (the one filling now and the last complete minute), each
//! with a fixed-size latency histogram per stage: 333 kB in all, whatever the traffic,
//! plus a copy of it while a snapshot is summarised.

use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};
use strum::VariantArray;

use super::histogram::Latency;
use super::{Transport, OUTCOMES};
use crate::transport::wire;

/// Seconds the window covers.
pub const SPAN_SECS: usize = 60;
const RING: usize = SPAN_SECS + 1;
/// The stages of an Act, in the order of [`ActSample::stages`].
pub const STAGES: [&str; 6] = ["queue", "decode", "vit", "llm", "action", "total"];

/// What one served Act contributes, computed once for Prometheus and the window alike.
#[derive(Debug, Clone, Copy)]
pub struct ActSample {
    /// In the order of [`STAGES`].
    pub stages: [Duration; 6],
    pub reuse_chunk: bool,
    /// ViT tokens recomputed, of their total.
    pub tokens: (usize, usize),
    /// Prefix-LLM tokens recomputed, of their total.
    pub prefix_tokens: (usize, usize),
    /// Requests in the batch the Act ran in (1: alone).
    pub batch_size: usize,
}

#[derive(Debug, Clone, Default)]
struct Second {
    /// The second since the window's start this slot holds, when `used`.
    at: u64,
    used: bool,
    /// Acts answered, by transport (`Transport::VARIANTS` order).
    served: [u32; Transport::VARIANTS.len()],
    /// Requests by outcome (`OUTCOMES` order), ok included.
    outcomes: [u32; 5],
    reuse_chunks: u32,
    /// ViT recomputed, ViT total, prefix recomputed, prefix total.
    tokens: [u64; 4],
    /// Batch sizes of the second's Acts, summed (a mean with `acts`).
    batch_sizes: u64,
    stages: [Latency; 6],
}

impl Second {
    fn acts(&self) -> u32 {
        self.served.iter().sum()
    }
}

/// Counts since the server started, the same numbers as the Prometheus counters.
#[derive(Debug, Clone, Default)]
struct Totals {
    requests: [[u64; 5]; Transport::VARIANTS.len()],
    full_chunks: u64,
    reuse_chunks: u64,
}

#[derive(Debug)]
struct Inner {
    ring: Box<[Second]>,
    totals: Totals,
}

#[derive(Debug)]
pub struct Window {
    start: Instant,
    inner: Mutex<Inner>,
}

fn transport_index(t: Transport) -> usize {
    Transport::VARIANTS
        .iter()
        .position(|&x| x == t)
        .unwrap_or(0)
}

fn outcome_index(outcome: &str) -> usize {
    OUTCOMES
        .iter()
        .position(|&o| o == outcome)
        .unwrap_or(OUTCOMES.len() - 1)
}

impl Inner {
    /// The slot of second `at`, cleared if it held an older second; None for a second
    /// the ring has already moved past (a caller that took its time before the lock).
    fn slot(&mut self, at: u64) -> Option<&mut Second> {
        let s = &mut self.ring[(at % RING as u64) as usize];
        if s.used && s.at > at {
            return None;
        }
        if !s.used || s.at != at {
            *s = Second {
                at,
                used: true,
                ..Second::default()
            };
        }
        Some(s)
    }
}

impl Window {
    pub fn new(start: Instant) -> Window {
        Window {
            start,
            inner: Mutex::new(Inner {
                ring: vec![Second::default(); RING].into_boxed_slice(),
                totals: Totals::default(),
            }),
        }
    }

    /// When the window (the server's metrics) started.
    pub fn start(&self) -> Instant {
        self.start
    }

    fn second_of(&self, now: Instant) -> u64 {
        now.saturating_duration_since(self.start).as_secs()
    }

    /// Counts a request's outcome (one of [`OUTCOMES`]).
    pub fn record_request(&self, now: Instant, transport: Transport, outcome: &str) {
        let (t, o) = (transport_index(transport), outcome_index(outcome));
        let mut inner = self.inner.lock().unwrap();
        inner.totals.requests[t][o] += 1;
        if let Some(s) = inner.slot(self.second_of(now)) {
            s.outcomes[o] += 1;
        }
    }

    /// Adds a served Act's timings and reuse facts (its outcome is counted apart).
    pub fn record_act(&self, now: Instant, transport: Transport, act: &ActSample) {
        let t = transport_index(transport);
        let mut inner = self.inner.lock().unwrap();
        match act.reuse_chunk {
            true => inner.totals.reuse_chunks += 1,
            false => inner.totals.full_chunks += 1,
        }
        let Some(s) = inner.slot(self.second_of(now)) else {
            return;
        };
        s.served[t] += 1;
        s.reuse_chunks += u32::from(act.reuse_chunk);
        s.batch_sizes += act.batch_size as u64;
        let (tr, tt) = act.tokens;
        let (pr, pt) = act.prefix_tokens;
        for (sum, n) in s.tokens.iter_mut().zip([tr, tt, pr, pt]) {
            *sum += n as u64;
        }
        for (h, d) in s.stages.iter_mut().zip(act.stages) {
            h.record(d);
        }
    }

    /// The last [`SPAN_SECS`] complete seconds (fewer right after the start) and the
    /// totals since the start, as of `now`.
    pub fn snapshot(&self, now: Instant) -> (WindowStats, TotalStats) {
        let end = self.second_of(now);
        let covered = (end as usize).min(SPAN_SECS);
        // Copied out under the lock, summarised outside it: recording never waits on a
        // page being drawn.
        let (ring, totals) = {
            let inner = self.inner.lock().unwrap();
            (inner.ring.clone(), inner.totals.clone())
        };
        let empty = Second::default();
        let seconds: Vec<&Second> = (end - covered as u64..end)
            .map(|at| {
                let s = &ring[(at % RING as u64) as usize];
                if s.used && s.at == at {
                    s
                } else {
                    &empty
                }
            })
            .collect();
        (summarise(&seconds), total_stats(&totals))
    }
}

/// Milliseconds and shares to 3 decimals: the page shows no more, and the JSON stays small.
fn round3(v: f64) -> f64 {
    (v * 1e3).round() / 1e3
}

fn share(part: u64, whole: u64) -> Option<f64> {
    (whole > 0).then(|| round3(part as f64 / whole as f64))
}

#[derive(Debug, Serialize)]
pub struct StageStats {
    pub p50: Option<f64>,
    pub p99: Option<f64>,
    pub mean: Option<f64>,
    pub max: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct ReuseStats {
    /// Chunks served in the window, and how many of them were reuse chunks.
    pub chunks: u64,
    pub reuse_chunks: u64,
    pub reuse_share: Option<f64>,
    /// ViT tokens recomputed over ViT tokens, summed over the window's chunks.
    pub tokens_recomputed_share: Option<f64>,
    pub prefix_tokens_recomputed_share: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct StageSeries {
    pub p50: Vec<Option<f64>>,
    pub p99: Vec<Option<f64>>,
}

/// One value per complete second, oldest first, the last one the second just ended.
#[derive(Debug, Serialize)]
pub struct Series {
    /// Acts answered in each second (FPS), `total` and by transport.
    pub fps: BTreeMap<&'static str, Vec<u32>>,
    /// Null for a second without an Act.
    pub stages_ms: BTreeMap<&'static str, StageSeries>,
    pub reuse_share: Vec<Option<f64>>,
    pub tokens_recomputed_share: Vec<Option<f64>>,
    /// Requests that did not succeed.
    pub errors: Vec<u32>,
}

#[derive(Debug, Serialize)]
pub struct WindowStats {
    pub span_secs: usize,
    /// Complete seconds in the window: the span, or fewer while the server is younger.
    pub covered_secs: usize,
    /// Acts answered in the window.
    pub acts: u64,
    /// Acts answered per second over the window, `total` and by transport.
    pub fps: BTreeMap<&'static str, f64>,
    /// Requests in the window by outcome, ok included.
    pub requests: BTreeMap<&'static str, u64>,
    pub stages_ms: BTreeMap<&'static str, StageStats>,
    pub reuse: ReuseStats,
    /// Mean over the window's Acts of the size of the batch each ran in (cross-session
    /// batching; 1: every Act ran alone).
    pub mean_batch_size: Option<f64>,
    pub series: Series,
}

#[derive(Debug, Serialize)]
pub struct TotalStats {
    /// By transport and outcome: `vla_requests_total`.
    pub requests: BTreeMap<&'static str, BTreeMap<&'static str, u64>>,
    /// By kind: `vla_chunks_total` summed over reasons.
    pub chunks: BTreeMap<&'static str, u64>,
}

fn summarise(seconds: &[&Second]) -> WindowStats {
    let covered = seconds.len();
    let mut stages: [Latency; 6] = Default::default();
    let mut served = [0u64; Transport::VARIANTS.len()];
    let mut outcomes = [0u64; 5];
    let (mut reuse_chunks, mut tokens, mut batch_sizes) = (0u64, [0u64; 4], 0u64);
    let mut series = Series {
        fps: BTreeMap::new(),
        stages_ms: BTreeMap::new(),
        reuse_share: Vec::with_capacity(covered),
        tokens_recomputed_share: Vec::with_capacity(covered),
        errors: Vec::with_capacity(covered),
    };
    let mut fps_series = [(); Transport::VARIANTS.len() + 1].map(|_| Vec::with_capacity(covered));
    let mut stage_series = [(); 6].map(|_| StageSeries {
        p50: Vec::with_capacity(covered),
        p99: Vec::with_capacity(covered),
    });
    for s in seconds {
        for (h, sh) in stages.iter_mut().zip(&s.stages) {
            h.merge(sh);
        }
        for i in 0..Transport::VARIANTS.len() {
            served[i] += s.served[i] as u64;
            fps_series[i + 1].push(s.served[i]);
        }
        fps_series[0].push(s.acts());
        for (sum, n) in outcomes.iter_mut().zip(s.outcomes) {
            *sum += n as u64;
        }
        reuse_chunks += s.reuse_chunks as u64;
        batch_sizes += s.batch_sizes;
        for (sum, n) in tokens.iter_mut().zip(s.tokens) {
            *sum += n;
        }
        for (out, h) in stage_series.iter_mut().zip(&s.stages) {
            out.p50.push(h.quantile_ms(0.5).map(round3));
            out.p99.push(h.quantile_ms(0.99).map(round3));
        }
        series
            .reuse_share
            .push(share(s.reuse_chunks as u64, s.acts() as u64));
        series
            .tokens_recomputed_share
            .push(share(s.tokens[0], s.tokens[1]));
        series.errors.push(s.outcomes[1..].iter().sum());
    }
    let acts: u64 = served.iter().sum();
    let per_sec = |n: u64| match covered {
        0 => 0.0,
        c => round3(n as f64 / c as f64),
    };
    let mut fps = BTreeMap::from([("total", per_sec(acts))]);
    for (t, n) in Transport::VARIANTS.iter().zip(served) {
        fps.insert(t.as_str(), per_sec(n));
    }
    let names = std::iter::once("total").chain(Transport::VARIANTS.iter().map(|t| t.as_str()));
    series.fps = names.zip(fps_series).collect();
    series.stages_ms = STAGES.into_iter().zip(stage_series).collect();
    WindowStats {
        span_secs: SPAN_SECS,
        covered_secs: covered,
        acts,
        fps,
        requests: OUTCOMES.into_iter().zip(outcomes).collect(),
        stages_ms: STAGES
            .into_iter()
            .zip(&stages)
            .map(|(name, h)| {
                let stats = StageStats {
                    p50: h.quantile_ms(0.5).map(round3),
                    p99: h.quantile_ms(0.99).map(round3),
                    mean: h.mean_ms().map(round3),
                    max: h.max_ms().map(round3),
                };
                (name, stats)
            })
            .collect(),
        reuse: ReuseStats {
            chunks: acts,
            reuse_chunks,
            reuse_share: share(reuse_chunks, acts),
            tokens_recomputed_share: share(tokens[0], tokens[1]),
            prefix_tokens_recomputed_share: share(tokens[2], tokens[3]),
        },
        mean_batch_size: share(batch_sizes, acts),
        series,
    }
}

fn total_stats(t: &Totals) -> TotalStats {
    TotalStats {
        requests: Transport::VARIANTS
            .iter()
            .zip(&t.requests)
            .map(|(tr, counts)| (tr.as_str(), OUTCOMES.into_iter().zip(*counts).collect()))
            .collect(),
        chunks: BTreeMap::from([
            (wire::ChunkKind::Full.as_str(), t.full_chunks),
            (wire::ChunkKind::Reuse.as_str(), t.reuse_chunks),
        ]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn act(total_ms: u64, reuse_chunk: bool) -> ActSample {
        let d = Duration::from_millis(total_ms);
        ActSample {
            stages: [Duration::ZERO, d / 10, d / 5, d / 2, d / 10, d],
            reuse_chunk,
            tokens: if reuse_chunk { (40, 100) } else { (100, 100) },
            batch_size: if reuse_chunk { 3 } else { 1 },
            prefix_tokens: (10, 10),
        }
    }

    fn serve(w: &Window, at: Instant, transport: Transport, a: &ActSample) {
        w.record_request(at, transport, "ok");
        w.record_act(at, transport, a);
    }

    #[test]
    fn complete_seconds_only_oldest_first_with_rates_shares_and_percentiles() {
        let t0 = Instant::now();
        let w = Window::new(t0);
        let sec = |s: f64| t0 + Duration::from_secs_f64(s);
        // Second 0: two gRPC Acts (a full and a reuse chunk), one refused HTTP request.
        serve(&w, sec(0.1), Transport::Grpc, &act(10, false));
        serve(&w, sec(0.2), Transport::Grpc, &act(30, true));
        w.record_request(sec(0.3), Transport::Http, "invalid");
        // Second 2: one websocket Act. Second 3 is still filling.
        serve(&w, sec(2.5), Transport::Ws, &act(20, false));
        serve(&w, sec(3.1), Transport::Http, &act(20, false));

        let (win, totals) = w.snapshot(sec(3.5));
        assert_eq!((win.covered_secs, win.acts), (3, 3));
        assert_eq!(win.series.fps["total"], [2, 0, 1]);
        assert_eq!(win.series.fps["grpc"], [2, 0, 0]);
        assert_eq!(win.series.fps["ws"], [0, 0, 1]);
        assert_eq!(win.series.errors, [1, 0, 0]);
        assert_eq!(win.fps["total"], 1.0);
        assert_eq!(win.fps["grpc"], 0.667);
        assert_eq!(win.fps["http"], 0.0);
        assert_eq!(win.requests["ok"], 3);
        assert_eq!(win.requests["invalid"], 1);
        let total = &win.series.stages_ms["total"];
        assert_eq!(total.p50, [Some(10.0), None, Some(20.0)]);
        assert_eq!(total.p99, [Some(30.0), None, Some(20.0)]);
        assert_eq!(win.stages_ms["total"].max, Some(30.0));
        assert_eq!(win.stages_ms["total"].mean, Some(20.0));
        assert_eq!(win.stages_ms["queue"].p99, Some(0.0));
        assert_eq!(win.reuse.reuse_chunks, 1);
        assert_eq!(win.reuse.reuse_share, Some(0.333));
        assert_eq!(win.reuse.tokens_recomputed_share, Some(0.8));
        assert_eq!(win.reuse.prefix_tokens_recomputed_share, Some(1.0));
        assert_eq!(win.series.reuse_share, [Some(0.5), None, Some(0.0)]);
        // One reuse Act in a batch of 3, two alone.
        assert_eq!(win.mean_batch_size, Some(1.667));
        // The totals count the second still filling too, as Prometheus does.
        assert_eq!(totals.requests["grpc"]["ok"], 2);
        assert_eq!(totals.requests["http"]["ok"], 1);
        assert_eq!(totals.requests["http"]["invalid"], 1);
        assert_eq!(totals.chunks["full"], 3);
        assert_eq!(totals.chunks["reuse"], 1);
    }

    #[test]
    fn the_window_keeps_one_minute_and_old_seconds_leave_it() {
        let t0 = Instant::now();
        let w = Window::new(t0);
        for s in 0..200u64 {
            serve(
                &w,
                t0 + Duration::from_secs(s),
                Transport::Grpc,
                &act(5, false),
            );
        }
        let (win, totals) = w.snapshot(t0 + Duration::from_secs(200));
        assert_eq!(win.covered_secs, SPAN_SECS);
        assert_eq!(win.acts, SPAN_SECS as u64);
        assert_eq!(win.series.fps["total"], vec![1; SPAN_SECS]);
        assert_eq!(totals.requests["grpc"]["ok"], 200);
        // A quiet minute later nothing is left in the window; the totals stay.
        let (win, totals) = w.snapshot(t0 + Duration::from_secs(300));
        assert_eq!(win.acts, 0);
        assert_eq!(win.fps["total"], 0.0);
        assert!(win.series.stages_ms["vit"].p50.iter().all(Option::is_none));
        assert_eq!(win.reuse.reuse_share, None);
        assert_eq!(totals.chunks["full"], 200);
        // A sample stamped before the ring's newest second is dropped from the window
        // rather than clearing that second.
        serve(
            &w,
            t0 + Duration::from_secs(400),
            Transport::Ws,
            &act(5, false),
        );
        serve(
            &w,
            t0 + Duration::from_secs(339),
            Transport::Ws,
            &act(5, false),
        );
        let (win, _) = w.snapshot(t0 + Duration::from_secs(401));
        assert_eq!(win.series.fps["ws"].last(), Some(&1));
        assert_eq!(win.acts, 1);
    }

    #[test]
    fn the_ring_is_fixed_at_a_third_of_a_megabyte() {
        let bytes = std::mem::size_of::<Second>() * RING;
        assert!(bytes <= 340_000, "{bytes} bytes");
        let w = Window::new(Instant::now());
        assert_eq!(w.inner.lock().unwrap().ring.len(), RING);
    }

    #[test]
    fn a_young_window_covers_only_its_seconds() {
        let t0 = Instant::now();
        let w = Window::new(t0);
        serve(&w, t0, Transport::Http, &act(5, false));
        let (win, _) = w.snapshot(t0 + Duration::from_millis(500));
        assert_eq!((win.covered_secs, win.acts), (0, 0));
        assert_eq!(win.fps["total"], 0.0);
        assert!(win.series.fps["total"].is_empty());
        let (win, _) = w.snapshot(t0 + Duration::from_millis(1500));
        assert_eq!((win.covered_secs, win.acts), (1, 1));
        assert_eq!(win.fps["http"], 1.0);
    }
}
