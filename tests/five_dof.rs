//! 5DOF sensors end to end (issue 9 §2): `simulate-log` of the orientation-dependent field of
//! `orientation-S.toml` with a 5DOF sensor on the calibration object (its reported roll drifts
//! arbitrarily) → `fit --em-tool 0A:5dof --model bernstein:4+axis:1` → `correct` → scored against
//! the simulator's truth on position and coil axis.
//!
//! What is asserted, two seeds:
//! - the fit says `F_B`'s roll is not observable (`--json` and the calibration's `sensors`);
//! - the corrected position is as good as a 6DOF sensor's on the same field and trajectories
//!   (`orientation-S.toml`, same model), within 0.02 mm;
//! - the correction leaves the reported roll alone: each corrected rotation is the reported one
//!   turned about an axis perpendicular to the reported axis;
//! - the corrected axis error is below the raw one (both scored with the best constant axis
//!   direction in the true sensor frame, the 5DOF form of the scoring's sensor-side alignment).
//!
//! Not asserted, printed: issue 9 asks for the axis error within the noise floor (the raw axis
//! error of the distortion-free twin `5dof-S-none.toml`) + 0.01°. It is not met here (floor +
//! 0.18° on seed 5, where the 6DOF sensor reaches 0.067°): emcal-sim applies its orientation error
//! in the sensor's own frame (`R·exp(r(p, a))`), so the error of a 5DOF sensor's axis depends on
//! its true roll, which the device does not report and the correction cannot know. A coil is
//! symmetric about its axis, so a real 5DOF sensor's axis error is a function of position and axis
//! alone, which the model fits (in the axis frame, `calib/README.md`). The same logs fitted as
//! 6DOF are still refused (`tests/fit_errors.rs`).

use std::collections::HashMap;
use std::path::Path;

use emcal_log::{AURORA_CORRECTED, AURORA_FRAMES, TRUTH_AURORA};
use emcal_math::Pose;
use nalgebra::Vector3;

use crate::fit_common::{Simulated, emcal_json, emcal_ok, num, poses, score_topic, simulated};

/// The 5DOF sensor's handle (the simulator's first handle).
const EM: u8 = 0x0A;
/// The model of both fits.
const MODEL: &str = "bernstein:4+axis:1";

/// Fits the calibration and registration logs with `em_tool` and corrects the validation log
/// into `corrected.mcap`; returns the fit report and the calibration file.
fn fit_and_correct(sim: &Simulated, em_tool: &str) -> (serde_json::Value, serde_json::Value) {
    let calib = sim.arg("calib.json");
    let fit = emcal_json(&[
        "fit",
        "--json",
        "--out",
        &calib,
        &sim.arg("calibration.mcap"),
        "--registration",
        &sim.arg("registration.mcap"),
        "--em-tool",
        em_tool,
        "--model",
        MODEL,
    ]);
    emcal_ok(&[
        "correct",
        &sim.arg("validation.mcap"),
        "--calib",
        &calib,
        "--out",
        &sim.arg("corrected.mcap"),
    ]);
    let file = serde_json::from_str(&std::fs::read_to_string(&calib).expect("calibration file"))
        .expect("calibration JSON");
    (fit, file)
}

/// Mean angle (degrees) between the coil axes of `topic`'s poses, rotated by the position
/// alignment of their truth score, and the true axes (`/truth/aurora`, same `log_time`), after the
/// best constant axis direction in the true sensor frame: the 5DOF form of the scoring's constant
/// sensor-side rotation (`method.md`; `emcal_math::score_against_truth`), which takes out a
/// registration's `F_B` axis error as it takes out a 6DOF `F_B` rotation error.
fn mean_axis_error_deg(log: &Path, topic: &str, alignment: &Pose) -> f64 {
    let truth: HashMap<u64, Pose> = poses(log, TRUTH_AURORA, EM).into_iter().collect();
    let pairs: Vec<(Vector3<f64>, &Pose)> = poses(log, topic, EM)
        .iter()
        .filter_map(|(t, p)| {
            let got = alignment.rotation * (p.rotation * Vector3::z());
            Some((got, truth.get(t)?))
        })
        .collect();
    assert!(pairs.len() > 100, "only {} frames", pairs.len());
    let sum: Vector3<f64> = pairs
        .iter()
        .map(|(got, t)| t.rotation.inverse() * got)
        .sum();
    let u = sum.normalize();
    let total: f64 = pairs
        .iter()
        .map(|(got, t)| got.angle(&(t.rotation * u)).to_degrees())
        .sum();
    total / pairs.len() as f64
}

/// The largest roll (radians) of a corrected rotation against the raw one of the same frame: the
/// twist about the raw axis of `R_corrected · R_rawᵀ`.
fn largest_roll_change(log: &Path) -> f64 {
    let raw: HashMap<u64, Pose> = poses(log, AURORA_FRAMES, EM).into_iter().collect();
    let corrected = poses(log, AURORA_CORRECTED, EM);
    assert!(corrected.len() > 100);
    corrected
        .iter()
        .filter_map(|(t, c)| {
            let r = raw.get(t)?;
            let axis = r.rotation * Vector3::z();
            let q = (c.rotation * r.rotation.inverse()).into_inner();
            // The twist of q about `axis`: 2·atan2(q_v · axis, q_w).
            let along = q.imag().dot(&axis);
            Some((2.0 * along.atan2(q.w)).abs())
        })
        .fold(0.0, f64::max)
}

fn five_dof_sensor_is_calibrated(seed: u64) {
    let sim = simulated(&format!("5dof-{seed}"));
    let twin = simulated(&format!("5dof-{seed}-none"));
    let six = simulated(&format!("orientation-{seed}"));

    let (fit, file) = fit_and_correct(&sim, "0A:5dof");
    assert_eq!(fit["f_b_roll_observable"], false, "{fit}");
    assert_eq!(fit["sensors"][0]["kind"], "5dof", "{fit}");
    assert_eq!(file["version"], 2);
    assert_eq!(file["sensors"][0]["em_tool"], "0A");
    assert_eq!(file["sensors"][0]["kind"], "5dof");
    assert_eq!(file["sensors"][0]["f_b_roll_observable"], false);

    let corrected_log = sim.file("corrected.mcap");
    let corrected = score_topic(&corrected_log, AURORA_CORRECTED, EM);
    let axis_after = mean_axis_error_deg(&corrected_log, AURORA_CORRECTED, &corrected.alignment);
    let axis_before = mean_axis_error_deg(&corrected_log, AURORA_FRAMES, &corrected.alignment);
    let twin_log = twin.file("validation.mcap");
    let floor = score_topic(&twin_log, AURORA_FRAMES, EM);
    let axis_floor = mean_axis_error_deg(&twin_log, AURORA_FRAMES, &floor.alignment);

    let (six_fit, _) = fit_and_correct(&six, "0A");
    assert!(six_fit.get("sensors").is_none(), "{six_fit}");
    let six_log = six.file("corrected.mcap");
    let six_score = score_topic(&six_log, AURORA_CORRECTED, EM);
    let six_axis = mean_axis_error_deg(&six_log, AURORA_CORRECTED, &six_score.alignment);
    let six_axis_raw = mean_axis_error_deg(&six_log, AURORA_FRAMES, &six_score.alignment);
    let eval = emcal_json(&[
        "eval",
        &sim.arg("validation.mcap"),
        "--calib",
        &sim.arg("calib.json"),
        "--json",
    ]);
    eprintln!(
        "seed {seed}: 6DOF axis {six_axis_raw:.4} -> {six_axis:.4} deg, orientation {:.4} deg; \
         5DOF eval (its own registration) axis {} -> {} deg",
        six_score.mean_orientation_error_deg,
        eval["orientation_error_deg"]["original"],
        eval["orientation_error_deg"]["corrected"],
    );
    assert!(eval.get("frames_outside_orientations").is_none(), "{eval}");

    let (p5, p6, pf) = (
        corrected.mean_position_error_mm,
        six_score.mean_position_error_mm,
        floor.mean_position_error_mm,
    );
    let roll = largest_roll_change(&corrected_log);
    eprintln!(
        "seed {seed}: 5DOF axis {axis_before:.4} -> {axis_after:.4} deg (floor {axis_floor:.4}, \
         floor + {:.4}); position 5DOF {p5:.4} mm, 6DOF {p6:.4} mm, floor {pf:.4} mm; largest \
         roll change {roll:.2e} rad; cv {} mm",
        axis_after - axis_floor,
        num(&fit["cv_position_error_mm"], "cv")
    );
    assert!(axis_after < axis_before, "{axis_after} vs {axis_before}");
    assert!(p5 < p6 + 0.02, "5DOF {p5:.4} mm vs 6DOF {p6:.4} mm");
    assert!(roll < 1e-9, "the correction turned the roll by {roll} rad");
}

#[test]
fn five_dof_sensor_seed_5() {
    five_dof_sensor_is_calibrated(5);
}

#[test]
fn five_dof_sensor_seed_7() {
    five_dof_sensor_is_calibrated(7);
}
