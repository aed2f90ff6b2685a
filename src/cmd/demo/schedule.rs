//! The sessions' schedule of the live demo in host time: which recorded frames belong to which
//! session of the scenario.

use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::Duration;

use anyhow::bail;

use emcal_ndi::client::wall_ns as now_ns;

/// Keep this far (s) from a phase boundary when splitting sessions by time.
const MARGIN_S: f64 = 0.4;

/// The sessions' schedule in host time (ns): the sim's clock starts between `t0` and its `ready`.
#[derive(Debug, Clone, Copy)]
pub(super) struct Schedule {
    pub(super) t0: u64,
    pub(super) registration_s: f64,
    pub(super) calibration_s: f64,
    pub(super) validation_s: f64,
    /// How much later than its physical instant the later stream (EM) shows a state, s.
    pub(super) lag_s: f64,
}

impl Schedule {
    fn at(&self, s: f64) -> u64 {
        self.t0.saturating_add((s.max(0.0) * 1e9) as u64)
    }
    fn period_s(&self) -> f64 {
        self.registration_s + self.calibration_s + self.validation_s
    }
    /// Host-time window of the registration session (cycle 0).
    pub(super) fn registration(&self) -> (u64, u64) {
        (0, self.at(self.registration_s - MARGIN_S))
    }
    pub(super) fn calibration(&self) -> (u64, u64) {
        (
            self.at(self.registration_s + self.lag_s + MARGIN_S),
            self.at(self.registration_s + self.calibration_s - MARGIN_S),
        )
    }
    /// The validation window of cycle `k`.
    pub(super) fn validation(&self, k: u32) -> (u64, u64) {
        let base = f64::from(k) * self.period_s() + self.registration_s + self.calibration_s;
        (
            self.at(base + self.lag_s + MARGIN_S),
            self.at(base + self.validation_s - MARGIN_S),
        )
    }
}

/// Sleeps until host time `t` (ns), watching `stop`; the spinner shows `msg`.
pub(super) fn wait_until(
    t: u64,
    stop: &AtomicBool,
    pb: &indicatif::ProgressBar,
    msg: &str,
) -> anyhow::Result<()> {
    loop {
        let now = now_ns();
        if now >= t {
            return Ok(());
        }
        if stop.load(Ordering::SeqCst) {
            bail!("interrupted");
        }
        pb.set_message(format!("{msg} ({:.1} s)", (t - now) as f64 / 1e9));
        thread::sleep(Duration::from_millis(((t - now) / 1_000_000).clamp(1, 100)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_windows_keep_clear_of_the_phase_boundaries() {
        let s = Schedule {
            t0: 1_000_000_000_000,
            registration_s: 10.0,
            calibration_s: 20.0,
            validation_s: 15.0,
            lag_s: 0.1,
        };
        let sec = |t: u64| (t - s.t0) as f64 / 1e9;
        assert!((sec(s.registration().1) - 9.6).abs() < 1e-6);
        let (a, b) = s.calibration();
        assert!((sec(a) - 10.5).abs() < 1e-6 && (sec(b) - 29.6).abs() < 1e-6);
        let (a, b) = s.validation(0);
        assert!((sec(a) - 30.5).abs() < 1e-6 && (sec(b) - 44.6).abs() < 1e-6);
        let (a, _) = s.validation(2);
        assert!((sec(a) - 120.5).abs() < 1e-6);
    }
}
