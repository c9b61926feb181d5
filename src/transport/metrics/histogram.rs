//! A fixed-size latency histogram for the status window's percentiles: log-spaced bins,
//! so its memory never grows with the traffic and any two merge by adding counts.

use std::time::Duration;

/// Bins per octave: a percentile read from a bin's geometric middle is within
/// `2^(1/16) - 1` (4.4 %) of the true value.
const PER_OCTAVE: f64 = 8.0;
/// 1 µs to 2^27 µs (134 s) in 27 octaves; anything longer lands in the last bin.
pub const BINS: usize = 27 * PER_OCTAVE as usize;

#[derive(Debug, Clone)]
pub struct Latency {
    bins: [u32; BINS],
    count: u32,
    sum_us: f64,
    /// The exact extremes, which bound every percentile: with few samples, as a second
    /// of a slow model has, p99 is the true maximum rather than its bin's middle.
    min_us: f64,
    max_us: f64,
}

impl Default for Latency {
    fn default() -> Self {
        Latency {
            bins: [0; BINS],
            count: 0,
            sum_us: 0.0,
            min_us: f64::INFINITY,
            max_us: 0.0,
        }
    }
}

fn bin_of(us: f64) -> usize {
    if us < 1.0 {
        return 0;
    }
    ((us.log2() * PER_OCTAVE) as usize).min(BINS - 1)
}

/// The geometric middle of bin `i`.
fn middle_of(i: usize) -> f64 {
    ((i as f64 + 0.5) / PER_OCTAVE).exp2()
}

impl Latency {
    pub fn record(&mut self, d: Duration) {
        let us = d.as_secs_f64() * 1e6;
        self.bins[bin_of(us)] += 1;
        self.count += 1;
        self.sum_us += us;
        self.min_us = self.min_us.min(us);
        self.max_us = self.max_us.max(us);
    }

    pub fn merge(&mut self, other: &Latency) {
        for (a, b) in self.bins.iter_mut().zip(&other.bins) {
            *a += b;
        }
        self.count += other.count;
        self.sum_us += other.sum_us;
        self.min_us = self.min_us.min(other.min_us);
        self.max_us = self.max_us.max(other.max_us);
    }

    /// The `q` quantile (nearest rank) in milliseconds; None when empty.
    pub fn quantile_ms(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q * self.count as f64).ceil() as u32).clamp(1, self.count);
        // The extreme ranks are known exactly (the last bin is open-ended).
        if rank == self.count {
            return Some(self.max_us / 1e3);
        }
        if rank == 1 {
            return Some(self.min_us / 1e3);
        }
        let mut seen = 0;
        let bin = self
            .bins
            .iter()
            .position(|&n| {
                seen += n;
                seen >= rank
            })
            .unwrap_or(BINS - 1);
        Some(middle_of(bin).clamp(self.min_us, self.max_us) / 1e3)
    }

    pub fn mean_ms(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum_us / self.count as f64 / 1e3)
    }

    pub fn max_ms(&self) -> Option<f64> {
        (self.count > 0).then(|| self.max_us / 1e3)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: f64) -> Duration {
        Duration::from_secs_f64(v / 1e3)
    }

    #[test]
    fn one_sample_is_exact_and_empty_is_none() {
        let mut h = Latency::default();
        assert_eq!(h.quantile_ms(0.5), None);
        assert_eq!(h.mean_ms(), None);
        h.record(ms(12.345));
        for q in [0.0, 0.5, 0.99, 1.0] {
            assert!((h.quantile_ms(q).unwrap() - 12.345).abs() < 1e-9, "q {q}");
        }
    }

    #[test]
    fn percentiles_are_within_the_bin_error_of_nearest_rank() {
        // 1..=1000 ms: nearest-rank p50 is 500 ms, p99 990 ms.
        let mut h = Latency::default();
        for v in 1..=1000 {
            h.record(ms(v as f64));
        }
        let rel = |got: f64, want: f64| (got - want).abs() / want;
        assert!(rel(h.quantile_ms(0.5).unwrap(), 500.0) < 0.045);
        assert!(rel(h.quantile_ms(0.99).unwrap(), 990.0) < 0.045);
        assert!((h.mean_ms().unwrap() - 500.5).abs() < 1e-9);
        assert_eq!(h.max_ms(), Some(1000.0));
        assert_eq!(h.quantile_ms(1.0), Some(1000.0));
    }

    #[test]
    fn merging_adds_counts_and_extremes_bound_the_tails() {
        let (mut a, mut b) = (Latency::default(), Latency::default());
        for _ in 0..99 {
            a.record(ms(2.0));
        }
        b.record(ms(5000.0));
        a.merge(&b);
        assert!((a.mean_ms().unwrap() - 51.98).abs() < 1e-9);
        assert!((a.quantile_ms(0.5).unwrap() - 2.0).abs() < 1e-9);
        assert!((a.quantile_ms(0.99).unwrap() - 2.0).abs() < 1e-9);
        assert!((a.quantile_ms(0.999).unwrap() - 5000.0).abs() < 1e-6);
        // Zero and past the last bin are still counted, bounded by the exact extremes.
        let mut c = Latency::default();
        c.record(Duration::ZERO);
        c.record(Duration::from_secs(1000));
        assert_eq!(c.quantile_ms(0.0), Some(0.0));
        assert_eq!(c.quantile_ms(1.0), Some(1e6));
    }
}
