//! `emcal check` on the other lab (`tests/python/other_lab.py`, written apart from emcal-sim): a
//! calibration fitted on its calibration session holds on its validation session, and fails,
//! naming the region, when the lab's own metal object (`--metal`) is put near the +x +y +z corner
//! of its box before the validation session.

use std::path::Path;

use crate::fit_common::{emcal_json, emcal_ok};
use crate::util::other_lab_json;

/// Simulates the other lab into `dir` (`other_lab.py simulate`, with `extra` arguments).
pub(crate) fn lab(dir: &Path, extra: &[&str]) -> String {
    let d = dir.to_str().expect("utf-8").to_owned();
    let mut args = vec!["simulate", d.as_str()];
    args.extend_from_slice(extra);
    other_lab_json(&args);
    d
}

#[test]
fn check_on_the_other_lab_holds_then_fails_near_its_metal() {
    let (a, b) = (
        tempfile::tempdir().expect("tmp"),
        tempfile::tempdir().expect("tmp"),
    );
    let quiet = lab(a.path(), &[]);
    // The lab's box is centred on (10, -20, -280) with half-sizes (140, 120, 100).
    let metal = lab(b.path(), &["--metal", "0,80,40,-230,3"]);
    let calib = format!("{quiet}/calib.json");
    emcal_ok(&[
        "fit",
        &format!("{quiet}/calibration.mcap"),
        "--registration",
        &format!("{quiet}/registration.mcap"),
        "--out",
        &calib,
    ]);
    let same = emcal_json(&[
        "check",
        &format!("{quiet}/validation.mcap"),
        "--calib",
        &calib,
        "--json",
    ]);
    eprintln!("other lab, same field: {same}");
    assert_eq!(same["holds"], true, "{same}");
    let moved = crate::check::check_fails(&format!("{metal}/validation.mcap"), &calib);
    eprintln!("other lab, metal: {moved}");
    assert_eq!(moved["holds"], false);
    assert_eq!(moved["regions"][0]["name"], "x+ y+ z+", "{moved}");
}
