//! Device clocks: each tracker numbers its frames, so a frame's time on the device's own clock is
//! `t0 + frame / rate`. The host only sees when each reply *arrived*, and arrivals are only ever
//! late (USB-serial bursts, scheduler stalls, queueing behind a stalled frame). This module maps
//! frame numbers to host time from the arrivals of one device in one session.
//!
//! What it does, and how it differs from a least-squares line over the frame numbers (as PLUS
//! Toolkit's buffer does over a sliding window of recent items, which late frames pull late):
//! 1. **Segments.** The counter is unwrapped across a 32-bit wrap; it restarting lower (a device
//!    reset) starts a new segment; so does a persistent step of more than [`STEP_NS`] in the
//!    arrival delay (the counter paused, or jumped). Repeated frame numbers (a fast poller reading
//!    the same frame twice) get the time of the frame's first arrival.
//! 2. **The lower envelope.** Per segment, the slope (the device's period on the host clock, hence
//!    its rate and drift) is the edge of the lower convex hull of `(frame, arrival)` over the mean
//!    frame: the line that lies below every arrival and is as high as possible on average. Late
//!    frames cannot move it; only the earliest arrivals define it.
//! 3. **The offset.** The arrival delay above the envelope is measured for every frame; the line is
//!    raised by the *median* delay, so a frame's device time is its typical arrival time. (A
//!    constant delay is indistinguishable from latency; taking the median rather than the minimum
//!    keeps the latency estimate the same whether a device's on-time arrivals spread one-sided or
//!    both ways.)
//!
//! Pure computation: frame numbers and arrival times in, times out.

/// A persistent step in the arrival delay larger than this starts a new segment (ns): far above
/// any stall a host recovers from within [`STEP_WINDOW`] frames.
pub const STEP_NS: f64 = 100e6;
/// Frames on each side of a candidate step whose smallest delays are compared.
pub const STEP_WINDOW: usize = 25;
/// A frame is counted late when its delay exceeds the median by more than this (ns) and by more
/// than four robust standard deviations of the delays.
pub const LATE_NS: f64 = 1e6;

/// What a device's clock looked like over one session (or several, see [`ClockSummary::merge`]).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ClockSummary {
    /// The device's frame rate on the host clock (Hz, frame-weighted over segments).
    pub rate_hz: f64,
    /// How far that rate is from the nearest whole number of hertz (parts per million).
    pub drift_ppm: f64,
    /// Robust spread of the arrival delays (1.4826 · MAD, ms).
    pub jitter_ms: f64,
    /// Frames whose arrival was late beyond the spread ([`LATE_NS`]).
    pub late_frames: usize,
    /// Counter segments (1 for a session without resets or pauses).
    pub segments: usize,
    /// Frames timed.
    #[serde(skip)]
    pub frames: usize,
}

impl ClockSummary {
    /// The summary of several sessions of one device (rates and spreads weighted by frames).
    pub fn merge(parts: &[ClockSummary]) -> Option<ClockSummary> {
        let frames: usize = parts.iter().map(|p| p.frames).sum();
        if frames == 0 {
            return None;
        }
        let w = |f: fn(&ClockSummary) -> f64| {
            parts.iter().map(|p| f(p) * p.frames as f64).sum::<f64>() / frames as f64
        };
        Some(ClockSummary {
            rate_hz: w(|p| p.rate_hz),
            drift_ppm: w(|p| p.drift_ppm),
            jitter_ms: w(|p| p.jitter_ms),
            late_frames: parts.iter().map(|p| p.late_frames).sum(),
            segments: parts.iter().map(|p| p.segments).sum(),
            frames,
        })
    }
}

/// The result of [`fit_clock`].
#[derive(Clone, Debug, PartialEq)]
pub struct ClockFit {
    /// Each frame's device-clock time on the host clock (ns), in the order given.
    pub times_ns: Vec<i64>,
    /// Each frame's arrival delay above its segment's envelope (ms), in the order given.
    pub delay_ms: Vec<f64>,
    /// The summary.
    pub summary: ClockSummary,
}

/// Maps each frame to its device-clock time from `(frame number, host arrival ns)` in arrival
/// order. Returns `None` for an empty input.
pub fn fit_clock(frames: &[(u32, i64)]) -> Option<ClockFit> {
    if frames.is_empty() {
        return None;
    }
    let unwrapped = unwrap(frames);
    let period = period_guess(&unwrapped).unwrap_or(25e6);
    let mut times_ns = vec![0i64; frames.len()];
    let mut delay_ms = vec![0.0; frames.len()];
    let mut parts = Vec::new();
    let mut spreads = Vec::new();
    for range in segments(&unwrapped, period) {
        let seg = &unwrapped[range.clone()];
        let fit = fit_segment(seg, period);
        for (k, i) in range.enumerate() {
            times_ns[i] = fit.times_ns[k];
            delay_ms[i] = fit.delay_ns[k] * 1e-6;
        }
        spreads.extend(fit.delay_ns.iter().map(|d| d - fit.median_ns));
        parts.push(fit.summary(seg.len()));
    }
    let sigma = robust_sigma(&spreads);
    let late_threshold = LATE_NS.max(4.0 * sigma);
    let late_frames = spreads.iter().filter(|&&d| d > late_threshold).count();
    let mut summary = ClockSummary::merge(&parts)?;
    summary.jitter_ms = sigma * 1e-6;
    summary.late_frames = late_frames;
    Some(ClockFit {
        times_ns,
        delay_ms,
        summary,
    })
}

/// `(unwrapped frame number, arrival ns, restart)`: `restart` where the counter went backwards.
fn unwrap(frames: &[(u32, i64)]) -> Vec<(i64, i64, bool)> {
    let mut out = Vec::with_capacity(frames.len());
    let mut offset = 0i64;
    let mut prev: Option<u32> = None;
    for &(f, t) in frames {
        let mut restart = false;
        if let Some(p) = prev
            && f < p
        {
            if p > 0xF000_0000 && f < 0x1000_0000 {
                offset += 1 << 32;
            } else {
                offset = 0;
                restart = true;
            }
        }
        prev = Some(f);
        out.push((offset + i64::from(f), t, restart));
    }
    out
}

/// The median host time per frame step over consecutive distinct frames (ns per frame).
fn period_guess(frames: &[(i64, i64, bool)]) -> Option<f64> {
    let mut steps: Vec<f64> = frames
        .windows(2)
        .filter(|w| !w[1].2 && w[1].0 > w[0].0 && w[1].0 - w[0].0 <= 4)
        .map(|w| (w[1].1 - w[0].1) as f64 / (w[1].0 - w[0].0) as f64)
        .filter(|p| *p > 0.0)
        .collect();
    median(&mut steps)
}

/// Index ranges of the segments: split at counter restarts and at persistent delay steps.
fn segments(frames: &[(i64, i64, bool)], period: f64) -> Vec<std::ops::Range<usize>> {
    let mut cuts = vec![0];
    let mut start = 0;
    for i in 1..=frames.len() {
        if i == frames.len() || frames[i].2 {
            cuts.extend(delay_steps(&frames[start..i], period).map(|k| start + k));
            cuts.push(i);
            start = i;
        }
    }
    cuts.dedup();
    cuts.windows(2).map(|w| w[0]..w[1]).collect()
}

/// Where, inside one counter run, the arrival delay steps persistently by more than [`STEP_NS`].
fn delay_steps(run: &[(i64, i64, bool)], period: f64) -> impl Iterator<Item = usize> {
    let Some(&(x0, t0, _)) = run.first() else {
        return Vec::new().into_iter();
    };
    let d: Vec<f64> = run
        .iter()
        .map(|&(x, t, _)| (t - t0) as f64 - (x - x0) as f64 * period)
        .collect();
    let min = |s: &[f64]| s.iter().copied().fold(f64::INFINITY, f64::min);
    let mut cuts = Vec::new();
    let mut i = STEP_WINDOW;
    while i + STEP_WINDOW <= d.len() {
        let before = min(&d[i - STEP_WINDOW..i]);
        let after = min(&d[i..i + STEP_WINDOW]);
        if (after - before).abs() > STEP_NS {
            // The step itself: the largest jump between neighbours around here.
            let lo = i - STEP_WINDOW + 1;
            let hi = i + STEP_WINDOW;
            let k = (lo..hi)
                .max_by(|&a, &b| {
                    let ja = (d[a] - d[a - 1]).abs();
                    let jb = (d[b] - d[b - 1]).abs();
                    ja.total_cmp(&jb)
                })
                .unwrap_or(i);
            cuts.push(k);
            i = k + STEP_WINDOW;
        } else {
            i += 1;
        }
    }
    cuts.into_iter()
}

struct SegmentFit {
    times_ns: Vec<i64>,
    delay_ns: Vec<f64>,
    median_ns: f64,
    period_ns: f64,
}

impl SegmentFit {
    fn summary(&self, frames: usize) -> ClockSummary {
        let rate_hz = 1e9 / self.period_ns;
        let nominal = rate_hz.round();
        let drift_ppm = if nominal >= 1.0 {
            (rate_hz / nominal - 1.0) * 1e6
        } else {
            0.0
        };
        ClockSummary {
            rate_hz,
            drift_ppm,
            jitter_ms: 0.0,
            late_frames: 0,
            segments: 1,
            frames,
        }
    }
}

/// The lower envelope of one segment, raised by the median delay.
fn fit_segment(seg: &[(i64, i64, bool)], period_guess: f64) -> SegmentFit {
    let (x0, t0) = (seg[0].0, seg[0].1);
    // First arrival of each frame number (the earliest: arrivals keep their order).
    let mut points: Vec<(f64, f64)> = Vec::with_capacity(seg.len());
    for &(x, t, _) in seg {
        let p = ((x - x0) as f64, (t - t0) as f64);
        if points.last().is_none_or(|last| last.0 < p.0) {
            points.push(p);
        }
    }
    let (slope, intercept) = envelope(&points).unwrap_or_else(|| {
        let (x, y) = points[0];
        (period_guess, y - period_guess * x)
    });
    let line = |x: f64| intercept + slope * x;
    let delay_ns: Vec<f64> = seg
        .iter()
        .map(|&(x, t, _)| (t - t0) as f64 - line((x - x0) as f64))
        .collect();
    let median_ns = median(&mut delay_ns.clone()).unwrap_or(0.0);
    let times_ns = seg
        .iter()
        .map(|&(x, _, _)| t0 + (line((x - x0) as f64) + median_ns).round() as i64)
        .collect();
    SegmentFit {
        times_ns,
        delay_ns,
        median_ns,
        period_ns: slope,
    }
}

/// The edge of the lower convex hull of `points` (x strictly increasing) above their mean x:
/// `(slope, intercept)`; `None` with fewer than two points.
fn envelope(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    if points.len() < 2 {
        return None;
    }
    let mut hull: Vec<(f64, f64)> = Vec::new();
    for &p in points {
        while hull.len() >= 2 {
            let (a, b) = (hull[hull.len() - 2], hull[hull.len() - 1]);
            // Keep only left turns (counter-clockwise) for the lower hull.
            let cross = (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0);
            if cross <= 0.0 {
                hull.pop();
            } else {
                break;
            }
        }
        hull.push(p);
    }
    let mean_x = points.iter().map(|p| p.0).sum::<f64>() / points.len() as f64;
    let i = hull
        .windows(2)
        .position(|w| w[1].0 >= mean_x)
        .unwrap_or(hull.len() - 2);
    let (a, b) = (hull[i], hull[i + 1]);
    let slope = (b.1 - a.1) / (b.0 - a.0);
    Some((slope, a.1 - slope * a.0))
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

/// 1.4826 · the median absolute deviation from zero of values already centred on their median.
fn robust_sigma(centred: &[f64]) -> f64 {
    let mut abs: Vec<f64> = centred.iter().map(|d| d.abs()).collect();
    1.4826 * median(&mut abs).unwrap_or(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 40 Hz device running 50 ppm fast, frames from `first`, arrivals `base + extra(k)` late.
    fn device(
        n: usize,
        first: u32,
        extra_ms: impl Fn(usize) -> f64,
    ) -> (Vec<(u32, i64)>, Vec<i64>) {
        let period = 1e9 / (40.0 * (1.0 + 50e-6));
        let mut out = Vec::new();
        let mut truth = Vec::new();
        let mut last = i64::MIN;
        for k in 0..n {
            let t = 1_000_000_000 + (k as f64 * period) as i64;
            let mut a = t + 2_000_000 + (extra_ms(k) * 1e6) as i64;
            a = a.max(last + 1);
            last = a;
            out.push((first.wrapping_add(k as u32), a));
            truth.push(t);
        }
        (out, truth)
    }

    /// Pseudo-random in [0, 1) without a dependency.
    fn hash(k: usize) -> f64 {
        let x = (k as u64)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .rotate_left(17);
        (x.wrapping_mul(0xBF58_476D_1CE4_E5B9) >> 11) as f64 / (1u64 << 53) as f64
    }

    fn bursty(k: usize) -> f64 {
        let u = hash(k);
        if k % 997 == 500 {
            45.0
        } else if u < 0.15 {
            3.0 + 6.0 * hash(k + 77_777)
        } else {
            0.2 * u
        }
    }

    #[test]
    fn the_envelope_ignores_late_frames_and_finds_rate_and_drift() {
        let (frames, truth) = device(4000, 1234, bursty);
        let fit = fit_clock(&frames).unwrap();
        let s = fit.summary;
        assert_eq!(s.segments, 1);
        assert!((s.rate_hz - 40.002).abs() < 1e-4, "{}", s.rate_hz);
        assert!((s.drift_ppm - 50.0).abs() < 3.0, "{}", s.drift_ppm);
        assert!(
            s.late_frames > 400 && s.late_frames < 800,
            "{}",
            s.late_frames
        );
        // Device times are the truth plus one constant (base + median on-time delay).
        let offs: Vec<f64> = fit
            .times_ns
            .iter()
            .zip(&truth)
            .map(|(a, b)| (a - b) as f64 * 1e-6)
            .collect();
        let (lo, hi) = offs
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &o| {
                (l.min(o), h.max(o))
            });
        assert!(hi - lo < 0.25, "spread {lo}..{hi} ms");
        assert!((lo - 2.0).abs() < 0.3, "{lo}");
    }

    #[test]
    fn restarts_wraps_repeats_and_pauses_make_segments() {
        // A wrap: one segment, times continuous.
        let (frames, _) = device(200, u32::MAX - 50, |_| 0.0);
        let fit = fit_clock(&frames).unwrap();
        assert_eq!(fit.summary.segments, 1);
        // A reset half-way: the counter restarts at 0.
        let (mut frames, _) = device(400, 5000, |_| 0.0);
        for (k, f) in frames.iter_mut().enumerate().skip(200) {
            f.0 = (k - 200) as u32;
        }
        let fit = fit_clock(&frames).unwrap();
        assert_eq!(fit.summary.segments, 2);
        assert!((fit.summary.rate_hz - 40.002).abs() < 1e-3);
        // A paused counter: frame numbers continue but 2 s of host time went by.
        let (mut frames, _) = device(400, 5000, |_| 0.0);
        for f in frames.iter_mut().skip(200) {
            f.1 += 2_000_000_000;
        }
        let fit = fit_clock(&frames).unwrap();
        assert_eq!(fit.summary.segments, 2);
        let step = fit.times_ns[200] - fit.times_ns[199];
        assert!((step - 2_025_000_000).abs() < 1_000_000, "{step}");
        // A repeated frame gets the time of its first arrival.
        let (mut frames, _) = device(100, 10, |_| 0.0);
        frames.insert(51, (frames[50].0, frames[50].1 + 3_000_000));
        let fit = fit_clock(&frames).unwrap();
        assert_eq!(fit.times_ns[50], fit.times_ns[51]);
        assert_eq!(fit.summary.late_frames, 1);
        assert!(fit_clock(&[]).is_none());
        let one = fit_clock(&[(7, 100)]).unwrap();
        assert_eq!(one.times_ns, vec![100]);
    }
}
