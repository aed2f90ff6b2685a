//! Host arrival delays (`[arrival.em]`, `[arrival.reference]` in a scenario, `docs/scenario.md`):
//! what a loaded host with a USB-serial link does to the times frames are logged at. Arrivals are
//! only ever late:
//! - a constant `base_ms` (transport, driver);
//! - bursts: a fraction `burst_fraction` of frames late by a further uniform
//!   `[burst_min_ms, burst_max_ms]` (the USB-serial adapter holding bytes for its latency timer);
//! - stalls: `stalls_per_min` host stalls (Poisson) of uniform `[stall_min_ms, stall_max_ms]`
//!   during which nothing arrives; what arrives in a stall arrives at its end;
//! - queueing: frames keep their order, each at least [`QUEUE_GAP_NS`] after the one before.
//!
//! All zero (the default) leaves the times as they are, and draws nothing: scenarios without
//! `[arrival]` simulate exactly as before. The delays come from their own random stream.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The least spacing of two frames of one device arriving back to back (ns).
pub const QUEUE_GAP_NS: i64 = 200_000;
/// The random-stream tag of the arrival delays (plus the phase index).
pub(crate) const TAG_ARRIVAL: u64 = 50;

/// Arrival delays of both devices.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArrivalConfig {
    /// The EM tracker's.
    pub em: ArrivalDelays,
    /// The reference tracker's.
    pub reference: ArrivalDelays,
}

/// One device's arrival delays (all ms except the fraction and the rate).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArrivalDelays {
    /// Constant delay of every frame.
    pub base_ms: f64,
    /// Fraction of frames late by a burst (0..1).
    pub burst_fraction: f64,
    /// Shortest burst delay.
    pub burst_min_ms: f64,
    /// Longest burst delay.
    pub burst_max_ms: f64,
    /// Host stalls per minute (Poisson).
    pub stalls_per_min: f64,
    /// Shortest stall.
    pub stall_min_ms: f64,
    /// Longest stall.
    pub stall_max_ms: f64,
}

impl ArrivalConfig {
    /// A loaded host (the demo's default, `calib/scenarios/jitter.toml`): 1 ms transport delay,
    /// USB-serial bursts (15 % of EM frames 2-8 ms late, 5 % of reference frames 1-4 ms), three
    /// 20-60 ms stalls a minute on each device.
    pub fn loaded_host() -> ArrivalConfig {
        let stalls = |fraction: f64, min: f64, max: f64| ArrivalDelays {
            base_ms: 1.0,
            burst_fraction: fraction,
            burst_min_ms: min,
            burst_max_ms: max,
            stalls_per_min: 3.0,
            stall_min_ms: 20.0,
            stall_max_ms: 60.0,
        };
        ArrivalConfig {
            em: stalls(0.15, 2.0, 8.0),
            reference: stalls(0.05, 1.0, 4.0),
        }
    }

    /// Whether neither device is delayed.
    pub fn is_off(&self) -> bool {
        self.em.is_off() && self.reference.is_off()
    }

    /// Refuses negative or inverted values, naming the key.
    pub fn validate(&self) -> Result<()> {
        self.em.validate("arrival.em")?;
        self.reference.validate("arrival.reference")
    }
}

impl ArrivalDelays {
    /// Whether these delays change nothing.
    pub fn is_off(&self) -> bool {
        self.base_ms == 0.0
            && (self.burst_fraction == 0.0 || self.burst_max_ms == 0.0)
            && (self.stalls_per_min == 0.0 || self.stall_max_ms == 0.0)
    }

    fn validate(&self, name: &str) -> Result<()> {
        let bad = |key: &str, value: f64, reason: &'static str| {
            Err(Error::Invalid {
                key: format!("{name}.{key}"),
                value: value.to_string(),
                reason,
            })
        };
        for (key, v) in [
            ("base_ms", self.base_ms),
            ("burst_min_ms", self.burst_min_ms),
            ("burst_max_ms", self.burst_max_ms),
            ("stalls_per_min", self.stalls_per_min),
            ("stall_min_ms", self.stall_min_ms),
            ("stall_max_ms", self.stall_max_ms),
        ] {
            if !(v.is_finite() && (0.0..=10_000.0).contains(&v)) {
                return bad(key, v, "must be in [0, 10000]");
            }
        }
        if !(0.0..=1.0).contains(&self.burst_fraction) {
            return bad("burst_fraction", self.burst_fraction, "must be in [0, 1]");
        }
        if self.burst_min_ms > self.burst_max_ms {
            return bad("burst_min_ms", self.burst_min_ms, "must be <= burst_max_ms");
        }
        if self.stall_min_ms > self.stall_max_ms {
            return bad("stall_min_ms", self.stall_min_ms, "must be <= stall_max_ms");
        }
        Ok(())
    }

    /// Delays the host log times of `frames` (`(physical s, log ns, frame number)`, in order).
    pub fn apply(&self, seed: u64, frames: &mut [(f64, i64, u32)]) {
        if self.is_off() || frames.is_empty() {
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let stalls = self.stalls(&mut rng, frames);
        let mut next_stall = 0;
        let mut last = i64::MIN;
        for f in frames.iter_mut() {
            let mut extra = self.base_ms;
            if self.burst_fraction > 0.0 && rng.random::<f64>() < self.burst_fraction {
                extra += uniform(&mut rng, self.burst_min_ms, self.burst_max_ms);
            }
            let mut t = f.1 + (extra * 1e6).round() as i64;
            while let Some(&(s, e)) = stalls.get(next_stall) {
                if e <= t {
                    next_stall += 1;
                    continue;
                }
                if s <= t {
                    t = e;
                }
                break;
            }
            if last != i64::MIN {
                t = t.max(last + QUEUE_GAP_NS);
            }
            last = t;
            f.1 = t;
        }
    }

    /// The stalls over the frames' span: `(start ns, end ns)`, in order, not overlapping.
    fn stalls(&self, rng: &mut ChaCha8Rng, frames: &[(f64, i64, u32)]) -> Vec<(i64, i64)> {
        let mut out = Vec::new();
        if self.stalls_per_min <= 0.0 || self.stall_max_ms <= 0.0 {
            return out;
        }
        let (first, last) = (frames[0].1, frames[frames.len() - 1].1);
        let mean_gap_ns = 60e9 / self.stalls_per_min;
        let mut t = first as f64;
        loop {
            t += -mean_gap_ns * (1.0 - rng.random::<f64>()).ln();
            if t > last as f64 {
                return out;
            }
            let d = uniform(rng, self.stall_min_ms, self.stall_max_ms) * 1e6;
            let start = t as i64;
            out.push((start, start + d as i64));
            t += d;
        }
    }
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_loaded_host_is_valid_and_on() {
        let l = ArrivalConfig::loaded_host();
        assert!(l.validate().is_ok());
        assert!(!l.em.is_off() && !l.reference.is_off() && !l.is_off());
        assert!(ArrivalConfig::default().is_off());
        assert_eq!(l.em.burst_fraction, 0.15);
    }

    fn frames(n: usize) -> Vec<(f64, i64, u32)> {
        (0..n)
            .map(|k| (k as f64 * 0.025, k as i64 * 25_000_000, k as u32))
            .collect()
    }

    #[test]
    fn delays_are_late_ordered_and_as_configured() {
        let d = ArrivalDelays {
            base_ms: 1.5,
            burst_fraction: 0.15,
            burst_min_ms: 2.0,
            burst_max_ms: 8.0,
            stalls_per_min: 6.0,
            stall_min_ms: 20.0,
            stall_max_ms: 60.0,
        };
        let clean = frames(24_000);
        let mut late = clean.clone();
        d.apply(9, &mut late);
        let delays: Vec<f64> = clean
            .iter()
            .zip(&late)
            .map(|(c, l)| (l.1 - c.1) as f64 * 1e-6)
            .collect();
        assert!(delays.iter().all(|&x| x >= 1.5 - 1e-9), "never early");
        assert!(late.windows(2).all(|w| w[1].1 - w[0].1 >= QUEUE_GAP_NS));
        let bursts = delays.iter().filter(|&&x| x > 3.4 && x < 9.6).count();
        let frac = bursts as f64 / delays.len() as f64;
        assert!((frac - 0.15).abs() < 0.02, "{frac}");
        let stalled = delays.iter().filter(|&&x| x > 10.0).count();
        assert!(stalled > 20, "{stalled}");
        assert!(delays.iter().all(|&x| x < 62.0));
        let mut same = clean.clone();
        ArrivalDelays::default().apply(9, &mut same);
        assert_eq!(same, clean);
        let bad = ArrivalDelays {
            burst_fraction: 1.5,
            ..Default::default()
        };
        assert!(bad.validate("arrival.em").is_err());
    }
}
