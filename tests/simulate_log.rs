//! `emcal simulate-log`: the files interfaces.md names, their topics, and their truth.

use std::collections::BTreeSet;
use std::path::Path;
use std::time::Duration;

use crate::util::{emcal, run_with_timeout};

const SCENARIO: &str = r#"
latency_ms = 70.0
[registration]
poses = 12
hold_s = 0.5
move_s = 0.3
[calibration]
kind = "grid"
grid_points = 3
hold_s = 0.2
move_s = 0.2
[validation]
duration_s = 3.0
[reference]
base_body = true
[[tools]]
kind = "6dof"
[[tools]]
kind = "dual-5dof"
episodes = [{ kind = "missing", start_s = 1.0, duration_s = 0.5, phase = "validation" }]
"#;

const TIMEOUT: Duration = Duration::from_secs(60);

fn simulate(dir: &Path, scenario: &Path, seed: &str) -> std::process::Output {
    let mut cmd = emcal(&["simulate-log", "--out"]);
    cmd.arg(dir)
        .arg("--scenario")
        .arg(scenario)
        .args(["--seed", seed]);
    run_with_timeout(cmd, TIMEOUT)
}

fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).expect("truth.json");
    serde_json::from_str(&text).expect("truth.json is JSON")
}

#[test]
fn simulate_log_writes_the_contract_files() {
    let tmp = tempfile::tempdir().unwrap();
    let scenario = tmp.path().join("scenario.toml");
    std::fs::write(&scenario, SCENARIO).unwrap();
    let out = tmp.path().join("logs");
    let run = simulate(&out, &scenario, "5");
    assert!(
        run.status.success(),
        "simulate-log failed: {}",
        String::from_utf8_lossy(&run.stderr)
    );

    let truth = read_json(&out.join("truth.json"));
    assert_eq!(truth["format"], "emcal-sim-truth");
    assert_eq!(truth["seed"], 5);
    assert_eq!(truth["latency_ms"], 70.0);
    assert_eq!(truth["f_a"]["q"].as_array().map(Vec::len), Some(4));
    assert_eq!(truth["f_b"]["t"].as_array().map(Vec::len), Some(3));
    assert_eq!(truth["noise"]["em_position_mm"], 0.06);
    assert_eq!(truth["field"]["family"], "smooth");
    assert_eq!(truth["sensors"].as_array().map(Vec::len), Some(3));
    assert_eq!(truth["reference"]["base_handle"], "02");
    let sessions = truth["sessions"].as_array().expect("sessions");
    assert_eq!(sessions.len(), 3);

    for (i, phase) in ["registration", "calibration", "validation"]
        .iter()
        .enumerate()
    {
        let log = out.join(format!("{phase}.mcap"));
        let counts = emcal_log::topic_counts(&log).expect("log reads");
        assert!(counts.truncated.is_none(), "{phase} log is complete");
        let n = |topic: &str| counts.topics.get(topic).map_or(0, |(_, n)| *n);
        for topic in [
            emcal_log::AURORA_FRAMES,
            emcal_log::REFERENCE_FRAMES,
            emcal_log::TRUTH_AURORA,
        ] {
            assert_eq!(
                counts.topics.get(topic).map(|(s, _)| s.as_str()),
                Some("emcal.TrackerFrame"),
                "{phase}: {topic}"
            );
        }
        let em = n(emcal_log::AURORA_FRAMES);
        assert_eq!(em, sessions[i]["em_frames"].as_u64().unwrap(), "{phase}");
        assert_eq!(
            n(emcal_log::REFERENCE_FRAMES),
            sessions[i]["reference_frames"].as_u64().unwrap()
        );
        assert_eq!(n(emcal_log::TRUTH_AURORA), em);
        // 40 Hz EM and 60 Hz reference over the session's length.
        let duration = sessions[i]["duration_s"].as_f64().unwrap();
        assert!(
            (em as f64 - 40.0 * duration).abs() <= 2.0,
            "{phase}: {em} in {duration} s"
        );

        let frames = emcal_log::read_frame_topics(
            &log,
            &[
                emcal_log::AURORA_FRAMES,
                emcal_log::TRUTH_AURORA,
                emcal_log::REFERENCE_FRAMES,
            ],
        )
        .unwrap();
        let raw = &frames[emcal_log::AURORA_FRAMES].frames;
        let truth_frames = &frames[emcal_log::TRUTH_AURORA].frames;
        assert_eq!(raw.len(), truth_frames.len());
        let mut handles = BTreeSet::new();
        let mut missing = 0;
        for ((t_raw, f_raw), (t_truth, f_truth)) in raw.iter().zip(truth_frames) {
            assert_eq!(t_raw, t_truth, "{phase}: /truth/aurora shares log_time");
            assert_eq!(f_raw.tools.len(), 3);
            for (a, b) in f_raw.tools.iter().zip(&f_truth.tools) {
                handles.insert(a.handle);
                assert_eq!((a.handle, a.frame), (b.handle, b.frame));
                match (a.t, b.t) {
                    (Some(p), Some(q)) => {
                        let d: f64 = (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>().sqrt();
                        assert!(d < 20.0, "{phase}: measured {d} mm from the truth");
                    }
                    (None, Some(_)) => missing += 1,
                    _ => panic!("{phase}: the truth always has a pose"),
                }
            }
        }
        assert_eq!(handles, BTreeSet::from([0x0A, 0x0B, 0x0C]));
        // The dual-5DOF tool's missing episode (0.5 s = 20 frames, both sensors) in validation.
        if *phase == "validation" {
            assert!((38..=42).contains(&missing), "{missing} missing samples");
        } else {
            assert_eq!(missing, 0);
        }
        let reference = &frames[emcal_log::REFERENCE_FRAMES].frames;
        let ref_handles: BTreeSet<u8> = reference
            .iter()
            .flat_map(|(_, f)| f.tools.iter().map(|t| t.handle))
            .collect();
        assert_eq!(ref_handles, BTreeSet::from([0x01, 0x02]));
        // The EM frames arrive about `latency` after the reference frames of the same instant:
        // the first EM reply comes at least latency − 3σ jitter after the session start.
        let start = sessions[i]["start_ns"].as_i64().unwrap() as u64;
        assert!(raw[0].0 >= start + 70_000_000 - 3_000_000);
        assert!(reference[0].0 < start + 1_000_000_000 / 60 + 2_000_000);
    }
}

#[test]
fn simulate_log_is_deterministic_by_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let scenario = tmp.path().join("scenario.toml");
    std::fs::write(&scenario, SCENARIO).unwrap();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    for (dir, seed) in [(&a, "9"), (&b, "9"), (&c, "10")] {
        let run = simulate(dir, &scenario, seed);
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
    }
    let text = |d: &Path| std::fs::read_to_string(d.join("truth.json")).unwrap();
    assert_eq!(text(&a), text(&b));
    assert_ne!(text(&a), text(&c));
    let frames = |d: &Path| {
        emcal_log::read_frames(d.join("validation.mcap"), emcal_log::AURORA_FRAMES)
            .unwrap()
            .frames
    };
    assert_eq!(frames(&a), frames(&b));
    assert_ne!(frames(&a), frames(&c));
}

#[test]
fn simulate_log_refuses_bad_input_in_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let scenario = tmp.path().join("bad.toml");
    std::fs::write(&scenario, "[noise]\nem_position = 0.1\n").unwrap();
    let run = simulate(&tmp.path().join("out"), &scenario, "1");
    assert_eq!(run.status.code(), Some(1));
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("em_position") && err.contains("bad.toml"),
        "{err}"
    );

    let run = simulate(
        &tmp.path().join("out"),
        &tmp.path().join("absent.toml"),
        "1",
    );
    assert_eq!(run.status.code(), Some(1));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("cannot read the scenario"), "{err}");

    // An output path that is a file.
    let file = tmp.path().join("file");
    std::fs::write(&file, "x").unwrap();
    std::fs::write(&scenario, "").unwrap();
    let run = simulate(&file, &scenario, "1");
    assert_eq!(run.status.code(), Some(1));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("output directory"), "{err}");
}

/// A pose from JSON `q` (scalar first) and `t` arrays.
pub(crate) fn pose_of(q: &serde_json::Value, t: &serde_json::Value) -> nalgebra::Isometry3<f64> {
    let f = |v: &serde_json::Value, i: usize| v[i].as_f64().expect("number");
    nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(f(t, 0), f(t, 1), f(t, 2)),
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            f(q, 0),
            f(q, 1),
            f(q, 2),
            f(q, 3),
        )),
    )
}

fn record_pose(tool: &emcal_log::ToolRecord) -> Option<nalgebra::Isometry3<f64>> {
    let (q, t) = (tool.q?, tool.t?);
    Some(nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(t[0], t[1], t[2]),
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            q[0], q[1], q[2], q[3],
        )),
    ))
}

/// The contract's latency convention, through the files only: with no field, noise or jitter,
/// the EM pose logged at `t` is `F_A⁻¹ · F_OT(t − latency) · F_B`, with `F_OT` interpolated
/// from `/reference/frames` and `F_A`, `F_B`, latency from truth.json.
#[test]
fn simulate_log_latency_convention_holds_in_the_files() {
    let tmp = tempfile::tempdir().unwrap();
    let scenario = tmp.path().join("clean.toml");
    std::fs::write(
        &scenario,
        "[field]\nfamily = \"none\"\n\
         [noise]\nem_position_mm = 0.0\nem_orientation_deg = 0.0\n\
         reference_position_mm = 0.0\nreference_orientation_deg = 0.0\n\
         [em]\njitter_ms = 0.0\n[reference]\njitter_ms = 0.0\nlatency_ms = 4.0\n\
         [registration]\nposes = 30\n[calibration]\nduration_s = 2.0\n[validation]\nduration_s = 2.0\n",
    )
    .unwrap();
    let out = tmp.path().join("logs");
    let run = simulate(&out, &scenario, "3");
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let truth = read_json(&out.join("truth.json"));
    let f_a = pose_of(&truth["f_a"]["q"], &truth["f_a"]["t"]);
    let f_b = pose_of(&truth["f_b"]["q"], &truth["f_b"]["t"]);
    let latency_ns = (truth["latency_ms"].as_f64().unwrap() * 1e6).round() as i64;
    let frames = emcal_log::read_frame_topics(
        out.join("registration.mcap"),
        &[emcal_log::AURORA_FRAMES, emcal_log::REFERENCE_FRAMES],
    )
    .unwrap();
    let reference: Vec<(i64, nalgebra::Isometry3<f64>)> = frames[emcal_log::REFERENCE_FRAMES]
        .frames
        .iter()
        .filter_map(|(t, f)| Some((*t as i64, record_pose(f.tools.first()?)?)))
        .collect();
    let interpolate = |t: i64| {
        let i = reference.partition_point(|(tr, _)| *tr <= t);
        let ((t0, a), (t1, b)) = (reference.get(i.checked_sub(1)?)?, reference.get(i)?);
        let s = (t - t0) as f64 / (t1 - t0) as f64;
        let p = a.translation.vector.lerp(&b.translation.vector, s);
        Some(nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::from(p),
            a.rotation.slerp(&b.rotation, s),
        ))
    };
    let mean_error = |shift_ns: i64| {
        let (mut sum, mut n) = (0.0, 0.0);
        for (t, f) in &frames[emcal_log::AURORA_FRAMES].frames {
            let Some(measured) = f.tools.first().and_then(record_pose) else {
                continue;
            };
            let Some(f_ot) = interpolate(*t as i64 - latency_ns + shift_ns) else {
                continue;
            };
            let predicted = f_a.inverse() * f_ot * f_b;
            sum += (predicted.translation.vector - measured.translation.vector).norm();
            n += 1.0;
        }
        sum / n
    };
    let at_truth = mean_error(0);
    // Linear interpolation of 60 Hz frames during minimum-jerk moves leaves a few µm.
    assert!(
        at_truth < 0.01,
        "mean error {at_truth} mm at the true latency"
    );
    for shift_ms in [-3, -1, 1, 3] {
        let off = mean_error(shift_ms * 1_000_000);
        assert!(
            off > 3.0 * at_truth,
            "{shift_ms} ms off: {off} mm vs {at_truth} mm"
        );
    }
}

/// What a log of several 5DOF sensors on one body must carry, checked through the files only:
/// every `/aurora/frames` reply lists every handle of `sensors` (handle, `F_B`), with indicator
/// value 0; `/truth/aurora` keeps the sensors in the rigid relation their `F_B`s give
/// (`T_G_Sk = T_G_S1 · F_B1⁻¹ · F_Bk`); the measured coil axis is within `max_axis_deg` of the
/// true one, and the reported roll is another than the true roll in most frames. Returns the
/// number of sensor frames checked.
pub(crate) fn check_five_dof_body(
    log: &Path,
    sensors: &[(u8, nalgebra::Isometry3<f64>)],
    max_axis_deg: f64,
) -> usize {
    let topics = [emcal_log::AURORA_FRAMES, emcal_log::TRUTH_AURORA];
    let frames = emcal_log::read_frame_topics(log, &topics).expect("read log");
    let truth: std::collections::BTreeMap<(u8, u32), nalgebra::Isometry3<f64>> = frames
        [emcal_log::TRUTH_AURORA]
        .frames
        .iter()
        .flat_map(|(_, f)| f.tools.iter())
        .filter_map(|t| Some(((t.handle, t.frame?), record_pose(t)?)))
        .collect();
    let handles: Vec<u8> = sensors.iter().map(|(h, _)| *h).collect();
    let (first, f_b1) = sensors[0];
    let z = nalgebra::Vector3::z();
    let (mut checked, mut other_roll) = (0, 0);
    for (_, f) in &frames[emcal_log::AURORA_FRAMES].frames {
        let got: Vec<u8> = f.tools.iter().map(|t| t.handle).collect();
        assert_eq!(got, handles, "every reply carries every sensor");
        for tool in &f.tools {
            let frame = tool.frame.expect("frame number");
            let Some(measured) = record_pose(tool) else {
                continue;
            };
            assert_eq!(tool.rms, Some(0.0), "5DOF indicator of {:02X}", tool.handle);
            let true_pose = truth[&(tool.handle, frame)];
            let f_b = sensors[handles
                .iter()
                .position(|h| *h == tool.handle)
                .expect("known")]
            .1;
            let expected = truth[&(first, frame)] * f_b1.inverse() * f_b;
            assert!(
                (expected.translation.vector - true_pose.translation.vector).norm() < 1e-6
                    && expected.rotation.angle_to(&true_pose.rotation) < 1e-6,
                "{:02X} frame {frame}: not on the rigid body",
                tool.handle
            );
            let axis = (measured.rotation * z).angle(&(true_pose.rotation * z));
            assert!(
                axis.to_degrees() < max_axis_deg,
                "{:02X} frame {frame}: axis off by {}°",
                tool.handle,
                axis.to_degrees()
            );
            if (true_pose.rotation.inverse() * measured.rotation).angle() > 2f64.to_radians() {
                other_roll += 1;
            }
            checked += 1;
        }
    }
    assert!(
        other_roll * 10 > checked * 7,
        "the reported roll is the true one in {} of {checked} frames",
        checked - other_roll
    );
    checked
}

/// A body of three 5DOF sensors 60° apart (as `calib/scenarios/multi-sensor.toml`, with short
/// sessions) in an orientation-dependent field: truth.json lists every sensor and `F_B`, and the
/// logs carry them as [`check_five_dof_body`] says.
#[test]
fn simulate_log_writes_a_multi_sensor_five_dof_body() {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/scenarios/multi-sensor.toml");
    let text = std::fs::read_to_string(file).expect("multi-sensor.toml");
    let tools = &text[text.find("[[tools]]").expect("tools")..];
    let scenario = format!(
        "[field.axis]\nposition_mm = 0.9\norientation_deg = 0.3\n\
         [registration]\nposes = 10\n[calibration]\nduration_s = 3.0\nrotation_deg = 35.0\n\
         [validation]\nduration_s = 3.0\n{tools}"
    );
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("multi.toml");
    std::fs::write(&path, scenario).unwrap();
    let out = tmp.path().join("logs");
    let run = simulate(&out, &path, "2");
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let truth = read_json(&out.join("truth.json"));
    let sensors = five_dof_sensors(&truth);
    assert_eq!(
        sensors.iter().map(|s| s.0).collect::<Vec<_>>(),
        vec![0x0A, 0x0B, 0x0C]
    );
    // The F_Bs of the file, axes 60° apart.
    let z = nalgebra::Vector3::z();
    let axis = |i: usize| sensors[i].1.rotation * z;
    assert!((axis(0).angle(&axis(1)).to_degrees() - 60.0).abs() < 1e-6);
    assert!((axis(0).angle(&axis(2)).to_degrees() - 60.0).abs() < 1e-6);
    assert_eq!(truth["field"]["config"]["axis"]["position_mm"], 0.9);
    assert!(
        truth["field"]["axis"]["position"]
            .as_array()
            .is_some_and(|m| !m.is_empty())
    );
    for phase in ["registration", "calibration", "validation"] {
        let n = check_five_dof_body(&out.join(format!("{phase}.mcap")), &sensors, 3.0);
        assert!(n > 300, "{phase}: {n} sensor frames");
    }
}

/// The sensors truth.json lists, each asserted 5DOF: `(handle, F_B)`.
pub(crate) fn five_dof_sensors(truth: &serde_json::Value) -> Vec<(u8, nalgebra::Isometry3<f64>)> {
    let listed = truth["sensors"].as_array().expect("sensors");
    listed
        .iter()
        .map(|s| {
            assert_eq!(s["kind"], "5dof");
            let h = u8::from_str_radix(s["handle"].as_str().expect("handle"), 16).expect("hex");
            (h, pose_of(&s["f_b"]["q"], &s["f_b"]["t"]))
        })
        .collect()
}
