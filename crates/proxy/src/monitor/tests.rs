use emcal_log::{AlarmState, FrameRecord, MonitorSpec, ToolSample};

use super::*;

/// A deterministic normal deviate stream (xorshift + Box-Muller), so the tests need no RNG crate.
struct Noise(u64);

impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
    fn v3(&mut self, sigma: f64) -> V3 {
        [
            self.normal() * sigma,
            self.normal() * sigma,
            self.normal() * sigma,
        ]
    }
}

fn tool(handle: u8, q: Q, t: V3, frame: u32) -> ToolSample {
    ToolSample::ok(handle, q, t, 0.1, 0x31, frame).with_correction(true, None)
}

fn options(spec: MonitorSpec) -> MonitorOptions {
    let threshold = Threshold {
        position_mm: 0.5,
        orientation_deg: 0.5,
    };
    MonitorOptions::new(spec, threshold)
}

/// A fixed sensor at 40 Hz for `seconds`, its pose offset by `offset(t)` (mm, rotation vector in
/// degrees); every change the monitor reports with its time.
fn run_fixed(seconds: f64, offset: impl Fn(f64) -> (V3, V3)) -> (Monitor, Vec<(f64, AlarmChange)>) {
    let mut m = Monitor::new(options(MonitorSpec::Fixed(0x0B)));
    let mut noise = Noise(0x9E37_79B9_7F4A_7C15);
    let base_q = unit([0.9, 0.1, -0.3, 0.2]).unwrap();
    let mut changes = Vec::new();
    let frames = (seconds * 40.0) as u32;
    for k in 0..frames {
        let t_s = f64::from(k) / 40.0;
        let (dp, dr) = offset(t_s);
        let n_r = noise.v3(0.03_f64.to_radians());
        let r = [dr[0].to_radians(), dr[1].to_radians(), dr[2].to_radians()];
        let q = mul(mul(base_q, exp(r)), exp(n_r));
        let n_p = noise.v3(0.08);
        let t = [
            12.0 + dp[0] + n_p[0],
            -30.0 + dp[1] + n_p[1],
            -220.0 + dp[2] + n_p[2],
        ];
        let mut rec = FrameRecord::new(u64::from(k) * 25_000_000);
        rec.push(tool(0x0B, q, t, 1000 + k)).unwrap();
        if let Some(c) = m.feed(&rec) {
            changes.push((t_s, c));
        }
    }
    (m, changes)
}

#[test]
fn ten_quiet_minutes_raise_nothing() {
    let (m, changes) = run_fixed(600.0, |_| ([0.0; 3], [0.0; 3]));
    assert!(m.watching());
    assert!(changes.is_empty(), "{changes:?}");
    let (mm, deg) = m.deviation();
    assert!(mm < 0.25 && deg < 0.25, "{mm} {deg}");
}

#[test]
fn a_one_mm_step_raises_within_half_a_second_and_clears_with_hysteresis() {
    let (m, changes) = run_fixed(20.0, |t| {
        let on = (5.0..12.0).contains(&t);
        (
            [if on { 0.6 } else { 0.0 }, if on { 0.8 } else { 0.0 }, 0.0],
            [0.0; 3],
        )
    });
    assert_eq!(changes.len(), 2, "{changes:?}");
    let (t_up, up) = changes[0];
    assert_eq!(up.state, AlarmState::Raised);
    assert!(t_up >= 5.0 && t_up - 5.0 <= 0.5, "raised at {t_up}");
    assert!(up.deviation_mm > 0.5, "{up:?}");
    let (t_down, down) = changes[1];
    assert_eq!(down.state, AlarmState::Cleared);
    // Cleared only after the deviation stayed below 0.6 of the threshold for 1 s.
    assert!((13.0..13.6).contains(&t_down), "cleared at {t_down}");
    assert_eq!(m.raised(), 1);
    assert!(!m.alarm());
    let event = up.event(MonitorSpec::Fixed(0x0B));
    assert!(matches!(
        event,
        Event::DistortionAlarm {
            state: AlarmState::Raised,
            ..
        }
    ));
}

#[test]
fn a_one_degree_turn_raises_and_a_sub_threshold_shift_does_not() {
    let (_, changes) = run_fixed(10.0, |t| {
        ([0.0; 3], [0.0, 0.0, if t > 5.0 { 1.0 } else { 0.0 }])
    });
    assert_eq!(changes.len(), 1, "{changes:?}");
    assert!(changes[0].0 - 5.0 <= 0.5);
    let (_, changes) = run_fixed(10.0, |t| {
        ([if t > 5.0 { 0.25 } else { 0.0 }, 0.0, 0.0], [0.0; 3])
    });
    assert!(changes.is_empty(), "{changes:?}");
}

#[test]
fn repeated_frames_are_one_sample_and_a_reset_starts_a_new_reference() {
    let mut m = Monitor::new(options(MonitorSpec::Fixed(0x0B)));
    let q = [1.0, 0.0, 0.0, 0.0];
    for k in 0..200u32 {
        let mut rec = FrameRecord::new(0);
        rec.push(tool(0x0B, q, [0.0, 0.0, -200.0], 500 + k / 2))
            .unwrap();
        assert!(m.feed(&rec).is_none());
    }
    // 100 distinct frames at 40 Hz: 2.5 s, the reference is known.
    assert!(m.watching());
    // The device restarts its frame counter somewhere else: a new reference, no alarm.
    for k in 0..200u32 {
        let mut rec = FrameRecord::new(0);
        rec.push(tool(0x0B, q, [5.0, 0.0, -200.0], k)).unwrap();
        assert!(m.feed(&rec).is_none(), "frame {k}");
    }
    assert!(m.watching() && !m.alarm());
}

#[test]
fn a_pair_watches_the_relative_pose_of_a_moving_tool() {
    let mut m = Monitor::new(options(MonitorSpec::Pair(0x0A, 0x0B)));
    let mut raised_at = None;
    for k in 0..400u32 {
        let t_s = f64::from(k) / 40.0;
        // The tool moves and turns; sensor B sits 20 mm along the tool's x axis from A.
        let q = exp([0.3 * t_s.sin(), 0.2 * t_s, -0.1]);
        let a = [50.0 * t_s.cos(), 40.0 * t_s.sin(), -250.0 + 10.0 * t_s];
        let shift = if t_s > 6.0 { 1.0 } else { 0.0 };
        let ab = rotate(q, [20.0 + shift, 0.0, 0.0]);
        let b = [a[0] + ab[0], a[1] + ab[1], a[2] + ab[2]];
        let mut rec = FrameRecord::new(0);
        rec.push(tool(0x0A, q, a, k)).unwrap();
        rec.push(tool(0x0B, q, b, k)).unwrap();
        if let Some(c) = m.feed(&rec) {
            assert_eq!(c.state, AlarmState::Raised);
            raised_at.get_or_insert(t_s);
        }
    }
    let t = raised_at.expect("the pair's 1 mm change raises the alarm");
    assert!(t > 6.0 && t - 6.0 <= 0.5, "{t}");
}

#[test]
fn missing_or_uncorrected_samples_are_not_compared() {
    let mut m = Monitor::new(options(MonitorSpec::Fixed(0x0B)));
    let q = [1.0, 0.0, 0.0, 0.0];
    for k in 0..400u32 {
        let mut rec = FrameRecord::new(0);
        let t = [0.0, 0.0, -200.0];
        let sample = match k % 3 {
            0 if k > 100 => ToolSample::missing(0x0B, 0x31, k),
            1 if k > 100 => ToolSample::ok(0x0B, q, [9.0, 0.0, -200.0], 0.1, 0x31, k)
                .with_correction(false, None),
            _ => tool(0x0B, q, t, k),
        };
        rec.push(sample).unwrap();
        assert!(m.feed(&rec).is_none(), "frame {k}");
    }
}

#[test]
fn the_default_threshold_follows_the_cross_validation() {
    let cv = CvReport {
        folds: 5,
        samples: 100,
        uncorrected_position_mm: 2.0,
        uncorrected_orientation_deg: 0.6,
        scores: vec![emcal_math::field::CvScore {
            spec: emcal_math::ModelSpec::Bernstein { degree: 3 },
            position_mm: 0.4,
            orientation_deg: 0.05,
            parameters: 20,
        }],
        best: emcal_math::ModelSpec::Bernstein { degree: 3 },
    };
    let th = Threshold::from_cross_validation(&cv);
    assert!((th.position_mm - 0.8).abs() < 1e-12);
    assert!((th.orientation_deg - 0.25).abs() < 1e-12);
}
