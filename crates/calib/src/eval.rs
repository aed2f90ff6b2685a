//! Evaluation of a calibration on a validation log: the paper's Table 2 (`interfaces.md`,
//! "emcal eval").
//!
//! Every usable EM frame is paired with the reference interpolated at `t − latency` (the
//! calibration's latency), its truth is `F_A⁻¹ · F_OT · F_B` through the calibration's own
//! registration (`method.md` [34-35]), and its error is measured before and after the correction the
//! proxy would apply. Frames the correction leaves raw (outside the box, over the safety bound)
//! count at their raw error and are counted in `frames_outside` / `frames_bound_exceeded`.

use emcal_math::calibration::Calibration;
use emcal_math::correction::{Corrector, Outcome};
use emcal_math::field::error_of;
use emcal_math::registration::{SensorKind, truth_pose};
use emcal_math::{Pose, Session, pair_at_latency};
use serde::Serialize;

use crate::clock::Timing;
use crate::logs::LogData;
use crate::pairing::Pairing;
use crate::tracks::REFERENCE_GAP;
use crate::{Error, Result};

/// Error magnitudes of the evaluated frames, frame by frame.
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    /// Position error before correction, per frame (mm).
    pub position_before: Vec<f64>,
    /// Position error after correction (raw for uncorrected frames), per frame (mm).
    pub position_after: Vec<f64>,
    /// Orientation error before, per frame (degrees).
    pub orientation_before: Vec<f64>,
    /// Orientation error after, per frame (degrees).
    pub orientation_after: Vec<f64>,
    /// Frames left raw because they lie outside the calibrated box.
    pub frames_outside: usize,
    /// Frames left raw because the correction exceeded the safety bound.
    pub frames_bound_exceeded: usize,
    /// Frames left raw because the sensor axis lies outside the calibrated axes.
    pub frames_outside_orientations: usize,
    /// Per frame: whether the correction was applied.
    pub corrected: Vec<bool>,
    /// Per frame: the measured EM position (mm), for per-region figures (`emcal check`).
    pub positions: Vec<[f64; 3]>,
    /// Per frame: the measured sensor axis (`R · ẑ`, `emcal_math::field::sensor_axis`), where
    /// the expected error of an orientation-aware model is evaluated.
    pub axes: Vec<[f64; 3]>,
}

/// Percentiles of one error distribution.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 95th percentile.
    pub p95: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest value.
    pub max: f64,
}

impl Percentiles {
    fn of(v: &[f64]) -> Percentiles {
        Percentiles {
            p50: quantile(v, 0.5),
            p90: quantile(v, 0.9),
            p95: quantile(v, 0.95),
            p99: quantile(v, 0.99),
            max: quantile(v, 1.0),
        }
    }
}

/// Percentiles before and after correction.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BeforeAfter {
    /// Before correction.
    pub original: Percentiles,
    /// After correction.
    pub corrected: Percentiles,
}

/// One row of Table 2: mean error before and after correction.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Figure {
    /// Mean before correction.
    pub original: f64,
    /// Mean after correction.
    pub corrected: f64,
    /// `100 · (1 − corrected / original)` (0 when there is no error before).
    pub improvement_pct: f64,
    /// The distributions' percentiles.
    pub percentiles: BeforeAfter,
}

impl Figure {
    /// The figure of errors before and after correction.
    pub fn new(before: &[f64], after: &[f64]) -> Figure {
        let (o, c) = (mean(before), mean(after));
        Figure {
            original: o,
            corrected: c,
            improvement_pct: if o > 0.0 { 100.0 * (1.0 - c / o) } else { 0.0 },
            percentiles: BeforeAfter {
                original: Percentiles::of(before),
                corrected: Percentiles::of(after),
            },
        }
    }
}

/// The figures on the frames the correction was applied to (inside the box).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CorrectedFrames {
    /// Frames corrected.
    pub frames: usize,
    /// Position error (mm).
    pub position_error_mm: Figure,
    /// Orientation error (degrees).
    pub orientation_error_deg: Figure,
}

/// The result of `emcal eval` (its `--json` object, `interfaces.md`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EvalReport {
    /// Position error (mm), every frame.
    pub position_error_mm: Figure,
    /// Orientation error (degrees), every frame.
    pub orientation_error_deg: Figure,
    /// Frames evaluated.
    pub frames: usize,
    /// Frames left raw outside the calibrated box.
    pub frames_outside: usize,
    /// Frames left raw over the safety bound.
    pub frames_bound_exceeded: usize,
    /// Frames left raw with a sensor axis outside the calibrated axes (orientation-aware models;
    /// in the JSON only when not zero, so position-only reports keep the contract's keys).
    #[serde(skip_serializing_if = "is_zero")]
    pub frames_outside_orientations: usize,
    /// The same figures on the corrected frames only.
    pub corrected_frames: CorrectedFrames,
    /// How often the calibration's expected error bounded the actual error (when it has one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub expected_error_coverage: Option<crate::coverage::ExpectedCoverage>,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl EvalReport {
    /// The fraction of the frames outside the calibrated box (0 without frames).
    pub fn outside_fraction(&self) -> f64 {
        if self.frames > 0 {
            self.frames_outside as f64 / self.frames as f64
        } else {
            0.0
        }
    }
}

fn angle_deg(a: &Pose, b: &Pose) -> f64 {
    a.rotation.angle_to(&b.rotation).to_degrees()
}

/// The orientation error of a sensor of this kind: the rotation's angle, or a 5DOF sensor's axis
/// angle (its reported roll is arbitrary).
fn orientation_error_deg(kind: SensorKind, measured: &Pose, truth: &Pose) -> f64 {
    match kind {
        SensorKind::SixDof => angle_deg(measured, truth),
        SensorKind::FiveDof => {
            let z = nalgebra::Vector3::z();
            (measured.rotation * z)
                .angle(&(truth.rotation * z))
                .to_degrees()
        }
    }
}

/// Evaluates a calibration on sessions, frame by frame: errors against the reference before and
/// after correction (the sessions of the calibration's own EM sensor, `pairing.em_tool`).
pub fn evaluate_frames(
    calibration: &Calibration,
    corrector: &Corrector,
    sessions: &[Session],
) -> Result<Evaluation> {
    let pairing = crate::calibfile::pairing(calibration)?;
    let kind = calibration
        .sensor_kind(&calibration.pairing.em_tool)
        .unwrap_or_default();
    evaluate_sensor_frames(calibration, corrector, sessions, pairing.em_tool, kind)
}

/// [`evaluate_frames`] of the sessions of EM sensor `em_tool`, of this kind: its truth through its
/// own `F_B` ([`crate::calibfile::f_b_of`]); a 5DOF sensor corrected as the proxy corrects it
/// ([`Corrector::correct_5dof`]) and its orientation error the axis angle.
pub fn evaluate_sensor_frames(
    calibration: &Calibration,
    corrector: &Corrector,
    sessions: &[Session],
    em_tool: u8,
    kind: SensorKind,
) -> Result<Evaluation> {
    let (f_a, _) = crate::calibfile::registration(calibration)?;
    let f_b = crate::calibfile::f_b_of(calibration, em_tool)?;
    let pairs = pair_at_latency(sessions, calibration.latency_ms, REFERENCE_GAP);
    let mut ev = Evaluation::default();
    for (_, _, pair) in &pairs {
        let truth = truth_pose(&f_a, &f_b, &pair.reference);
        let before = error_of(&pair.em, &truth);
        let (corrected, outcome) = match kind {
            SensorKind::SixDof => corrector.correct(&pair.em),
            SensorKind::FiveDof => corrector.correct_5dof(&pair.em),
        };
        let after = match outcome {
            Outcome::Corrected | Outcome::Tapered => corrected,
            Outcome::OutsideBox => {
                ev.frames_outside += 1;
                pair.em
            }
            Outcome::BoundExceeded => {
                ev.frames_bound_exceeded += 1;
                pair.em
            }
            Outcome::OutsideOrientations => {
                ev.frames_outside_orientations += 1;
                pair.em
            }
            _ => pair.em,
        };
        ev.position_before.push(before.e.norm());
        ev.orientation_before
            .push(orientation_error_deg(kind, &pair.em, &truth));
        ev.position_after
            .push((after.translation.vector - truth.translation.vector).norm());
        ev.orientation_after
            .push(orientation_error_deg(kind, &after, &truth));
        ev.corrected.push(outcome == Outcome::Corrected);
        ev.positions.push(pair.em.translation.vector.into());
        ev.axes
            .push(emcal_math::field::sensor_axis(&pair.em.rotation).into());
    }
    if ev.position_before.is_empty() {
        return Err(Error::NothingToEvaluate {
            latency_ms: calibration.latency_ms,
        });
    }
    Ok(ev)
}

/// Evaluates a calibration on sessions: Table 2.
pub fn evaluate(
    calibration: &Calibration,
    corrector: &Corrector,
    sessions: &[Session],
) -> Result<EvalReport> {
    let ev = evaluate_frames(calibration, corrector, sessions)?;
    Ok(report_with_coverage(calibration, &ev))
}

/// Table 2 of evaluated frames, with the expected error's coverage when the calibration has one.
fn report_with_coverage(calibration: &Calibration, ev: &Evaluation) -> EvalReport {
    let mut report = ev.report();
    report.expected_error_coverage =
        (calibration.expected_error.as_ref()).and_then(|m| crate::coverage::coverage(ev, m));
    report
}

/// Evaluates a calibration on one validation log under a pairing, its frames timed by the
/// devices' clocks as `emcal fit` times them by default ([`Timing::Device`]).
pub fn evaluate_log(
    calibration: &Calibration,
    corrector: &Corrector,
    log: &LogData,
    pairing: &Pairing,
) -> Result<EvalReport> {
    evaluate_log_timed(calibration, corrector, log, pairing, Timing::Device)
}

/// [`evaluate_log`] with the frames timed as `timing` says.
pub fn evaluate_log_timed(
    calibration: &Calibration,
    corrector: &Corrector,
    log: &LogData,
    pairing: &Pairing,
    timing: Timing,
) -> Result<EvalReport> {
    let mut timed = [log.clone()];
    crate::clock::retime(&mut timed, timing);
    let [log] = &timed;
    let session = crate::tracks::session(log, pairing)?;
    let ev = evaluate_sensor_frames(
        calibration,
        corrector,
        &[session],
        pairing.em_tool,
        pairing.em_kind,
    )?;
    Ok(report_with_coverage(calibration, &ev))
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The `q`-quantile (0..=1) of a sample by linear interpolation (NaN without finite values).
pub fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    let u = pos - lo as f64;
    match (s.get(lo), s.get(hi)) {
        (Some(a), Some(b)) => a * (1.0 - u) + b * u,
        _ => f64::NAN,
    }
}

impl Evaluation {
    /// Table 2 of these frames (the `--json` object).
    pub fn report(&self) -> EvalReport {
        let only = |v: &[f64]| self.only_corrected(v);
        EvalReport {
            position_error_mm: Figure::new(&self.position_before, &self.position_after),
            orientation_error_deg: Figure::new(&self.orientation_before, &self.orientation_after),
            frames: self.position_before.len(),
            frames_outside: self.frames_outside,
            frames_bound_exceeded: self.frames_bound_exceeded,
            frames_outside_orientations: self.frames_outside_orientations,
            corrected_frames: CorrectedFrames {
                frames: self.corrected.iter().filter(|c| **c).count(),
                position_error_mm: Figure::new(
                    &only(&self.position_before),
                    &only(&self.position_after),
                ),
                orientation_error_deg: Figure::new(
                    &only(&self.orientation_before),
                    &only(&self.orientation_after),
                ),
            },
            expected_error_coverage: None,
        }
    }

    fn only_corrected(&self, v: &[f64]) -> Vec<f64> {
        v.iter()
            .zip(&self.corrected)
            .filter(|(_, c)| **c)
            .map(|(x, _)| *x)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate() {
        let v = [4.0, 1.0, 3.0, 2.0, f64::NAN];
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 4.0);
        assert!((quantile(&v, 0.5) - 2.5).abs() < 1e-12);
        assert!(quantile(&[], 0.5).is_nan());
    }

    #[test]
    fn figures_and_improvement() {
        let f = Figure::new(&[2.0, 2.0], &[0.5, 0.5]);
        assert!((f.improvement_pct - 75.0).abs() < 1e-12);
        assert_eq!(f.original, 2.0);
        assert_eq!(f.percentiles.corrected.max, 0.5);
    }

    #[test]
    fn the_report_serializes_to_the_contract_keys() {
        let ev = Evaluation {
            position_before: vec![2.0, 1.0],
            position_after: vec![0.5, 1.0],
            orientation_before: vec![0.5, 0.4],
            orientation_after: vec![0.1, 0.4],
            frames_outside: 1,
            frames_bound_exceeded: 0,
            frames_outside_orientations: 0,
            corrected: vec![true, false],
            positions: vec![[0.0; 3]; 2],
            axes: vec![[0.0, 0.0, 1.0]; 2],
        };
        let v = serde_json::to_value(ev.report()).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            [
                "corrected_frames",
                "frames",
                "frames_bound_exceeded",
                "frames_outside",
                "orientation_error_deg",
                "position_error_mm",
            ]
        );
        assert_eq!(v["frames"], 2);
        assert_eq!(v["corrected_frames"]["frames"], 1);
        assert_eq!(v["position_error_mm"]["original"], 1.5);
        assert_eq!(
            v["position_error_mm"]["percentiles"]["corrected"]["max"],
            1.0
        );
        assert_eq!(v["corrected_frames"]["position_error_mm"]["corrected"], 0.5);
    }
}
