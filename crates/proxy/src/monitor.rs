//! The live distortion alarm (`emcal proxy --monitor`): a pure state machine fed one corrected
//! frame record at a time, no allocation, no I/O.
//!
//! What it watches ([`MonitorSpec`]): the corrected pose of a sensor fixed in the field
//! (`fixed:0B`), or the relative corrected pose `T_a⁻¹ · T_b` of two sensors on one rigid tool
//! (`pair:0A:0B`). Either should not move; when the field changes (metal arrives) it does.
//!
//! 1. **Reference.** The first [`MonitorOptions::reference_s`] seconds of samples give the
//!    reference pose (mean position; mean rotation as the mean rotation vector about the first
//!    sample) and the noise: the RMS magnitude of the samples' deviation from it, position and
//!    orientation (never below [`MonitorOptions::noise_floor`]).
//! 2. **Filter.** Each later sample's deviation from the reference (position difference, mm; the
//!    rotation vector of `R_ref⁻¹ · R`, degrees) goes through an exponential moving average whose
//!    weight is set from the noise: the filtered noise's RMS is a quarter of the threshold
//!    (`α = 2k² / (1 + k²)`, `k = threshold / (4 σ)`, clamped to `[0.02, 1]`). Quiet sensors get
//!    a fast filter, noisy ones a slow one.
//! 3. **Alarm.** Raised when the filtered deviation exceeds the threshold (position or orientation)
//!    for [`MonitorOptions::raise_after_s`]; cleared (hysteresis) when both stay below
//!    [`MonitorOptions::clear_fraction`] of the threshold for [`MonitorOptions::clear_after_s`].
//!
//! Time is the device's: frame numbers over [`MonitorOptions::frame_rate_hz`] (the Aurora's 40 Hz),
//! so an unpaced virtual device (`emcal sim --rate max`) runs ten minutes of device time in seconds
//! of wall time; a record without frame numbers uses its log time. A repeated frame number is not a
//! new sample; a frame number going backwards (a device reset) starts a new reference. A sample
//! whose correction state (corrected or passed raw) differs from the reference's is skipped: the
//! two are not comparable.

use emcal_log::{AlarmState, Event, FrameRecord, MonitorSpec, ToolSample, ToolStatus};
use emcal_math::field::CvReport;

/// Position (mm) and orientation (degrees) limits of the deviation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Threshold {
    /// mm.
    pub position_mm: f64,
    /// Degrees.
    pub orientation_deg: f64,
}

impl Threshold {
    /// The default from a calibration: twice its cross-validated error (the change the
    /// calibration could not hide in its own error), at least 0.5 mm and 0.25°.
    pub fn from_cross_validation(cv: &CvReport) -> Threshold {
        let (p, r) = cv
            .best_score()
            .map_or((0.0, 0.0), |s| (s.position_mm, s.orientation_deg));
        Threshold {
            position_mm: (2.0 * p).max(0.5),
            orientation_deg: (2.0 * r).max(0.25),
        }
    }
}

/// How the monitor works (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MonitorOptions {
    /// What is watched.
    pub spec: MonitorSpec,
    /// The alarm threshold.
    pub threshold: Threshold,
    /// Seconds of samples that make the reference (default 2).
    pub reference_s: f64,
    /// How long the threshold must be exceeded to raise (default 0.1 s).
    pub raise_after_s: f64,
    /// The clearing level as a fraction of the threshold (default 0.6).
    pub clear_fraction: f64,
    /// How long the deviation must stay below the clearing level to clear (default 1 s).
    pub clear_after_s: f64,
    /// The device's frame rate, for frame numbers to seconds (default 40 Hz).
    pub frame_rate_hz: f64,
    /// The least noise assumed (default 0.02 mm, 0.01°).
    pub noise_floor: Threshold,
}

impl MonitorOptions {
    /// The defaults for `spec` and `threshold`.
    pub fn new(spec: MonitorSpec, threshold: Threshold) -> MonitorOptions {
        MonitorOptions {
            spec,
            threshold,
            reference_s: 2.0,
            raise_after_s: 0.1,
            clear_fraction: 0.6,
            clear_after_s: 1.0,
            frame_rate_hz: 40.0,
            noise_floor: Threshold {
                position_mm: 0.02,
                orientation_deg: 0.01,
            },
        }
    }
}

/// An alarm raised or cleared by one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlarmChange {
    /// Raised or cleared.
    pub state: AlarmState,
    /// Filtered position deviation then (mm).
    pub deviation_mm: f64,
    /// Filtered orientation deviation then (degrees).
    pub deviation_deg: f64,
}

impl AlarmChange {
    /// The `/emcal/events` record of this change.
    pub fn event(&self, spec: MonitorSpec) -> Event {
        Event::DistortionAlarm {
            state: self.state,
            spec,
            deviation_mm: self.deviation_mm,
            deviation_deg: self.deviation_deg,
        }
    }
}

type V3 = [f64; 3];
type Q = [f64; 4];

/// Running mean and sum of squared deviations of a 3-vector (Welford).
#[derive(Debug, Clone, Copy, Default)]
struct Welford {
    n: f64,
    mean: V3,
    m2: f64,
}

impl Welford {
    fn add(&mut self, x: V3) {
        self.n += 1.0;
        let d = sub(x, self.mean);
        for (m, di) in self.mean.iter_mut().zip(d) {
            *m += di / self.n;
        }
        self.m2 += dot(d, sub(x, self.mean));
    }
    /// RMS magnitude of the deviation from the mean.
    fn rms(&self) -> f64 {
        if self.n > 0.0 {
            (self.m2 / self.n).sqrt()
        } else {
            0.0
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Stage {
    /// Collecting the reference from `start_s` on; rotations relative to `q0`.
    Learning {
        start_s: f64,
        q0: Q,
        pos: Welford,
        rot: Welford,
    },
    /// Watching the deviation from the reference.
    Watching {
        t_ref: V3,
        q_ref: Q,
        alpha_p: f64,
        alpha_r: f64,
        f_p: V3,
        f_r: V3,
        since: Option<f64>,
    },
}

/// The distortion monitor (module docs).
#[derive(Debug, Clone)]
pub struct Monitor {
    options: MonitorOptions,
    stage: Option<Stage>,
    /// The correction state of the reference's samples.
    corrected: Option<bool>,
    last_frame: Option<u32>,
    last_log_time: Option<u64>,
    t_s: f64,
    alarm: bool,
    raised: u64,
    deviation: (f64, f64),
}

impl Monitor {
    /// A monitor that has seen nothing yet.
    pub fn new(options: MonitorOptions) -> Monitor {
        Monitor {
            options,
            stage: None,
            corrected: None,
            last_frame: None,
            last_log_time: None,
            t_s: 0.0,
            alarm: false,
            raised: 0,
            deviation: (0.0, 0.0),
        }
    }

    /// Its options.
    pub fn options(&self) -> &MonitorOptions {
        &self.options
    }

    /// Whether the alarm is up.
    pub fn alarm(&self) -> bool {
        self.alarm
    }

    /// How many times the alarm was raised.
    pub fn raised(&self) -> u64 {
        self.raised
    }

    /// Whether the reference is known (the first seconds are over).
    pub fn watching(&self) -> bool {
        matches!(self.stage, Some(Stage::Watching { .. }))
    }

    /// The last filtered deviation (mm, degrees).
    pub fn deviation(&self) -> (f64, f64) {
        self.deviation
    }

    /// One (corrected) frame; the alarm's change, if this sample changed it.
    pub fn feed(&mut self, record: &FrameRecord) -> Option<AlarmChange> {
        let (t, q, frame, corrected) = self.sample(record)?;
        if !self.advance(frame, record.log_time) {
            return None;
        }
        if self.corrected.is_some_and(|c| c != corrected) {
            return None;
        }
        match self.stage {
            None => {
                self.corrected = Some(corrected);
                let mut pos = Welford::default();
                pos.add(t);
                let mut rot = Welford::default();
                rot.add([0.0; 3]);
                self.stage = Some(Stage::Learning {
                    start_s: self.t_s,
                    q0: q,
                    pos,
                    rot,
                });
                None
            }
            Some(Stage::Learning {
                start_s,
                q0,
                mut pos,
                mut rot,
            }) => {
                pos.add(t);
                rot.add(rotvec(mul(conj(q0), q)));
                self.stage = Some(if self.t_s - start_s >= self.options.reference_s {
                    self.watch(q0, &pos, &rot)
                } else {
                    Stage::Learning {
                        start_s,
                        q0,
                        pos,
                        rot,
                    }
                });
                None
            }
            Some(Stage::Watching { .. }) => self.step(t, q),
        }
    }

    /// The reference from the first seconds, and the filter weights from their scatter.
    fn watch(&self, q0: Q, pos: &Welford, rot: &Welford) -> Stage {
        let o = &self.options;
        let sigma_p = pos.rms().max(o.noise_floor.position_mm);
        let sigma_r = rot.rms().to_degrees().max(o.noise_floor.orientation_deg);
        let alpha = |threshold: f64, sigma: f64| {
            let k = threshold / (4.0 * sigma);
            let a = 2.0 * k * k / (1.0 + k * k);
            if a.is_finite() {
                a.clamp(0.02, 1.0)
            } else {
                1.0
            }
        };
        Stage::Watching {
            t_ref: pos.mean,
            q_ref: mul(q0, exp(rot.mean)),
            alpha_p: alpha(o.threshold.position_mm, sigma_p),
            alpha_r: alpha(o.threshold.orientation_deg, sigma_r),
            f_p: [0.0; 3],
            f_r: [0.0; 3],
            since: None,
        }
    }

    /// One sample while watching: filter, compare, raise or clear.
    fn step(&mut self, t: V3, q: Q) -> Option<AlarmChange> {
        let Some(Stage::Watching {
            t_ref,
            q_ref,
            alpha_p,
            alpha_r,
            mut f_p,
            mut f_r,
            mut since,
        }) = self.stage
        else {
            return None;
        };
        let d_p = sub(t, t_ref);
        let d_r = rotvec(mul(conj(q_ref), q)).map(f64::to_degrees);
        for i in 0..3 {
            f_p[i] += alpha_p * (d_p[i] - f_p[i]);
            f_r[i] += alpha_r * (d_r[i] - f_r[i]);
        }
        let (mm, deg) = (norm(f_p), norm(f_r));
        self.deviation = (mm, deg);
        let o = self.options;
        let th = o.threshold;
        let change = if self.alarm {
            let calm = mm < o.clear_fraction * th.position_mm
                && deg < o.clear_fraction * th.orientation_deg;
            self.held(calm, &mut since, o.clear_after_s)
                .then_some(AlarmState::Cleared)
        } else {
            let exceeded = mm > th.position_mm || deg > th.orientation_deg;
            self.held(exceeded, &mut since, o.raise_after_s)
                .then_some(AlarmState::Raised)
        };
        if let Some(state) = change {
            self.alarm = state == AlarmState::Raised;
            self.raised += u64::from(self.alarm);
            since = None;
        }
        self.stage = Some(Stage::Watching {
            t_ref,
            q_ref,
            alpha_p,
            alpha_r,
            f_p,
            f_r,
            since,
        });
        change.map(|state| AlarmChange {
            state,
            deviation_mm: mm,
            deviation_deg: deg,
        })
    }

    /// Whether `condition` has held for `for_s` seconds (`since`: when it began to).
    fn held(&self, condition: bool, since: &mut Option<f64>, for_s: f64) -> bool {
        if !condition {
            *since = None;
            return false;
        }
        let start = *since.get_or_insert(self.t_s);
        self.t_s - start >= for_s
    }

    /// Moves the clock to this sample; false for a repeated frame. A clock going backwards starts
    /// a new reference.
    fn advance(&mut self, frame: Option<u32>, log_time: u64) -> bool {
        let (last_frame, last_log) = (self.last_frame, self.last_log_time);
        self.last_frame = frame;
        self.last_log_time = Some(log_time);
        let dt = match (frame, last_frame, last_log) {
            (Some(f), Some(last), _) => match f.wrapping_sub(last) {
                0 => return false,
                d if d >= 1 << 30 => {
                    self.restart();
                    return true;
                }
                d => f64::from(d) / self.options.frame_rate_hz,
            },
            (None, _, Some(last)) if log_time == last => return false,
            (None, _, Some(last)) if log_time < last => {
                self.restart();
                return true;
            }
            (None, _, Some(last)) => (log_time - last) as f64 * 1e-9,
            _ => 0.0,
        };
        if dt.is_finite() {
            self.t_s += dt;
        }
        true
    }

    fn restart(&mut self) {
        self.stage = None;
        self.corrected = None;
    }

    /// The watched pose of `record` (position, quaternion), its frame number and whether it was
    /// corrected; `None` when a watched tool is not an ok, in-volume sample.
    fn sample(&self, record: &FrameRecord) -> Option<(V3, Q, Option<u32>, bool)> {
        let find = |h: u8| {
            record
                .tools()
                .iter()
                .find(|s| s.handle == h && usable(s))
                .copied()
        };
        match self.options.spec {
            MonitorSpec::Fixed(h) => {
                let s = find(h)?;
                Some((s.t, unit(s.q)?, s.frame, s.corrected == Some(true)))
            }
            MonitorSpec::Pair(a, b) => {
                let (a, b) = (find(a)?, find(b)?);
                let qa = unit(a.q)?;
                let t = rotate(conj(qa), sub(b.t, a.t));
                let q = mul(conj(qa), unit(b.q)?);
                let corrected = a.corrected == Some(true) && b.corrected == Some(true);
                Some((t, q, a.frame.or(b.frame), corrected))
            }
        }
    }
}

fn usable(s: &ToolSample) -> bool {
    s.status == ToolStatus::Ok && !s.out_of_volume
}

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}

/// The unit quaternion (scalar first) of `q`, or `None` for a degenerate one.
fn unit(q: Q) -> Option<Q> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    (n.is_finite() && n > 1e-9).then(|| q.map(|v| v / n))
}

fn conj(q: Q) -> Q {
    [q[0], -q[1], -q[2], -q[3]]
}

fn mul(a: Q, b: Q) -> Q {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

fn rotate(q: Q, v: V3) -> V3 {
    let r = mul(mul(q, [0.0, v[0], v[1], v[2]]), conj(q));
    [r[1], r[2], r[3]]
}

/// The rotation vector (radians) of a unit quaternion, the short way round.
fn rotvec(q: Q) -> V3 {
    let (w, v) = if q[0] < 0.0 {
        (-q[0], [-q[1], -q[2], -q[3]])
    } else {
        (q[0], [q[1], q[2], q[3]])
    };
    let s = norm(v);
    if s < 1e-12 {
        return v.map(|x| 2.0 * x);
    }
    let angle = 2.0 * s.atan2(w);
    v.map(|x| x / s * angle)
}

/// The unit quaternion of a rotation vector (radians).
fn exp(r: V3) -> Q {
    let angle = norm(r);
    if angle < 1e-12 {
        return [1.0, r[0] / 2.0, r[1] / 2.0, r[2] / 2.0];
    }
    let (s, c) = (angle / 2.0).sin_cos();
    [c, r[0] / angle * s, r[1] / angle * s, r[2] / angle * s]
}

#[cfg(test)]
mod tests;
