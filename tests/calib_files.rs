//! Calibration files made by `emcal fit`: each malformed file (truncated, wrong size for its degree,
//! non-finite, unknown field, missing field, unknown version, bad checksum, not a calibration) is
//! refused by `correct` and `eval` with a one-line error naming the file and the problem; one test
//! per case. Mutated files are re-sealed with the right checksum so that the check under test is
//! the one that fires.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use serde_json::Value;

use crate::fit_common::{data, emcal_fails, emcal_ok};

/// A good calibration of the contract sample (fast: fixed latency, fixed model).
fn good() -> &'static (tempfile::TempDir, PathBuf) {
    static GOOD: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    GOOD.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("good.json");
        emcal_ok(&[
            "fit",
            data("contract-sample.mcap").to_str().unwrap(),
            "--out",
            path.to_str().unwrap(),
            "--model",
            "bernstein:2",
            "--latency-ms",
            "72.5",
        ]);
        (dir, path)
    })
}

fn good_value() -> Value {
    serde_json::from_str(&std::fs::read_to_string(&good().1).unwrap()).unwrap()
}

/// Writes `value` with its checksum recomputed.
fn sealed(value: &mut Value) -> String {
    let obj = value.as_object_mut().unwrap();
    obj.remove("sha256");
    let sum = emcal_math::calibration::checksum(&Value::Object(obj.clone()));
    obj.insert("sha256".into(), Value::from(sum));
    serde_json::to_string_pretty(value).unwrap()
}

/// Both consumers refuse `text` with an error naming the file and containing `needles`.
fn refused(name: &str, text: &str, needles: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    std::fs::write(&path, text).unwrap();
    let log = data("contract-sample.mcap");
    let out = dir.path().join("out.mcap");
    let mut all = vec![name];
    all.extend_from_slice(needles);
    emcal_fails(
        &[
            "eval",
            log.to_str().unwrap(),
            "--calib",
            path.to_str().unwrap(),
        ],
        &all,
    );
    emcal_fails(
        &[
            "correct",
            log.to_str().unwrap(),
            "--calib",
            path.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        &all,
    );
    assert!(
        !Path::new(&out).exists(),
        "no output on a refused calibration"
    );
}

#[test]
fn good_calibration_loads_and_survives_reformatting() {
    let log = data("contract-sample.mcap");
    emcal_ok(&[
        "eval",
        log.to_str().unwrap(),
        "--calib",
        good().1.to_str().unwrap(),
    ]);
    // Compact, keys in another order: the canonical checksum still matches.
    let dir = tempfile::tempdir().unwrap();
    let compact = dir.path().join("compact.json");
    std::fs::write(&compact, serde_json::to_string(&good_value()).unwrap()).unwrap();
    emcal_ok(&[
        "eval",
        log.to_str().unwrap(),
        "--calib",
        compact.to_str().unwrap(),
    ]);
}

#[test]
fn calib_truncated() {
    let text = std::fs::read_to_string(&good().1).unwrap();
    refused("truncated.json", &text[..text.len() / 2], &["truncated"]);
}

#[test]
fn calib_wrong_size_for_degree() {
    let mut v = good_value();
    v["model"]["position"].as_array_mut().unwrap().pop();
    refused(
        "short.json",
        &sealed(&mut v),
        &["invalid calibration file", "27"],
    );
}

#[test]
fn calib_non_finite_number() {
    let mut v = good_value();
    v["latency_ms"] = Value::from(12345.5);
    let text = sealed(&mut v).replace("12345.5", "1e999");
    refused("nonfinite.json", &text, &["non-finite"]);
}

#[test]
fn calib_unknown_field() {
    let mut v = good_value();
    v.as_object_mut()
        .unwrap()
        .insert("colour".into(), Value::from("blue"));
    refused(
        "unknown-field.json",
        &sealed(&mut v),
        &["unknown field", "colour"],
    );
}

#[test]
fn calib_missing_field() {
    let mut v = good_value();
    v.as_object_mut().unwrap().remove("latency_ms");
    refused(
        "missing-field.json",
        &sealed(&mut v),
        &["missing field", "latency_ms"],
    );
}

#[test]
fn calib_unknown_version() {
    let mut v = good_value();
    v["version"] = Value::from(99);
    refused("version.json", &sealed(&mut v), &["version 99"]);
}

#[test]
fn calib_bad_checksum() {
    let mut v = good_value();
    v["latency_ms"] = Value::from(v["latency_ms"].as_f64().unwrap() + 1.0);
    refused(
        "checksum.json",
        &serde_json::to_string_pretty(&v).unwrap(),
        &["checksum mismatch"],
    );
}

#[test]
fn calib_not_a_calibration() {
    refused(
        "other.json",
        r#"{"format": "something-else", "version": 1}"#,
        &["format"],
    );
}

#[test]
fn calib_file_missing() {
    let log = data("contract-sample.mcap");
    emcal_fails(
        &[
            "eval",
            log.to_str().unwrap(),
            "--calib",
            "/nonexistent/calib.json",
        ],
        &["/nonexistent/calib.json"],
    );
}

/// The example file shipped in `calib/` (made by `emcal fit`, see `calib/README.md`) loads under the
/// strict loader, and a one-character edit of it is refused by its checksum.
#[test]
fn shipped_example_calibration_is_valid() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/example-default-seed1.json");
    let text = std::fs::read_to_string(&path).expect("calib/example-default-seed1.json");
    let calib = emcal_math::Calibration::from_json(&text).expect("the shipped example loads");
    assert!(
        (calib.latency_ms - 83.7).abs() < 0.5,
        "{}",
        calib.latency_ms
    );
    let _ = calib.corrector();
    let edited = text.replacen("\"latency_ms\": 8", "\"latency_ms\": 9", 1);
    assert_ne!(edited, text, "the edit must change the file");
    let err = emcal_math::Calibration::from_json(&edited).expect_err("an edited file is refused");
    assert!(err.to_string().contains("checksum"), "{err}");
}
