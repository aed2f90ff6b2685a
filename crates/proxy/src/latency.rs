//! The proxy's added latency per reply: an [`hdrhistogram`] of whole microseconds up to 100 ms
//! (3 significant digits, allocated once; recording never allocates) plus the exact maximum.

use std::time::Duration;

use hdrhistogram::Histogram;

/// The largest latency binned (µs); longer samples count at this value (the maximum stays exact).
const MAX_US: u64 = 100_000;

/// Added latency per reply. Quantiles are reported to the upper edge of their 1 µs bin (below
/// 2 ms; 0.1 % above), never beyond the maximum.
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    hist: Histogram<u64>,
    max_ns: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        LatencyHistogram {
            hist: Histogram::new_with_bounds(1, MAX_US, 3)
                .expect("constant histogram bounds are valid"),
            max_ns: 0,
        }
    }
}

impl LatencyHistogram {
    /// Adds one sample (no allocation).
    pub fn add(&mut self, d: Duration) {
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        self.max_ns = self.max_ns.max(ns);
        self.hist.saturating_record(ns / 1000);
    }

    /// Samples so far.
    pub fn count(&self) -> u64 {
        self.hist.len()
    }

    /// The largest sample.
    pub fn max(&self) -> Duration {
        Duration::from_nanos(self.max_ns)
    }

    /// The `p`-quantile (0..=1) to the bin's upper edge (at most the maximum), `None` without
    /// samples.
    pub fn quantile(&self, p: f64) -> Option<Duration> {
        if self.hist.is_empty() {
            return None;
        }
        let us = self.hist.value_at_quantile(p.clamp(0.0, 1.0));
        Some(Duration::from_micros(us.saturating_add(1)).min(self.max()))
    }
}
