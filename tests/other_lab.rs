//! The fit judged on another simulator's logs: `tests/python/other_lab.py`, a lab written apart
//! from emcal-sim (its own rig, box, distortion, trajectories, rates, transport delays, handles and
//! MCAP writer), so that what emcal does well is not only what its own simulator makes easy.
//!
//! For each lab: `other_lab.py simulate` → `emcal fit` (auto model, estimated latency, a separate
//! registration log of 30 static poses) → `emcal correct` → `other_lab.py score` (corrected vs
//! true poses after rigid alignment, `method.md` "Scoring against a simulator's truth"). Asserts the
//! latency within 0.5 ms of the lab's effective latency, the corrected error within the lab's
//! noise floor + 0.05 mm and + 0.02°, and `emcal eval` (against the lab's reference) agreeing.

use std::path::Path;

use crate::fit_common::{emcal_json, fit_and_correct_in, num};
use crate::util::other_lab_json;

fn run_lab(dir: &Path, lab: &[&str]) {
    let d = dir.to_str().expect("utf-8 path");
    let mut args = vec!["simulate", d];
    args.extend_from_slice(lab);
    let truth = other_lab_json(&args);
    let f = |name: &str| dir.join(name).to_str().expect("utf-8").to_owned();
    let fit = fit_and_correct_in(dir, "calib.json", "corrected.mcap", &[]);
    let score = other_lab_json(&["score", &f("corrected.mcap")]);
    let eval = emcal_json(&[
        "eval",
        &f("validation.mcap"),
        "--calib",
        &f("calib.json"),
        "--json",
    ]);
    eprintln!(
        "other lab {lab:?}: model {}, latency {} (true {}) ms\n  truth: {}\n  eval: {} / {}",
        fit["model"],
        fit["latency_ms"],
        truth["latency_ms"],
        score,
        eval["position_error_mm"]["corrected"],
        eval["orientation_error_deg"]["corrected"]
    );

    let latency = num(&fit["latency_ms"], "latency_ms");
    let true_latency = num(&truth["latency_ms"], "truth latency_ms");
    assert!(
        (latency - true_latency).abs() < 0.5,
        "latency {latency} ms, the lab's is {true_latency} ms"
    );
    let floor_mm = num(&truth["noise_floor_mm"], "noise_floor_mm");
    let floor_deg = num(&truth["noise_floor_deg"], "noise_floor_deg");
    let c = &score["corrected"];
    let (pos, ori) = (
        num(&c["position_mm"], "position_mm"),
        num(&c["orientation_deg"], "orientation_deg"),
    );
    assert!(
        pos <= floor_mm + 0.05,
        "corrected position error {pos:.4} mm, noise floor {floor_mm:.4} mm"
    );
    assert!(
        ori <= floor_deg + 0.02,
        "corrected orientation error {ori:.4} deg, noise floor {floor_deg:.4} deg"
    );
    let frames = num(&eval["frames"], "frames");
    let outside = num(&eval["frames_outside"], "frames_outside");
    assert!(
        outside <= 0.03 * frames,
        "{outside} of {frames} validation frames outside the box"
    );
    assert!(
        num(&score["original"]["position_mm"], "original") > 4.0 * pos,
        "the lab's distortion should be several times the corrected error: {score}"
    );
    // eval measures against the lab's noisy reference (and counts frames outside the box at
    // their raw error), so it reads above the truth-based figure, never far below it.
    let eval_pos = num(&eval["position_error_mm"]["corrected"], "eval corrected");
    assert!(
        eval_pos > 0.9 * pos && eval_pos < pos + 0.1,
        "eval {eval_pos:.4} mm vs truth {pos:.4} mm"
    );
    assert!(
        num(&eval["position_error_mm"]["improvement_pct"], "improvement") > 80.0,
        "eval: {}",
        eval["position_error_mm"]
    );
}

#[test]
fn other_lab_default_rig() {
    let dir = tempfile::tempdir().expect("tempdir");
    run_lab(dir.path(), &["--seed", "7"]);
}

#[test]
fn other_lab_late_aurora_slow_reference_strong_field() {
    let dir = tempfile::tempdir().expect("tempdir");
    run_lab(
        dir.path(),
        &[
            "--seed",
            "3",
            "--latency-ms",
            "150",
            "--ref-hz",
            "20",
            "--scale",
            "6",
        ],
    );
}

/// The lab's issue-9 mode (`--orient 1 --five-dof --sensors 3`) carries what it claims: truth.json
/// lists three 5DOF sensors and their `F_B`s, every reply carries the three handles with indicator
/// value 0, the truth keeps them on one rigid body, the measured axis is near the true one while
/// the reported roll is another (`simulate_log::check_five_dof_body`), and the stated change of
/// the error from −35° to +35° is the one asked for.
#[test]
fn other_lab_five_dof_sensors_on_one_body_in_an_orientation_field() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path().to_str().expect("utf-8 path");
    let truth = other_lab_json(&[
        "simulate",
        d,
        "--seed",
        "5",
        "--orient",
        "1.0",
        "--five-dof",
        "--sensors",
        "3",
    ]);
    let change = num(&truth["orient_change_mm"], "orient_change_mm");
    assert!((change - 1.0).abs() < 0.1, "orient_change_mm {change}");
    let change_deg = num(&truth["orient_change_deg"], "orient_change_deg");
    assert!(
        (change_deg - 0.3).abs() < 0.03,
        "orient_change_deg {change_deg}"
    );
    let sensors = crate::simulate_log::five_dof_sensors(&truth);
    assert_eq!(
        sensors.iter().map(|s| s.0).collect::<Vec<_>>(),
        vec![0x0B, 0x0C, 0x0D]
    );
    // Different directions: each further axis 55-70° from the first.
    let z = nalgebra::Vector3::z();
    for s in &sensors[1..] {
        let angle = (sensors[0].1.rotation * z)
            .angle(&(s.1.rotation * z))
            .to_degrees();
        assert!((54.9..70.1).contains(&angle), "{angle}°");
    }
    let n = crate::simulate_log::check_five_dof_body(
        &dir.path().join("validation.mcap"),
        &sensors,
        3.0,
    );
    assert!(n >= 3 * 2400, "{n} sensor frames");
}
