//! A session's recent Act latency, for real-time chunking's delay estimate: a
//! percentile over a window of its last Acts (each session keeps its own, so other
//! clients' slow requests do not stretch one robot's estimate). A running maximum would keep the first,
//! cold Act (allocation, caches, a GPU's kernel compilation) forever and over-estimate
//! every later delay; a window forgets it, and a high percentile rather than the mean
//! still covers the slower Acts a control loop sees.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::Duration;

/// Acts of one session the estimate looks back over: at a robot's few requests a second,
/// the last few seconds.
pub const SESSION_LATENCY_WINDOW: usize = 16;
/// The percentile of that window taken as the latency.
pub const LATENCY_QUANTILE: f64 = 0.9;

#[derive(Debug)]
pub struct LatencyWindow {
    recent: Mutex<VecDeque<Duration>>,
    capacity: usize,
    quantile: f64,
}

impl LatencyWindow {
    pub fn new(capacity: usize, quantile: f64) -> LatencyWindow {
        LatencyWindow {
            recent: Mutex::new(VecDeque::with_capacity(capacity)),
            capacity: capacity.max(1),
            quantile: quantile.clamp(0.0, 1.0),
        }
    }

    pub fn record(&self, latency: Duration) {
        let mut recent = self.recent.lock().unwrap();
        if recent.len() == self.capacity {
            recent.pop_front();
        }
        recent.push_back(latency);
    }

    /// The window's percentile (nearest rank); None before the first Act.
    pub fn estimate(&self) -> Option<Duration> {
        let mut sorted: Vec<Duration> = self.recent.lock().unwrap().iter().copied().collect();
        if sorted.is_empty() {
            return None;
        }
        sorted.sort_unstable();
        let rank = (self.quantile * sorted.len() as f64).ceil() as usize;
        Some(sorted[rank.clamp(1, sorted.len()) - 1])
    }
}

/// One session's Act latencies, as its delay estimate reads them: the window's percentile
/// over its Acts after the first. The first builds the session's caches from nothing (and
/// may be the process's first, warming everything up), so at a small window's p90, the
/// largest sample, it would set every estimate for the next ten Acts; it stands in only
/// until there is another.
#[derive(Debug)]
pub struct SessionLatency {
    first: Option<Duration>,
    window: LatencyWindow,
}

impl Default for SessionLatency {
    fn default() -> Self {
        SessionLatency {
            first: None,
            window: LatencyWindow::new(SESSION_LATENCY_WINDOW, LATENCY_QUANTILE),
        }
    }
}

impl SessionLatency {
    pub fn record(&mut self, latency: Duration) {
        match self.first {
            None => self.first = Some(latency),
            Some(_) => self.window.record(latency),
        }
    }

    /// None before the session's first Act.
    pub fn estimate(&self) -> Option<Duration> {
        self.window.estimate().or(self.first)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sessions_first_act_stands_in_only_until_there_is_another() {
        let mut s = SessionLatency::default();
        assert_eq!(s.estimate(), None);
        s.record(ms(900));
        assert_eq!(s.estimate(), Some(ms(900)));
        s.record(ms(20));
        assert_eq!(s.estimate(), Some(ms(20)));
        for i in 1..=20 {
            s.record(ms(i));
        }
        // The last 16 (5 to 20 ms): nearest rank 15.
        assert_eq!(s.estimate(), Some(ms(19)));
    }

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    #[test]
    fn the_cold_start_is_outvoted_then_forgotten() {
        let w = LatencyWindow::new(20, 0.9);
        assert_eq!(w.estimate(), None);
        w.record(ms(900)); // the cold first Act
        assert_eq!(w.estimate(), Some(ms(900)));
        for _ in 0..9 {
            w.record(ms(50));
        }
        // 10 samples: the 90th percentile is the 9th smallest, a warm one.
        assert_eq!(w.estimate(), Some(ms(50)));
        for _ in 0..20 {
            w.record(ms(40));
        }
        // The window holds 20 Acts of 40 ms: the 50s and the 900 are gone.
        assert_eq!(w.estimate(), Some(ms(40)));
    }

    #[test]
    fn a_high_percentile_covers_the_slower_acts() {
        let w = LatencyWindow::new(10, 0.9);
        for i in 1..=10 {
            w.record(ms(10 * i));
        }
        assert_eq!(w.estimate(), Some(ms(90)));
    }
}
