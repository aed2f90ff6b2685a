//! `emcal eval`: the paper's Table 2 on a validation log (`interfaces.md`, "emcal eval").
//!
//! Every usable EM frame of the log is paired with the reference interpolated at `t − latency` (the
//! calibration's latency), its truth is `F_A⁻¹ · F_OT · F_B` through the calibration's own
//! registration (`method.md` [34-35]), and its error is measured before and after the correction the
//! proxy would apply. Frames the correction leaves raw (outside the box, over the safety bound)
//! count at their raw error and are counted in `frames_outside` / `frames_bound_exceeded`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::bail;
use emcal_math::correction::{Corrector, Outcome};
use emcal_math::field::error_of;
use emcal_math::registration::truth_pose;
use emcal_math::{Pose, calibration::Calibration};
use emcal_math::{Session, pair_at_latency};
use serde_json::json;

use crate::cmd::fit::MAX_GAP_NS;
use crate::data::{self, Pairing, PairingArgs};

/// Flags of `emcal eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The validation log (MCAP with /aurora/frames and /reference/frames), not used for the fit.
    #[arg(value_name = "LOG.mcap")]
    pub log: PathBuf,
    /// The calibration file made by `emcal fit`.
    #[arg(long, value_name = "CALIB.json")]
    pub calib: PathBuf,
    /// Print the results as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Correct outside the box with the model at the nearest point of the box (as `correct --clamp`).
    #[arg(long)]
    pub clamp: bool,
    /// Tool pairing (default: the calibration's).
    #[command(flatten)]
    pub pairing: PairingArgs,
}

/// Error magnitudes of the evaluated frames.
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
    /// Per frame: whether the correction was applied.
    pub corrected: Vec<bool>,
}

fn angle_deg(a: &Pose, b: &Pose) -> f64 {
    a.rotation.angle_to(&b.rotation).to_degrees()
}

/// Evaluates a calibration on sessions: errors against the reference before and after correction.
pub fn evaluate(
    calibration: &Calibration,
    corrector: &Corrector,
    sessions: &[Session],
) -> anyhow::Result<Evaluation> {
    let (f_a, f_b) = crate::calibfile::registration(calibration)?;
    let pairs = pair_at_latency(sessions, calibration.latency_ms, MAX_GAP_NS);
    let mut ev = Evaluation::default();
    for (_, _, pair) in &pairs {
        let truth = truth_pose(&f_a, &f_b, &pair.reference);
        let before = error_of(&pair.em, &truth);
        let (corrected, outcome) = corrector.correct(&pair.em);
        let after = match outcome {
            Outcome::Corrected => corrected,
            Outcome::OutsideBox => {
                ev.frames_outside += 1;
                pair.em
            }
            Outcome::BoundExceeded => {
                ev.frames_bound_exceeded += 1;
                pair.em
            }
            _ => pair.em,
        };
        ev.position_before.push(before.e.norm());
        ev.orientation_before.push(angle_deg(&pair.em, &truth));
        ev.position_after
            .push((after.translation.vector - truth.translation.vector).norm());
        ev.orientation_after.push(angle_deg(&after, &truth));
        ev.corrected.push(outcome == Outcome::Corrected);
    }
    if ev.position_before.is_empty() {
        bail!(
            "no EM frame could be paired with the reference at the calibration's latency ({:.2} ms)",
            calibration.latency_ms
        );
    }
    Ok(ev)
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The `q`-quantile (0..=1) of a sample by linear interpolation.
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
    s[lo] * (1.0 - u) + s[hi] * u
}

fn figure(before: &[f64], after: &[f64]) -> serde_json::Value {
    let (o, c) = (mean(before), mean(after));
    let pct = |v: &[f64]| {
        json!({
            "p50": quantile(v, 0.5), "p90": quantile(v, 0.9), "p95": quantile(v, 0.95),
            "p99": quantile(v, 0.99), "max": quantile(v, 1.0),
        })
    };
    json!({
        "original": o,
        "corrected": c,
        "improvement_pct": if o > 0.0 { 100.0 * (1.0 - c / o) } else { 0.0 },
        "percentiles": {"original": pct(before), "corrected": pct(after)},
    })
}

impl Evaluation {
    /// The `--json` object (`interfaces.md`).
    pub fn to_json(&self) -> serde_json::Value {
        json!({
            "position_error_mm": figure(&self.position_before, &self.position_after),
            "orientation_error_deg": figure(&self.orientation_before, &self.orientation_after),
            "frames": self.position_before.len(),
            "frames_outside": self.frames_outside,
            "frames_bound_exceeded": self.frames_bound_exceeded,
            // The same figures on the frames the correction was applied to (inside the box).
            "corrected_frames": {
                "frames": self.corrected.iter().filter(|c| **c).count(),
                "position_error_mm": figure(&self.only_corrected(&self.position_before), &self.only_corrected(&self.position_after)),
                "orientation_error_deg": figure(&self.only_corrected(&self.orientation_before), &self.only_corrected(&self.orientation_after)),
            },
        })
    }

    fn only_corrected(&self, v: &[f64]) -> Vec<f64> {
        v.iter()
            .zip(&self.corrected)
            .filter(|(_, c)| **c)
            .map(|(x, _)| *x)
            .collect()
    }
}

/// The pairing for evaluation: the flags override the calibration's.
pub fn pairing_for(calibration: &Calibration, args: &PairingArgs) -> anyhow::Result<Pairing> {
    let stored = crate::calibfile::pairing(calibration)?;
    Ok(Pairing {
        em_tool: args.em_tool.unwrap_or(stored.em_tool),
        ref_tool: args.ref_tool.unwrap_or(stored.ref_tool),
        ref_base: args.ref_base.or(if args.ref_tool.is_some() {
            None
        } else {
            stored.ref_base
        }),
    })
}

/// Runs `emcal eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<ExitCode> {
    let calibration = crate::calibfile::load(&args.calib)?;
    let corrector = crate::calibfile::corrector(&calibration, args.clamp)?;
    let pairing = pairing_for(&calibration, &args.pairing)?;
    let log = data::load_log(&args.log)?;
    let (em, reference) = data::session_tracks(&log, &pairing)?;
    let ev = evaluate(&calibration, &corrector, &[Session { em, reference }])?;
    let j = ev.to_json();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        print_table(&j);
    }
    Ok(ExitCode::SUCCESS)
}

/// Prints Table 2 from the `--json` object.
pub fn print_table(j: &serde_json::Value) {
    let num = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    println!(
        "{:<22} {:>10} {:>10} {:>12}",
        "", "original", "corrected", "improvement"
    );
    for (name, key) in [
        ("position error (mm)", "position_error_mm"),
        ("orientation error (deg)", "orientation_error_deg"),
    ] {
        let f = &j[key];
        println!(
            "{:<22} {:>10.3} {:>10.3} {:>11.1}%",
            name,
            num(&f["original"]),
            num(&f["corrected"]),
            num(&f["improvement_pct"])
        );
    }
    println!(
        "frames: {} ({} outside the calibrated box and {} over the safety bound, counted at their raw error)",
        j["frames"], j["frames_outside"], j["frames_bound_exceeded"]
    );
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
        let f = figure(&[2.0, 2.0], &[0.5, 0.5]);
        assert!((f["improvement_pct"].as_f64().unwrap() - 75.0).abs() < 1e-12);
        assert_eq!(f["original"].as_f64(), Some(2.0));
        assert_eq!(f["percentiles"]["corrected"]["max"].as_f64(), Some(0.5));
    }
}
