//! `emcal check`: whether a calibration still holds, from a short verification recording (a
//! minute of poses through the working volume, recorded as for a calibration).
//!
//! Every frame is evaluated as `emcal eval` does ([`crate::eval::evaluate_frames`]: the error after
//! correction against the reference through the calibration's own registration). The frames the
//! correction was applied to are put in the eight octants of the calibration's box (named by the
//! side of its centre: `"x+ y- z+"`); each octant with at least [`MIN_REGION_FRAMES`] frames is a
//! region, judged by its mean error against the limits. The calibration holds when the mean error
//! over all corrected frames and that of every region are within the limits (`--max-error`;
//! default [`Limits::from_cross_validation`]). Frames outside the box (passed raw) are not judged.

use emcal_math::Session;
use emcal_math::calibration::Calibration;
use emcal_math::correction::Corrector;
use emcal_math::field::CvReport;
use serde::Serialize;

use crate::clock::Timing;
use crate::eval::{Evaluation, evaluate_frames};
use crate::logs::LogData;
use crate::pairing::Pairing;
use crate::{Error, Result};

/// The fewest corrected frames an octant needs to be judged.
pub const MIN_REGION_FRAMES: usize = 20;

/// Position (mm) and orientation (degrees) limits: `--max-error`, `--monitor-threshold`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Limits {
    /// mm.
    pub position_mm: f64,
    /// Degrees.
    pub orientation_deg: f64,
}

impl Limits {
    /// The default limits of a calibration: its cross-validated mean error doubled, and at least
    /// 0.3 mm and 0.15° above it (a verification recording's own noise and latency).
    pub fn from_cross_validation(cv: &CvReport) -> Limits {
        let (p, r) = cv
            .best_score()
            .map_or((0.0, 0.0), |s| (s.position_mm, s.orientation_deg));
        Limits {
            position_mm: (2.0 * p).max(p + 0.3),
            orientation_deg: (2.0 * r).max(r + 0.15),
        }
    }
}

/// Parses `MM,DEG` (two finite numbers > 0), for the command line.
pub fn parse_limits(text: &str) -> std::result::Result<Limits, String> {
    let bad = || format!("`{text}` is not MM,DEG (two numbers > 0, e.g. 0.5,0.3)");
    let (mm, deg) = text.split_once(',').ok_or_else(bad)?;
    let num = |s: &str| {
        s.trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && *v > 0.0)
    };
    Ok(Limits {
        position_mm: num(mm).ok_or_else(bad)?,
        orientation_deg: num(deg).ok_or_else(bad)?,
    })
}

/// One judged region.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RegionCheck {
    /// The octant, by the side of the box's centre on each axis (`"x+ y- z+"`).
    pub name: String,
    /// The octant's centre (mm, field-generator coordinates).
    pub centre_mm: [f64; 3],
    /// Corrected frames in it.
    pub frames: usize,
    /// Their mean position error after correction (mm).
    pub position_error_mm: f64,
    /// Their mean orientation error after correction (degrees).
    pub orientation_error_deg: f64,
    /// Whether both are within the limits.
    pub holds: bool,
}

/// The result of `emcal check` (its `--json` object, `interfaces.md`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CheckReport {
    /// Whether the calibration still holds (overall and in every region).
    pub holds: bool,
    /// Mean position error after correction over the corrected frames (mm).
    pub position_error_mm: f64,
    /// Mean orientation error after correction over the corrected frames (degrees).
    pub orientation_error_deg: f64,
    /// The judged regions, worst position error first.
    pub regions: Vec<RegionCheck>,
}

impl CheckReport {
    /// The regions that fail.
    pub fn failing(&self) -> impl Iterator<Item = &RegionCheck> {
        self.regions.iter().filter(|r| !r.holds)
    }
}

/// Checks a calibration on sessions against `limits` (default: the calibration's).
pub fn check(
    calibration: &Calibration,
    corrector: &Corrector,
    sessions: &[Session],
    limits: Option<Limits>,
) -> Result<CheckReport> {
    let limits =
        limits.unwrap_or_else(|| Limits::from_cross_validation(&calibration.cross_validation));
    let ev = evaluate_frames(calibration, corrector, sessions)?;
    let b = calibration.fit_summary.bounds;
    let centre = [0, 1, 2].map(|i| 0.5 * (b.min[i] + b.max[i]));
    judge(
        &ev,
        centre,
        [0, 1, 2].map(|i| b.max[i] - b.min[i]),
        limits,
        calibration.latency_ms,
    )
}

/// Checks a calibration on one verification log under a pairing, timed by the devices' clocks.
pub fn check_log(
    calibration: &Calibration,
    corrector: &Corrector,
    log: &LogData,
    pairing: &Pairing,
    limits: Option<Limits>,
) -> Result<CheckReport> {
    let mut timed = [log.clone()];
    crate::clock::retime(&mut timed, Timing::Device);
    let [log] = &timed;
    let session = crate::tracks::session(log, pairing)?;
    check(calibration, corrector, &[session], limits)
}

/// Per-octant sums: frames, position and orientation error.
type Sums = [(usize, f64, f64); 8];

fn judge(
    ev: &Evaluation,
    centre: [f64; 3],
    size: [f64; 3],
    limits: Limits,
    latency_ms: f64,
) -> Result<CheckReport> {
    let mut sums: Sums = [(0, 0.0, 0.0); 8];
    let (mut n, mut sp, mut sr) = (0usize, 0.0, 0.0);
    for (i, p) in ev.positions.iter().enumerate() {
        if !ev.corrected.get(i).copied().unwrap_or(false) {
            continue;
        }
        let (e, r) = (
            ev.position_after.get(i).copied().unwrap_or(0.0),
            ev.orientation_after.get(i).copied().unwrap_or(0.0),
        );
        let octant = (0..3).fold(0, |o, k| o | (usize::from(p[k] >= centre[k]) << k));
        if let Some(s) = sums.get_mut(octant) {
            *s = (s.0 + 1, s.1 + e, s.2 + r);
        }
        (n, sp, sr) = (n + 1, sp + e, sr + r);
    }
    if n == 0 {
        return Err(Error::NothingToEvaluate { latency_ms });
    }
    let within = |p: f64, r: f64| p <= limits.position_mm && r <= limits.orientation_deg;
    let mut regions: Vec<RegionCheck> = sums
        .iter()
        .enumerate()
        .filter(|(_, s)| s.0 >= MIN_REGION_FRAMES)
        .map(|(octant, &(frames, p, r))| {
            let side = |k: usize| octant >> k & 1 == 1;
            let (p, r) = (p / frames as f64, r / frames as f64);
            RegionCheck {
                name: (0..3)
                    .map(|k| format!("{}{}", ["x", "y", "z"][k], if side(k) { '+' } else { '-' }))
                    .collect::<Vec<_>>()
                    .join(" "),
                centre_mm: [0, 1, 2]
                    .map(|k| centre[k] + if side(k) { 0.25 } else { -0.25 } * size[k]),
                frames,
                position_error_mm: p,
                orientation_error_deg: r,
                holds: within(p, r),
            }
        })
        .collect();
    regions.sort_by(|a, b| b.position_error_mm.total_cmp(&a.position_error_mm));
    let (p, r) = (sp / n as f64, sr / n as f64);
    Ok(CheckReport {
        holds: within(p, r) && regions.iter().all(|g| g.holds),
        position_error_mm: p,
        orientation_error_deg: r,
        regions,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(points: &[([f64; 3], f64)]) -> Evaluation {
        Evaluation {
            position_after: points.iter().map(|p| p.1).collect(),
            orientation_after: vec![0.05; points.len()],
            corrected: vec![true; points.len()],
            positions: points.iter().map(|p| p.0).collect(),
            ..Evaluation::default()
        }
    }

    const LIMITS: Limits = Limits {
        position_mm: 0.5,
        orientation_deg: 0.3,
    };

    #[test]
    fn a_bad_octant_fails_by_name_and_the_rest_hold() {
        let mut pts = Vec::new();
        for i in 0..400 {
            let f = f64::from(i);
            let p = [
                (f * 7.3) % 200.0 - 100.0,
                (f * 3.1) % 200.0 - 100.0,
                (f * 5.7) % 200.0 - 350.0,
            ];
            let bad = p[0] >= 0.0 && p[1] >= 0.0 && p[2] >= -250.0;
            pts.push((p, if bad { 2.0 } else { 0.2 }));
        }
        let ev = frames(&pts);
        let report = judge(&ev, [0.0, 0.0, -250.0], [200.0; 3], LIMITS, 0.0).unwrap();
        assert!(!report.holds);
        let failing: Vec<&str> = report.failing().map(|r| r.name.as_str()).collect();
        assert_eq!(failing, ["x+ y+ z+"]);
        assert_eq!(report.regions[0].centre_mm, [50.0, 50.0, -200.0]);
        let good: Vec<_> = pts.iter().map(|(p, _)| (*p, 0.2)).collect();
        let report = judge(&frames(&good), [0.0, 0.0, -250.0], [200.0; 3], LIMITS, 0.0).unwrap();
        assert!(report.holds && report.regions.len() == 8, "{report:?}");
        let json = serde_json::to_value(&report).unwrap();
        let keys: Vec<&str> = json
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        assert_eq!(
            keys,
            [
                "holds",
                "orientation_error_deg",
                "position_error_mm",
                "regions"
            ]
        );
    }

    #[test]
    fn limits_parse_and_refuse() {
        assert_eq!(
            parse_limits("0.5,0.3"),
            Ok(Limits {
                position_mm: 0.5,
                orientation_deg: 0.3
            })
        );
        for bad in [
            "", "0.5", "0.5,", "a,b", "-1,0.3", "0,0.3", "inf,1", "1,2,3",
        ] {
            assert!(parse_limits(bad).is_err(), "{bad}");
        }
        assert!(judge(&Evaluation::default(), [0.0; 3], [1.0; 3], LIMITS, 1.0).is_err());
    }
}
