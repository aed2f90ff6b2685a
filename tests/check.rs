//! `emcal check`: a calibration holds on a validation log of the same field, and fails, naming
//! the region, on one recorded after a metal object arrived (a scenario distortion event).

use std::path::Path;

use crate::fit_common::{emcal, emcal_json, emcal_ok};

/// A short lab (the default field, seed 1): 60 registration poses, a 50 s calibration sweep, a
/// 20 s validation sweep.
const LAB: &str = r#"
seed = 1
[registration]
kind = "static"
poses = 60
hold_s = 0.4
move_s = 0.4
[calibration]
kind = "sweep"
duration_s = 50.0
[validation]
kind = "sweep"
duration_s = 20.0
"#;

/// The same lab with a tray put down near the upper +x +y corner before the validation session.
const TRAY: &str = r#"
[[events]]
kind = "distortion"
start_s = 0.0
phase = "validation"
strength = 3.0
centre = [60.0, 60.0, -200.0]
radius_mm = 50.0
rotation_deg = 1.0
"#;

fn simulate(dir: &Path, name: &str, text: &str) -> String {
    let scenario = dir.join(format!("{name}.toml"));
    std::fs::write(&scenario, text).expect("write the scenario");
    let out = dir.join(name);
    emcal_ok(&[
        "simulate-log",
        "--out",
        out.to_str().expect("utf-8"),
        "--scenario",
        scenario.to_str().expect("utf-8"),
    ]);
    out.to_str().expect("utf-8").to_owned()
}

#[test]
fn check_holds_on_the_same_field_and_fails_where_metal_arrived() {
    let dir = tempfile::tempdir().expect("tempdir");
    let lab = simulate(dir.path(), "lab", LAB);
    let tray = simulate(dir.path(), "tray", &format!("{LAB}{TRAY}"));
    let calib = format!("{lab}/calib.json");
    emcal_ok(&[
        "fit",
        &format!("{lab}/calibration.mcap"),
        "--registration",
        &format!("{lab}/registration.mcap"),
        "--out",
        &calib,
    ]);
    let same = emcal_json(&[
        "check",
        &format!("{lab}/validation.mcap"),
        "--calib",
        &calib,
        "--json",
    ]);
    eprintln!("same field: {same}");
    assert_eq!(same["holds"], true, "{same}");
    let regions = same["regions"].as_array().expect("regions");
    assert!(regions.len() >= 6, "{same}");
    assert!(regions.iter().all(|r| r["holds"] == true));

    let moved = check_fails(&format!("{tray}/validation.mcap"), &calib);
    eprintln!("after the tray: {moved}");
    assert_eq!(moved["holds"], false);
    // The worst region, first, is the octant of the tray, and it fails.
    let worst = &moved["regions"][0];
    assert_eq!(worst["name"], "x+ y+ z+", "{moved}");
    assert_eq!(worst["holds"], false);
    // Far from the tray the calibration still holds.
    let far = moved["regions"]
        .as_array()
        .expect("regions")
        .iter()
        .find(|r| r["name"] == "x- y- z-")
        .expect("the opposite octant");
    assert_eq!(far["holds"], true, "{moved}");
    // The text form names the failing region too, and so does the HTML page on its slices.
    let page = dir.path().join("check.html");
    let text = emcal(&[
        "check",
        &format!("{tray}/validation.mcap"),
        "--calib",
        &calib,
        "--report",
        page.to_str().expect("utf-8"),
    ]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.starts_with("fails") && text.contains("x+ y+ z+") && text.contains("FAILS"),
        "{text}"
    );
    let page = std::fs::read_to_string(&page).expect("the HTML page");
    assert!(page.contains("the calibration fails"), "{page}");
    assert_eq!(page.matches("<svg").count(), 6);
    // x+ y+ z+ lies in the upper half of every axis: named under those three slices.
    assert!(
        page.matches("fails here: ").count() >= 3
            && page.matches("x+ y+ z+").count() >= 4
            && !page.contains("fails here: x- y- z-"),
        "{page}"
    );
}

/// `emcal check LOG --calib CALIB --json` on a log where the calibration fails: exit code 2 and
/// the JSON verdict.
pub(crate) fn check_fails(log: &str, calib: &str) -> serde_json::Value {
    let out = emcal(&["check", log, "--calib", calib, "--json"]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("JSON")
}
