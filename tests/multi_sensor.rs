//! Several sensors on one calibration body (issue 9 §3): `simulate-log` of `multi-5.toml` (three
//! 5DOF sensors 60° apart, handles 0A, 0B, 0C, a 30 s calibration sweep, the field of
//! `orientation-5.toml`) → `fit --em-tool 0A:5dof --em-tool 0B:5dof --em-tool 0C:5dof --model
//! bernstein:4+axis:2` (what `auto` picks for both) → `correct` → scored against the simulator's
//! truth, beside the 6DOF sensor of `orientation-5.toml` (same field and seed, a 60 s sweep, the
//! same model).
//!
//! What is asserted:
//! - the calibration file holds one `F_B` per sensor, each 5DOF with its roll not observable; the
//!   sensors' axes in the body are 60° apart (within 1°) and their offsets from each other those
//!   of the scenario within 0.2 mm (0.027 and 0.102 mm at the time of writing; 0.217 and 0.201 mm
//!   when a further sensor's `F_B` was the mean of its frames through `F_A`, before the joint fit
//!   of the axis field with every sensor's `F_B`, `emcal_math::field::axis_joint`);
//! - sensor 0A's validation frames are corrected (position error below a fifth of the raw one),
//!   and as well as the 6DOF sensor's after its sweep of twice the duration, within 0.03 mm
//!   (issue 9: "as good as a 6DOF sweep of twice the duration"): 0.1346 against 0.1156 mm at the
//!   time of writing;
//! - `emcal eval --em-tool 0B` evaluates the second sensor through its own `F_B` and corrects it.
//!
//! What is left: the 0.019 mm between the two. The further sensors' offsets are now within
//! 0.03-0.1 mm of the scenario's (the part along the first sensor's coil is one offset common to
//! the body that no data determine, module docs of `axis_joint`, and does not change the
//! correction); with `bernstein:4+axis:1` the same fit gave 0.1671 against 0.1176 mm (0.1611 before
//! the joint fit), so what is left is the model's reach over 30 s of three narrow cones of axes,
//! not the registration.

use serde_json::Value;

use emcal_log::AURORA_CORRECTED;

use crate::fit_common::{
    emcal_json, fit_and_correct_in, num, score_before_after, score_topic, simulated,
};

const MODEL: &str = "bernstein:4+axis:2";

/// A `{"q", "t"}` pose of a JSON file as a pose.
fn pose_of(v: &Value) -> emcal_math::Pose {
    let q: Vec<f64> = (0..4).map(|i| num(&v["q"][i], "q")).collect();
    let t: Vec<f64> = (0..3).map(|i| num(&v["t"][i], "t")).collect();
    emcal_math::pose::pose_from_ndi([q[0], q[1], q[2], q[3]], [t[0], t[1], t[2]]).expect("pose")
}

#[test]
fn three_five_dof_sensors_on_one_body_calibrate_as_a_sweep_twice_as_long() {
    let sim = simulated("multi-5");
    let six = simulated("orientation-5");
    let calib = sim.arg("calib-multi.json");
    let tools = [
        "--em-tool",
        "0A:5dof",
        "--em-tool",
        "0B:5dof",
        "--em-tool",
        "0C:5dof",
    ];
    let flags = [&tools[..], &["--model", MODEL]].concat();
    let fit = fit_and_correct_in(
        &sim.path,
        "calib-multi.json",
        "corrected-multi.mcap",
        &flags,
    );
    let file: Value =
        serde_json::from_str(&std::fs::read_to_string(&calib).expect("calibration file"))
            .expect("calibration JSON");
    let sensors = file["sensors"].as_array().expect("sensors");
    assert_eq!(sensors.len(), 3, "{file}");
    for (s, handle) in sensors.iter().zip(["0A", "0B", "0C"]) {
        assert_eq!(s["em_tool"], handle);
        assert_eq!(s["kind"], "5dof");
        assert_eq!(s["f_b_roll_observable"], false);
    }
    assert_eq!(fit["sensors"].as_array().map(Vec::len), Some(3));
    // The geometry of the body (multi-5.toml): axes 60° apart, the scenario's offsets.
    let f_b: Vec<emcal_math::Pose> = sensors.iter().map(|s| pose_of(&s["f_b"])).collect();
    let z = nalgebra::Vector3::z();
    let axis = |p: &emcal_math::Pose| p.rotation * z;
    let truth_t = [[60.0, 20.0, 50.0], [45.0, -30.0, 60.0], [75.0, 10.0, 35.0]];
    for k in [1, 2] {
        let angle = axis(&f_b[0]).angle(&axis(&f_b[k])).to_degrees();
        let offset = f_b[k].translation.vector - f_b[0].translation.vector;
        let want = nalgebra::Vector3::from(truth_t[k]) - nalgebra::Vector3::from(truth_t[0]);
        eprintln!(
            "sensor {k}: axis {angle:.3}° from 0A's, offset error {:.3} mm",
            (offset - want).norm()
        );
        assert!((angle - 60.0).abs() < 1.0, "sensor {k}: {angle}°");
        assert!(
            (offset - want).norm() < 0.2,
            "sensor {k}: {offset} vs {want}"
        );
    }
    let out = sim.arg("corrected-multi.mcap");
    let (raw, multi) = score_before_after(std::path::Path::new(&out), 0x0A);

    fit_and_correct_in(
        &six.path,
        "calib-six-for-multi.json",
        "corrected-six-for-multi.mcap",
        &["--model", MODEL],
    );
    let six_out = six.arg("corrected-six-for-multi.mcap");
    let single = score_topic(std::path::Path::new(&six_out), AURORA_CORRECTED, 0x0A);
    let (pm, ps) = (multi.mean_position_error_mm, single.mean_position_error_mm);
    let eval_b = emcal_json(&[
        "eval",
        &sim.arg("validation.mcap"),
        "--calib",
        &calib,
        "--em-tool",
        "0B",
        "--json",
    ]);
    eprintln!(
        "three 5DOF sensors, 30 s: {:.4} -> {pm:.4} mm; one 6DOF sensor, 60 s: {ps:.4} mm; eval 0B \
         position {} -> {} mm, axis {} -> {} deg",
        raw.mean_position_error_mm,
        eval_b["position_error_mm"]["original"],
        eval_b["position_error_mm"]["corrected"],
        eval_b["orientation_error_deg"]["original"],
        eval_b["orientation_error_deg"]["corrected"],
    );
    let p_raw = raw.mean_position_error_mm;
    assert!(pm < 0.2 * p_raw, "sensor 0A: {p_raw:.4} -> {pm:.4} mm");
    assert!(
        pm < ps + 0.03,
        "sensor 0A after 30 s: {pm:.4} mm; the 6DOF sensor after 60 s: {ps:.4} mm"
    );
    let (b0, b1) = (
        num(&eval_b["position_error_mm"]["original"], "0B before"),
        num(&eval_b["position_error_mm"]["corrected"], "0B after"),
    );
    assert!(b1 < 0.5 * b0, "sensor 0B: {b0} -> {b1} mm");
}
