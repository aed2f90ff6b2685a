//! Frame times from the devices' own clocks (`--timing device`, the default when the logs carry
//! frame numbers): each topic of each log is one device in one session; its frame numbers are
//! mapped to host time by [`emcal_math::clock::fit_clock`] (lower envelope of the arrivals,
//! segments, drift) and every frame's `log_time` is replaced by that time before the tracks are
//! built. The logs on disk keep the host arrival times (the contract's `log_time`).

use std::str::FromStr;

use emcal_math::clock::{ClockFit, ClockSummary, fit_clock};
use serde::Serialize;

use crate::logs::{FrameObs, LogData};

/// Which time a frame is given.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Timing {
    /// The device's clock from its frame numbers (host arrival times for a topic without them).
    #[default]
    Device,
    /// The host arrival time (`log_time`).
    Host,
}

impl FromStr for Timing {
    type Err = String;

    /// `device` or `host`.
    fn from_str(s: &str) -> Result<Timing, String> {
        match s {
            "device" => Ok(Timing::Device),
            "host" => Ok(Timing::Host),
            other => Err(format!("unknown timing {other:?} (device or host)")),
        }
    }
}

/// Each device's clock over the logs of a fit (the `clock` object of `emcal fit --json`); a device
/// timed by host arrival is `null`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct DeviceClocks {
    /// The EM tracker (`/aurora/frames`).
    pub em: Option<ClockSummary>,
    /// The reference tracker (`/reference/frames`).
    pub reference: Option<ClockSummary>,
}

/// One device's arrival delays over one log, for the report.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DelaySeries {
    /// Seconds since the log's first frame of that device.
    pub t_s: Vec<f64>,
    /// Arrival delay above the device clock's envelope (ms).
    pub delay_ms: Vec<f64>,
}

/// The arrival delays of one log.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LogDelays {
    /// The log (for the report's legend).
    pub path: String,
    /// The EM tracker's (empty when host-timed).
    pub em: DelaySeries,
    /// The reference tracker's (empty when host-timed).
    pub reference: DelaySeries,
}

/// Logs with their frames re-timed.
#[derive(Clone, Debug, Default)]
pub struct Retimed {
    /// The logs, `log_time` replaced by the device-clock time where there was one.
    pub logs: Vec<LogData>,
    /// Per-device summaries (`None` under [`Timing::Host`]).
    pub clocks: Option<DeviceClocks>,
    /// Per-log arrival delays.
    pub delays: Vec<LogDelays>,
}

/// Re-times the frames of `logs` as `timing` says. Under [`Timing::Device`] a topic without a frame
/// number on every frame keeps its host arrival times, with a warning.
pub fn retime(logs: &[LogData], timing: Timing) -> Retimed {
    if timing == Timing::Host {
        return Retimed {
            logs: logs.to_vec(),
            clocks: None,
            delays: Vec::new(),
        };
    }
    let mut out = Retimed::default();
    let (mut em_parts, mut ref_parts) = (Vec::new(), Vec::new());
    for log in logs {
        let mut log = log.clone();
        let em = retime_topic(
            &mut log.em,
            &log.em_frame_numbers,
            &log.path,
            "/aurora/frames",
        );
        let reference = retime_topic(
            &mut log.reference,
            &log.reference_frame_numbers,
            &log.path,
            "/reference/frames",
        );
        out.delays.push(LogDelays {
            path: log.path.display().to_string(),
            em: em.1,
            reference: reference.1,
        });
        em_parts.extend(em.0);
        ref_parts.extend(reference.0);
        out.logs.push(log);
    }
    out.clocks = Some(DeviceClocks {
        em: ClockSummary::merge(&em_parts),
        reference: ClockSummary::merge(&ref_parts),
    });
    out
}

fn retime_topic(
    frames: &mut [FrameObs],
    numbers: &[Option<u32>],
    path: &std::path::Path,
    topic: &str,
) -> (Option<ClockSummary>, DelaySeries) {
    let input: Option<Vec<(u32, i64)>> = if numbers.len() == frames.len() {
        frames
            .iter()
            .zip(numbers)
            .map(|(f, n)| Some(((*n)?, i64::try_from(f.log_time).ok()?)))
            .collect()
    } else {
        None
    };
    let Some(fit) = input.as_deref().and_then(fit_clock) else {
        if !frames.is_empty() {
            tracing::warn!(
                path = %path.display(),
                topic,
                "frames without frame numbers: timed by host arrival"
            );
        }
        return (None, DelaySeries::default());
    };
    let ClockFit {
        times_ns,
        delay_ms,
        summary,
    } = fit;
    let first = frames.first().map_or(0, |f| f.log_time);
    let t_s = frames
        .iter()
        .map(|f| f.log_time.saturating_sub(first) as f64 * 1e-9)
        .collect();
    for (f, t) in frames.iter_mut().zip(&times_ns) {
        f.log_time = u64::try_from(*t).unwrap_or(0);
    }
    (Some(summary), DelaySeries { t_s, delay_ms })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::logs::ToolObs;

    fn log(numbers: Vec<Option<u32>>, arrivals: &[u64]) -> LogData {
        let frame = |t: u64| FrameObs {
            log_time: t,
            tools: vec![ToolObs {
                handle: 10,
                ok: true,
                flagged: false,
                q: [1.0, 0.0, 0.0, 0.0],
                t: [0.0; 3],
            }],
        };
        LogData {
            path: "a.mcap".into(),
            em: arrivals.iter().map(|&t| frame(t)).collect(),
            reference: arrivals.iter().map(|&t| frame(t)).collect(),
            em_frame_numbers: numbers,
            ..Default::default()
        }
    }

    #[test]
    fn device_timing_replaces_late_arrivals_and_host_timing_keeps_them() {
        // 40 Hz, one frame 5 ms late.
        let mut arrivals: Vec<u64> = (0..100).map(|k| 1_000_000_000 + k * 25_000_000).collect();
        arrivals[50] += 5_000_000;
        let numbers = (0..100).map(|k| Some(700 + k)).collect();
        let l = log(numbers, &arrivals);
        let r = retime(std::slice::from_ref(&l), Timing::Device);
        assert_eq!(r.logs[0].em[50].log_time, 1_000_000_000 + 50 * 25_000_000);
        let em = r.clocks.unwrap().em.unwrap();
        assert_eq!((em.late_frames, em.segments), (1, 1));
        assert!((em.rate_hz - 40.0).abs() < 1e-9);
        // The reference has no frame numbers: host arrival times, no summary.
        assert!(r.clocks.unwrap().reference.is_none());
        assert_eq!(r.logs[0].reference[50].log_time, arrivals[50]);
        assert!((r.delays[0].em.delay_ms[50] - 5.0).abs() < 1e-9);
        let h = retime(&[l], Timing::Host);
        assert!(h.clocks.is_none());
        assert_eq!(h.logs[0].em[50].log_time, arrivals[50]);
        assert_eq!("host".parse::<Timing>(), Ok(Timing::Host));
        assert!("wall".parse::<Timing>().is_err());
    }
}
