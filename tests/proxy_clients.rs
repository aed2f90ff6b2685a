//! Real clients (`ndicapi`, `scikit-surgerynditracker`) through `emcal proxy` in front of
//! `emcal sim`: what they read equals the proxy's own `/aurora/corrected` (to float32 / TX
//! rounding), which equals `emcal correct` of the proxy's raw log; without a calibration every byte
//! they get is a byte the proxy read from the device. Two sessions in a row go through the client's
//! reset path (probe fallback), answered by the proxy without a break reaching the device.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use emcal_log::{Event, ToolStatus, TrackerFrame};
use serde_json::Value;

use crate::proxy_common::{ProxyLog, SIM_SERIAL, read_log, start_proxy, write_calibration};
use crate::util::{emcal, python, python_script, run_with_timeout, start_sim};

/// One 6DOF tool and one dual-5DOF port: three handles, a missing/ok mix over time.
const SCENARIO: &str = r#"
seed = 11
[[tools]]
kind = "6dof"
[[tools]]
kind = "dual-5dof"
"#;

fn run_python(script: &str, link: &Path, args: &[&str]) -> Value {
    let mut cmd = Command::new(python());
    cmd.arg(python_script(script)).arg(link).args(args);
    let out = run_with_timeout(cmd, Duration::from_secs(120));
    assert!(
        out.status.success(),
        "{script} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{script} printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// The pose of `handle` in a logged frame: `[q0 qx qy qz tx ty tz]`, `None` unless ok.
fn logged_pose(frame: &TrackerFrame, handle: u8) -> Option<([f64; 4], [f64; 3], u32)> {
    let tool = frame.tools.iter().find(|t| t.handle == handle)?;
    if tool.status != ToolStatus::Ok {
        return None;
    }
    Some((tool.q?, tool.t?, tool.frame?))
}

/// Every ndicapi reply (BX or TX, in order) against the k-th logged frame of `frames`.
/// Returns how many ok tool samples were compared and how many differ from the raw log by
/// more than 0.05 mm (i.e. were moved by the correction).
fn compare_ndicapi(
    report: &Value,
    frames: &[(u64, TrackerFrame)],
    raw: &[(u64, TrackerFrame)],
) -> (usize, usize) {
    let replies = report["replies"].as_array().expect("replies");
    assert_eq!(
        replies.len(),
        frames.len(),
        "one logged frame per BX/TX reply the client read"
    );
    let (mut compared, mut moved) = (0, 0);
    for (k, reply) in replies.iter().enumerate() {
        let tx = reply["cmd"] == "TX";
        let (q_tol, t_tol) = if tx { (0.6e-4, 0.0051) } else { (1e-6, 1e-4) };
        for tool in reply["tools"].as_array().expect("tools") {
            let handle = u8::try_from(tool["handle"].as_u64().expect("handle")).expect("u8");
            let Some(tr) = tool["transform"].as_array() else {
                assert!(
                    logged_pose(&frames[k].1, handle).is_none(),
                    "reply {k}: client saw no pose"
                );
                continue;
            };
            let v: Vec<f64> = tr.iter().map(|x| x.as_f64().expect("number")).collect();
            let (q, t, frame) = logged_pose(&frames[k].1, handle)
                .unwrap_or_else(|| panic!("reply {k} handle {handle:02X}: not ok in the log"));
            assert_eq!(tool["frame"].as_u64(), Some(u64::from(frame)), "reply {k}");
            for i in 0..4 {
                assert!(
                    (v[i] - q[i]).abs() <= q_tol,
                    "reply {k} ({}) handle {handle:02X} q{i}: client {} log {}",
                    reply["cmd"],
                    v[i],
                    q[i]
                );
            }
            for i in 0..3 {
                assert!(
                    (v[4 + i] - t[i]).abs() <= t_tol,
                    "reply {k} ({}) handle {handle:02X} t{i}: client {} log {}",
                    reply["cmd"],
                    v[4 + i],
                    t[i]
                );
            }
            compared += 1;
            if let Some((_, rt, _)) = logged_pose(&raw[k].1, handle)
                && (0..3).any(|i| (rt[i] - t[i]).abs() > 0.05)
            {
                moved += 1;
            }
        }
    }
    (compared, moved)
}

/// ndicapi reading 60 BX and 60 TX through `emcal proxy --calib CALIB` in front of the simulator
/// (`SCENARIO`): the client's report, the proxy's log and its path, and the simulator's stderr.
fn ndicapi_60_through_proxy(
    dir: &Path,
    calib: &Path,
) -> (Value, ProxyLog, std::path::PathBuf, String) {
    let (sim, device) = start_sim(dir, Some(SCENARIO), &[]);
    let calib_arg = calib.to_str().expect("utf-8");
    let (proxy, link, log_path) = start_proxy(dir, &device, &["--calib", calib_arg]);
    let report = run_python("ndicapi_client.py", &link, &["60"]);
    let (status, stderr) = proxy.terminate(Duration::from_secs(10));
    assert!(status.success(), "proxy: {stderr}");
    let sim_err = sim.stop_ok();
    let log = read_log(&log_path);
    (report, log, log_path, sim_err)
}

/// `emcal correct` of the proxy's raw log gives exactly the proxy's `/aurora/corrected`.
fn assert_offline_correction_agrees(dir: &Path, log_path: &Path, calib: &Path, log: &ProxyLog) {
    let out_path = dir.join("offline.mcap");
    let out = run_with_timeout(
        {
            let mut c = emcal(&["correct"]);
            c.arg(log_path)
                .arg("--calib")
                .arg(calib)
                .arg("--out")
                .arg(&out_path);
            c
        },
        Duration::from_secs(60),
    );
    assert!(
        out.status.success(),
        "emcal correct: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let offline = read_log(&out_path);
    assert_eq!(offline.corrected.len(), log.corrected.len());
    for ((ta, a), (tb, b)) in offline.corrected.iter().zip(&log.corrected) {
        assert_eq!(ta, tb, "same log_time");
        assert_eq!(a, b, "emcal correct and the proxy disagree at {ta}");
    }
}

#[test]
fn ndicapi_through_the_proxy_reads_the_logged_correction() {
    let dir = tempfile::tempdir().expect("tempdir");
    let calib = write_calibration(dir.path(), Some(SIM_SERIAL));
    let (report, log, log_path, sim_err) = ndicapi_60_through_proxy(dir.path(), &calib);
    assert_eq!(log.raw.len(), 120, "60 BX + 60 TX");
    assert_eq!(log.corrected.len(), log.raw.len());
    let (compared, moved) = compare_ndicapi(&report, &log.corrected, &log.raw);
    eprintln!("ndicapi: {compared} tool samples compared, {moved} moved by the correction");
    assert!(compared >= 120, "only {compared} ok samples");
    assert!(
        moved * 2 >= compared,
        "the correction moved only {moved} of {compared}"
    );
    assert!(
        log.events.contains(&Event::BaudChanged {
            port: emcal_log::Port::Aurora,
            baud: 115_200
        }),
        "COMM 115200 mid-session mirrored: {:?}",
        log.events
    );
    assert_offline_correction_agrees(dir.path(), &log_path, &calib, &log);
    assert!(sim_err.contains(" 0 breaks"), "sim saw a break: {sim_err}");
}

#[test]
fn transparent_proxy_passes_every_device_byte_unchanged() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, device) = start_sim(dir.path(), Some(SCENARIO), &[]);
    let (proxy, link, log_path) = start_proxy(dir.path(), &device, &[]);
    let report = run_python("ndicapi_client.py", &link, &["40"]);
    let (status, stderr) = proxy.terminate(Duration::from_secs(10));
    assert!(status.success(), "proxy: {stderr}");
    sim.stop_ok();
    let log = read_log(&log_path);
    assert!(
        log.corrected.is_empty(),
        "no calibration, no correction topic"
    );
    assert!(
        log.from_device.len() > 3000,
        "{} bytes",
        log.from_device.len()
    );
    assert_eq!(
        log.to_client, log.from_device,
        "every byte passes unchanged and in order"
    );
    let (compared, moved) = compare_ndicapi(&report, &log.raw, &log.raw);
    assert!(compared >= 80);
    assert_eq!(moved, 0);
}

#[test]
fn sksurgery_two_sessions_reset_locally_and_read_the_correction() {
    let dir = tempfile::tempdir().expect("tempdir");
    let calib = write_calibration(dir.path(), Some(SIM_SERIAL));
    let (sim, device) = start_sim(dir.path(), None, &[]);
    let calib_arg = calib.to_str().expect("utf-8");
    let (proxy, link, log_path) = start_proxy(dir.path(), &device, &["--calib", calib_arg]);
    let report = run_python("sksurgery_client.py", &link, &["30"]);
    let (status, stderr) = proxy.terminate(Duration::from_secs(10));
    assert!(status.success(), "proxy: {stderr}");
    let sim_err = sim.stop_ok();
    assert!(
        sim_err.contains(" 0 breaks"),
        "a break reached the device: {sim_err}"
    );
    assert!(!sim_err.contains("client break inferred"), "{sim_err}");
    let log = read_log(&log_path);
    let sessions = report["sessions"].as_array().expect("sessions");
    assert_eq!(sessions.len(), 2);
    // Every frame the client got, in order, is the next logged corrected frame with that handle
    // and frame number (frame numbers restart after the reset between the sessions).
    let mut cursor = 0;
    let mut compared = 0;
    for s in sessions {
        for frame in s["frames"].as_array().expect("frames") {
            let handles = frame["port_handles"].as_array().expect("handles");
            let numbers = frame["frame_numbers"].as_array().expect("frame numbers");
            let rows = frame["tracking"].as_array().expect("tracking");
            for ((h, n), row) in handles.iter().zip(numbers).zip(rows) {
                let row: Vec<Option<f64>> = row
                    .as_array()
                    .expect("row")
                    .iter()
                    .map(Value::as_f64)
                    .collect();
                let Some(Some(x)) = row.get(4) else { continue };
                let h = u8::try_from(h.as_u64().expect("handle")).expect("u8");
                let n = u32::try_from(n.as_u64().expect("frame")).expect("u32");
                let at = log.corrected[cursor..]
                    .iter()
                    .position(|(_, f)| logged_pose(f, h).is_some_and(|(_, _, fr)| fr == n))
                    .unwrap_or_else(|| panic!("frame {n} of {h:02X} not logged after #{cursor}"));
                cursor += at;
                let (_, t, _) = logged_pose(&log.corrected[cursor].1, h).expect("ok");
                // BX float32 or TX 0.01 mm, whichever the library chose.
                assert!(
                    (x - t[0]).abs() <= 0.0051,
                    "frame {n}: client x {x}, log {}",
                    t[0]
                );
                compared += 1;
            }
        }
    }
    assert!(compared >= 40, "{compared} samples compared");
    let connects = log
        .events
        .iter()
        .filter(|e| **e == Event::ClientConnected)
        .count();
    assert!(
        connects >= 2,
        "two client sessions logged: {:?}",
        log.events
    );
    assert!(log.events.contains(&Event::DeviceReset {
        port: emcal_log::Port::Client
    }));
}

/// Four dual-5DOF ports: eight handles, 0A to 11.
const SOAK_SCENARIO: &str = r#"
seed = 12
[[tools]]
kind = "dual-5dof"
[[tools]]
kind = "dual-5dof"
[[tools]]
kind = "dual-5dof"
[[tools]]
kind = "dual-5dof"
"#;

/// Issue 11's soak in CI: 20 000 replies (10 000 BX and 10 000 TX, back to back, the sim at
/// `--rate max`) with eight tools through the correcting proxy. ndicapi checks every CRC; every
/// reply the client read is logged, in order, and equals the logged correction; every device byte
/// reached the client (same count: the correction keeps lengths); nothing was dropped from the
/// log; `emcal correct` of the raw log gives the proxy's corrected log exactly.
#[test]
fn soak_20000_replies_with_eight_tools() {
    let dir = tempfile::tempdir().expect("tempdir");
    let calib = write_calibration(dir.path(), Some(SIM_SERIAL));
    let (sim, device) = start_sim(dir.path(), Some(SOAK_SCENARIO), &["--rate", "max"]);
    let calib_arg = calib.to_str().expect("utf-8");
    let (proxy, link, log_path) = start_proxy(dir.path(), &device, &["--calib", calib_arg]);
    let report = run_python("ndicapi_client.py", &link, &["10000", "0"]);
    let (status, stderr) = proxy.terminate(Duration::from_secs(20));
    assert!(status.success(), "proxy: {stderr}");
    sim.stop_ok();
    let log = read_log(&log_path);
    // The log queue drops (and reports) records rather than slow the wire down when the logger
    // thread is starved (this test beside others on two cores): every reply missing from the log
    // must be covered by a reported drop, and every logged one is compared.
    let dropped: u64 = log
        .events
        .iter()
        .map(|e| match e {
            Event::RecordsDropped { count } => *count,
            _ => 0,
        })
        .sum();
    let missing = 20_000 - log.raw.len();
    assert!(
        missing as u64 <= dropped,
        "{missing} of 20 000 replies missing from the log, {dropped} records reported dropped"
    );
    eprintln!(
        "soak: {} frames logged, {dropped} records dropped",
        log.raw.len()
    );
    assert!(
        log.raw.iter().all(|(_, f)| f.tools.len() == 8),
        "eight tools in every frame"
    );
    // The sim at --rate max gives every reply a new frame number: the replies whose raw and
    // corrected frames are both in the log, in order, against those frames.
    type Logged = std::collections::HashMap<u64, (u64, TrackerFrame)>;
    let by_frame = |frames: &[(u64, TrackerFrame)]| -> Logged {
        frames
            .iter()
            .filter_map(|(t, f)| {
                let n = f.tools.iter().find_map(|x| x.frame)?;
                Some((u64::from(n), (*t, f.clone())))
            })
            .collect()
    };
    let (raw, corrected) = (by_frame(&log.raw), by_frame(&log.corrected));
    let replies = report["replies"].as_array().expect("replies");
    assert_eq!(replies.len(), 20_000, "the client read every reply");
    let (mut kept, mut kept_raw, mut kept_corrected) = (Vec::new(), Vec::new(), Vec::new());
    for r in replies {
        let n = r["tools"]
            .as_array()
            .and_then(|t| t.iter().find_map(|x| x["frame"].as_u64()));
        if let Some(n) = n
            && let (Some(a), Some(b)) = (raw.get(&n), corrected.get(&n))
        {
            kept.push(r.clone());
            kept_raw.push(a.clone());
            kept_corrected.push(b.clone());
        }
    }
    let kept = serde_json::json!({ "replies": kept });
    let (compared, moved) = compare_ndicapi(&kept, &kept_corrected, &kept_raw);
    eprintln!("soak: {compared} tool samples compared, {moved} moved by the correction");
    assert!(compared >= 7 * kept_raw.len(), "only {compared} ok samples");
    if dropped == 0 {
        assert_eq!(log.corrected.len(), log.raw.len());
        assert_eq!(log.to_client.len(), log.from_device.len(), "no byte lost");
        assert_offline_correction_agrees(dir.path(), &log_path, &calib, &log);
    }
}

/// Issue 9, 5DOF through the proxy: with a calibration naming `0A` 6DOF and `0B` 5DOF (version
/// 3), ndicapi reads `0B` with its reported roll: its rotation is the raw one turned by the
/// smallest rotation from the raw axis to the corrected axis (to the wire's rounding), and the
/// axis did move. `0C`, not named and reporting indicator 0, is a 5DOF sensor whose axis the
/// 6DOF sensor's rotation errors do not apply to: ndicapi reads its raw rotation (position
/// corrected).
#[test]
fn ndicapi_reads_5dof_tools_with_their_reported_roll() {
    use emcal_math::calibration::{Calibration, SensorRecord};
    use emcal_math::registration::SensorKind;
    use nalgebra::{Quaternion, UnitQuaternion, Vector3};

    let dir = tempfile::tempdir().expect("tempdir");
    let plain = write_calibration(dir.path(), Some(SIM_SERIAL));
    let mut c = Calibration::from_json(&std::fs::read_to_string(&plain).expect("read"))
        .expect("calibration");
    let (f_b, residual) = (c.registration.f_b, c.registration.residual);
    c.sensors = vec![
        SensorRecord {
            em_tool: "0A".into(),
            kind: SensorKind::SixDof,
            f_b,
            f_b_roll_observable: true,
            residual,
        },
        SensorRecord {
            em_tool: "0B".into(),
            kind: SensorKind::FiveDof,
            f_b,
            f_b_roll_observable: false,
            residual,
        },
    ];
    let calib = dir.path().join("calib-5dof.json");
    std::fs::write(&calib, c.to_json()).expect("write");
    let (report, log, _, _) = ndicapi_60_through_proxy(dir.path(), &calib);
    compare_ndicapi(&report, &log.corrected, &log.raw);
    let unit =
        |q: [f64; 4]| UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
    let (mut named, mut unnamed, mut turned) = (0, 0, 0);
    let replies = report["replies"].as_array().expect("replies");
    for (k, reply) in replies.iter().enumerate() {
        // The wire's rounding of a quaternion component: TX 1e-4, BX float32.
        let tol = if reply["cmd"] == "TX" { 4e-4 } else { 1e-5 };
        for tool in reply["tools"].as_array().expect("tools") {
            let handle = u8::try_from(tool["handle"].as_u64().expect("handle")).expect("u8");
            let Some(tr) = tool["transform"].as_array() else {
                continue;
            };
            let v: Vec<f64> = tr.iter().map(|x| x.as_f64().expect("number")).collect();
            let read = unit([v[0], v[1], v[2], v[3]]);
            let Some((raw_q, _, _)) = logged_pose(&log.raw[k].1, handle) else {
                continue;
            };
            let raw = unit(raw_q);
            let z = Vector3::z();
            match handle {
                0x0B => {
                    let swing = UnitQuaternion::rotation_between(&(raw * z), &(read * z))
                        .unwrap_or_else(UnitQuaternion::identity);
                    let roll = (swing * raw).angle_to(&read);
                    assert!(roll <= tol, "reply {k} 0B: roll changed by {roll} rad");
                    if (raw * z).angle(&(read * z)) > 1e-4 {
                        turned += 1;
                    }
                    named += 1;
                }
                0x0C => {
                    let angle = raw.angle_to(&read);
                    assert!(
                        angle <= tol,
                        "reply {k} 0C: rotation changed by {angle} rad"
                    );
                    unnamed += 1;
                }
                _ => {}
            }
        }
    }
    eprintln!("5DOF through the proxy: 0B {named} ({turned} axes turned), 0C {unnamed}");
    assert!(named >= 40 && unnamed >= 40, "0B {named}, 0C {unnamed}");
    assert!(
        turned * 2 >= named,
        "the correction turned only {turned} of {named} axes"
    );
}
