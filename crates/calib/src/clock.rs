//! Frame times from the devices' own clocks (`--timing device`, the default when the logs carry
//! frame numbers): each topic of each log is one device in one session; its frame numbers are
//! mapped to host time by [`emcal_math::clock::fit_clock`] (lower envelope of the arrivals,
//! segments, drift) and every frame's `log_time` is replaced by that time before the tracks are
//! built. The logs on disk keep the host arrival times (the contract's `log_time`).

use std::str::FromStr;

use emcal_math::clock::{ClockFit, ClockSummary, fit_clock};
use serde::Serialize;

use crate::logs::{LogData, TopicFrames};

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

/// What re-timing found: each device's clock and each log's arrival delays.
#[derive(Clone, Debug, Default)]
pub struct Retimed {
    /// Per-device summaries (`None` under [`Timing::Host`]).
    pub clocks: Option<DeviceClocks>,
    /// Per-log arrival delays.
    pub delays: Vec<LogDelays>,
}

/// Re-times the frames of `logs` in place as `timing` says: under [`Timing::Device`] each frame's
/// time becomes its device clock's, except on a topic without a frame number on every frame, which
/// keeps its host arrival times, with a warning; under [`Timing::Host`] nothing changes.
pub fn retime(logs: &mut [LogData], timing: Timing) -> Retimed {
    if timing == Timing::Host {
        return Retimed::default();
    }
    let mut out = Retimed::default();
    let (mut em_parts, mut ref_parts) = (Vec::new(), Vec::new());
    for log in logs {
        let em = retime_topic(&mut log.em, &log.path, "/aurora/frames");
        let reference = retime_topic(&mut log.reference, &log.path, "/reference/frames");
        out.delays.push(LogDelays {
            path: log.path.display().to_string(),
            em: em.1,
            reference: reference.1,
        });
        em_parts.extend(em.0);
        ref_parts.extend(reference.0);
    }
    out.clocks = Some(DeviceClocks {
        em: ClockSummary::merge(&em_parts),
        reference: ClockSummary::merge(&ref_parts),
    });
    out
}

fn retime_topic(
    frames: &mut TopicFrames,
    path: &std::path::Path,
    topic: &str,
) -> (Option<ClockSummary>, DelaySeries) {
    let input: Option<Vec<(u32, i64)>> = frames
        .log_times()
        .iter()
        .zip(frames.frame_numbers())
        .map(|(&t, n)| Some(((*n)?, i64::try_from(t).ok()?)))
        .collect();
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
    let times = frames.log_times_mut();
    let first = times.first().copied().unwrap_or(0);
    let t_s = times
        .iter()
        .map(|&t| t.saturating_sub(first) as f64 * 1e-9)
        .collect();
    for (f, t) in times.iter_mut().zip(&times_ns) {
        *f = u64::try_from(*t).unwrap_or(0);
    }
    (Some(summary), DelaySeries { t_s, delay_ms })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::logs::ToolObs;

    fn log(numbers: Vec<Option<u32>>, arrivals: &[u64]) -> LogData {
        let tool = ToolObs {
            handle: 10,
            ok: true,
            flagged: false,
            q: [1.0, 0.0, 0.0, 0.0],
            t: [0.0; 3],
        };
        let (mut em, mut reference) = (TopicFrames::default(), TopicFrames::default());
        for (&t, n) in arrivals.iter().zip(numbers) {
            em.push(t, n, [tool]);
            reference.push(t, None, [tool]);
        }
        LogData {
            path: "a.mcap".into(),
            em,
            reference,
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
        let mut timed = [l.clone()];
        let r = retime(&mut timed, Timing::Device);
        assert_eq!(timed[0].em.log_times()[50], 1_000_000_000 + 50 * 25_000_000);
        let em = r.clocks.unwrap().em.unwrap();
        assert_eq!((em.late_frames, em.segments), (1, 1));
        assert!((em.rate_hz - 40.0).abs() < 1e-9);
        // The reference has no frame numbers: host arrival times, no summary.
        assert!(r.clocks.unwrap().reference.is_none());
        assert_eq!(timed[0].reference.log_times()[50], arrivals[50]);
        assert!((r.delays[0].em.delay_ms[50] - 5.0).abs() < 1e-9);
        let mut host = [l];
        let h = retime(&mut host, Timing::Host);
        assert!(h.clocks.is_none());
        assert_eq!(host[0].em.log_times()[50], arrivals[50]);
        assert_eq!("host".parse::<Timing>(), Ok(Timing::Host));
        assert!("wall".parse::<Timing>().is_err());
    }
}
