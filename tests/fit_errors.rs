//! Malformed logs and bad flags: each gets its clear one-line error and exit code 1 (2 for usage
//! errors), one test per case; plus `fit` on the contract sample (a log emcal did not write).

use std::collections::BTreeMap;
use std::path::Path;

use emcal_log::{
    AURORA_FRAMES, FrameRecord, FrameTopic, LogOptions, LogWriter, REFERENCE_FRAMES, RawChannel,
    SessionInfo, ToolSample,
};

use crate::fit_common::{data, emcal, emcal_fails, emcal_json, num};

fn path_str(p: &Path) -> String {
    p.display().to_string()
}

/// A small valid log: `n` EM frames at 40 Hz and reference frames at 60 Hz, static.
fn write_log(path: &Path, with_reference: bool, n: u64) {
    let mut w = LogWriter::create(path, LogOptions::default()).unwrap();
    w.session(&SessionInfo {
        device_serial: Some("D4-04652".into()),
        ..Default::default()
    })
    .unwrap();
    for i in 0..n {
        let t = 1_700_000_000_000_000_000 + i * 25_000_000;
        let em = ToolSample::ok(
            0x0A,
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, -250.0],
            0.1,
            0x31,
            i as u32,
        );
        w.frame(
            FrameTopic::AuroraFrames,
            &FrameRecord::from_tools(t, &[em]).unwrap(),
        )
        .unwrap();
        if with_reference {
            let r = ToolSample::ok(
                0x01,
                [1.0, 0.0, 0.0, 0.0],
                [10.0, 0.0, -1500.0],
                0.1,
                0x31,
                i as u32,
            );
            w.frame(
                FrameTopic::ReferenceFrames,
                &FrameRecord::from_tools(t + 3_000_000, &[r]).unwrap(),
            )
            .unwrap();
        }
    }
    w.finish().unwrap();
}

fn fit_fails(log: &Path, needles: &[&str]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("calib.json");
    let stderr = emcal_fails(&["fit", &path_str(log), "--out", &path_str(&out)], needles);
    assert!(!out.exists(), "no calibration file is written on failure");
    stderr
}

#[test]
fn fit_on_contract_sample_smoke() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("calib.json");
    let j = emcal_json(&[
        "fit",
        &path_str(&data("contract-sample.mcap")),
        "--out",
        &path_str(&out),
        "--model",
        "bernstein:2",
        "--json",
    ]);
    for key in [
        "latency_ms",
        "registration_residual_mm",
        "model",
        "cv_position_error_mm",
        "cv_orientation_error_deg",
        "frames_used",
    ] {
        assert!(j.get(key).is_some(), "--json lacks {key}: {j}");
    }
    assert_eq!(j["model"], "bernstein:2");
    assert_eq!(
        j["registration_residual_mm"].as_array().map(Vec::len),
        Some(3)
    );
    assert!(
        j["frames_used"]["registration"].as_u64().unwrap() > 100,
        "{j}"
    );
    assert!(j["frames_used"]["fit"].as_u64().unwrap() > 100, "{j}");
    assert_eq!(j["pairing"]["em_tool"], "0A");
    assert_eq!(j["pairing"]["ref_tool"], "01");
    let lat = num(&j["latency_ms"], "latency_ms");
    assert!(lat.abs() <= 300.0);
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(text.contains("\"sha256\""));
}

#[test]
fn malformed_log_not_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("notes.mcap");
    std::fs::write(&log, "these are my notes, not a log\n").unwrap();
    fit_fails(&log, &["notes.mcap"]);
}

/// A log cut short (a recorder or proxy killed mid-write) keeps its complete chunks: `fit` uses
/// them and says on stderr that the log was truncated, instead of throwing the session away.
#[test]
fn truncated_log_is_used_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(data("contract-sample.mcap")).unwrap();
    let log = dir.path().join("cut.mcap");
    std::fs::write(&log, &bytes[..bytes.len() / 2]).unwrap();
    let out = dir.path().join("calib.json");
    let run = emcal(&[
        "fit",
        &path_str(&log),
        "--out",
        &path_str(&out),
        "--model",
        "bernstein:2",
        "--json",
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        run.status.success(),
        "fit on a truncated log failed: {stderr}"
    );
    assert!(
        stderr.contains("warning") && stderr.contains("cut.mcap") && stderr.contains("truncated"),
        "no truncation warning: {stderr}"
    );
    let j: serde_json::Value = serde_json::from_slice(&run.stdout).expect("json");
    let used = j["frames_used"]["fit"].as_u64().unwrap();
    // About half of the sample's 3200 EM frames survive the cut, and none are invented.
    assert!((400..3200).contains(&used), "{j}");
    assert!(out.exists());
}

#[test]
fn malformed_log_bad_json_message() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("badjson.mcap");
    let mut w = LogWriter::create(&log, LogOptions::default()).unwrap();
    let meta = BTreeMap::new();
    let channel = RawChannel {
        topic: AURORA_FRAMES,
        message_encoding: "json",
        metadata: &meta,
        schema: Some(("emcal.TrackerFrame", "jsonschema", b"{}")),
    };
    w.raw_message(
        channel,
        1_000,
        1_000,
        br#"{"tools": [{"handle": "0A", "status": "ok""#,
    )
    .unwrap();
    w.finish().unwrap();
    fit_fails(&log, &["badjson.mcap", AURORA_FRAMES, "1000"]);
}

#[test]
fn malformed_log_missing_reference_topic() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("em-only.mcap");
    write_log(&log, false, 50);
    fit_fails(&log, &["em-only.mcap", REFERENCE_FRAMES]);
}

#[test]
fn missing_log_file() {
    let dir = tempfile::tempdir().unwrap();
    fit_fails(&dir.path().join("absent.mcap"), &["absent.mcap"]);
}

#[test]
fn static_log_cannot_be_registered() {
    // Valid, but the tool never moves: the registration refuses and says what motion is missing.
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("static.mcap");
    write_log(&log, true, 200);
    fit_fails(&log, &["static.mcap", "rotat"]);
}

#[test]
fn five_dof_logs_are_refused_at_fit_time_not_at_load_time() {
    // A 5DOF sensor's roll is arbitrary: read as a 6DOF rotation its "error" is tens of degrees.
    // The fit must say so and write nothing, not write a file its own loader then refuses.
    let dir = tempfile::tempdir().unwrap();
    let scenario = crate::fit_common::root().join("calib/scenarios/5dof.toml");
    let sim = emcal(&[
        "simulate-log",
        "--out",
        &path_str(dir.path()),
        "--scenario",
        &path_str(&scenario),
        "--seed",
        "1",
    ]);
    assert!(
        sim.status.success(),
        "{}",
        String::from_utf8_lossy(&sim.stderr)
    );
    let out = dir.path().join("calib.json");
    emcal_fails(
        &[
            "fit",
            &path_str(&dir.path().join("calibration.mcap")),
            "--registration",
            &path_str(&dir.path().join("registration.mcap")),
            "--em-tool",
            "0A",
            "--out",
            &path_str(&out),
        ],
        &["safety bound", "ceiling", "5DOF", "no calibration written"],
    );
    assert!(!out.exists(), "a calibration was written");
}

#[test]
fn unknown_tool_handle_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c.json");
    emcal_fails(
        &[
            "fit",
            &path_str(&data("contract-sample.mcap")),
            "--out",
            &path_str(&out),
            "--em-tool",
            "0B",
        ],
        &["0B", "--em-tool", "never ok"],
    );
}

#[test]
fn bad_flags_are_usage_errors() {
    for args in [
        vec!["fit", "x.mcap", "--out", "c.json", "--model", "bernstein:9"],
        vec!["fit", "x.mcap", "--out", "c.json", "--model", "spline"],
        vec!["fit", "x.mcap", "--out", "c.json", "--em-tool", "XYZ"],
        vec!["fit", "x.mcap", "--out", "c.json", "--latency-ms", "nan"],
        vec!["fit", "--out", "c.json"],
        vec!["correct", "x.mcap", "--calib", "c.json"],
    ] {
        let out = emcal(&args);
        assert_eq!(
            out.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn correct_and_eval_refuse_a_log_that_is_not_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let cal = dir.path().join("calib.json");
    crate::fit_common::emcal_ok(&[
        "fit",
        &path_str(&data("contract-sample.mcap")),
        "--out",
        &path_str(&cal),
        "--model",
        "bernstein:1",
        "--latency-ms",
        "72.5",
    ]);
    let log = dir.path().join("junk.mcap");
    std::fs::write(&log, [0u8; 64]).unwrap();
    let out = dir.path().join("out.mcap");
    emcal_fails(
        &[
            "correct",
            &path_str(&log),
            "--calib",
            &path_str(&cal),
            "--out",
            &path_str(&out),
        ],
        &["junk.mcap"],
    );
    emcal_fails(
        &["eval", &path_str(&log), "--calib", &path_str(&cal)],
        &["junk.mcap"],
    );
}
