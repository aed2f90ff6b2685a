//! The real `ndicapi` client (the C library PLUS Toolkit uses, through its Python binding) against
//! `emcal sim`: probe, open, INIT, COMM 115200, tool set-up, TSTART, 200 BX + 200 TX, TSTOP. Every
//! pose it read must be what `--truth-log` says the device sent for that handle and frame, and lie
//! within a few σ of the truth seen through the scenario's distortion field; frame numbers must
//! advance at 40 Hz of wall time.

use std::collections::HashMap;
use std::path::Path;

use emcal_log::{AURORA_FRAMES, LogReader, TRUTH_AURORA, ToolStatus};
use nalgebra::{Point3, UnitQuaternion, Vector3};
use serde_json::Value;

use crate::util::{python, run_client, start_sim, u64s};

/// Two 6DOF tools and a dual-5DOF port (four handles); default field, noise, rates.
pub const SCENARIO: &str = r#"
seed = 7
[[tools]]
kind = "6dof"
[[tools]]
kind = "6dof"
[[tools]]
kind = "dual-5dof"
"#;

/// What the device sent for one (handle, frame): every encoding of it (BX float32, TX text).
#[derive(Debug, Default)]
struct Sent {
    poses: Vec<([f64; 4], [f64; 3])>,
    truth: Option<([f64; 4], [f64; 3])>,
}

fn read_truth_log(path: &Path) -> HashMap<(u8, u32), Sent> {
    let mut sent: HashMap<(u8, u32), Sent> = HashMap::new();
    let reader = LogReader::open(path).expect("open truth log");
    for message in reader {
        let message = message.expect("truth log message");
        let topic = message.topic().to_owned();
        if topic != AURORA_FRAMES && topic != TRUTH_AURORA {
            continue;
        }
        let frame = message.tracker_frame().expect("tracker frame");
        for tool in frame.tools {
            if tool.status != ToolStatus::Ok {
                continue;
            }
            let (Some(q), Some(t), Some(f)) = (tool.q, tool.t, tool.frame) else {
                panic!("ok tool without pose/frame on {topic}");
            };
            let entry = sent.entry((tool.handle, f)).or_default();
            if topic == AURORA_FRAMES {
                entry.poses.push((q, t));
            } else {
                entry.truth = Some((q, t));
            }
        }
    }
    sent
}

fn quat(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
}

#[test]
fn ndicapi_reads_exactly_what_the_device_sent() {
    python();
    let dir = tempfile::tempdir().expect("tempdir");
    let truth_path = dir.path().join("truth.mcap");
    let truth_arg = truth_path.to_str().expect("utf-8");
    let (sim, link) = start_sim(dir.path(), Some(SCENARIO), &["--truth-log", truth_arg]);

    let (report, _) = run_client(
        sim,
        "ndicapi_client.py",
        &[link.as_os_str(), "200".as_ref()],
    );

    assert_eq!(report["probe"], 0, "ndiProbe must succeed");
    assert!(
        report["probe_s"].as_f64().expect("probe_s") < 1.0,
        "{}",
        report["probe_s"]
    );
    assert!(
        report["ver0"]
            .as_str()
            .expect("ver0")
            .contains("Freeze Tag:")
    );
    let handles = u64s(&report["handles"]);
    assert_eq!(
        handles,
        vec![0x0A, 0x0B, 0x0C, 0x0D],
        "two 6DOF + a dual-5DOF port"
    );

    let sent = read_truth_log(&truth_path);
    let scenario = emcal_sim::Scenario::from_toml_str(SCENARIO).expect("scenario");
    let scene = emcal_sim::Scene::new(&scenario, scenario.seed).expect("scene");
    let sigma_p = scenario.noise.em_position_mm;
    let sigma_r = scenario.noise.em_orientation_deg.to_radians();

    let replies = report["replies"].as_array().expect("replies");
    assert_eq!(replies.len(), 400);
    let mut checked = 0usize;
    let mut beyond_4sigma = 0usize;
    let mut axes = 0usize;
    let mut sum_sq = 0.0;
    for (kind, rounding_p, rounding_q) in [("BX", 1e-4, 1e-6), ("TX", 0.005 + 1e-9, 0.5e-4 + 1e-9)]
    {
        let of_kind: Vec<&Value> = replies.iter().filter(|r| r["cmd"] == kind).collect();
        assert_eq!(of_kind.len(), 200, "{kind} replies");
        let mut first: Option<(f64, f64)> = None;
        let mut last = (0.0, 0.0);
        let mut prev_frame = 0u64;
        for reply in &of_kind {
            let t = reply["t"].as_f64().expect("t");
            for tool in reply["tools"].as_array().expect("tools") {
                let handle = u8::try_from(tool["handle"].as_u64().expect("handle")).expect("u8");
                let frame = tool["frame"].as_u64().expect("frame");
                assert!(frame >= prev_frame, "frame numbers never go back");
                let tr = tool["transform"].as_array().unwrap_or_else(|| {
                    panic!("{kind} {handle:02X} frame {frame}: {}", tool["transform"])
                });
                let v: Vec<f64> = tr.iter().map(|x| x.as_f64().expect("number")).collect();
                let (q, p) = ([v[0], v[1], v[2], v[3]], [v[4], v[5], v[6]]);
                let frame32 = u32::try_from(frame).expect("u32 frame");
                let entry = sent.get(&(handle, frame32)).unwrap_or_else(|| {
                    panic!("{kind} {handle:02X} frame {frame} not in the truth log")
                });
                // Exactly what the device sent (in one of the encodings it sent for this frame).
                let same = entry.poses.iter().any(|(sq, sp)| {
                    (0..4).all(|i| (sq[i] - q[i]).abs() <= 1e-9)
                        && (0..3).all(|i| (sp[i] - p[i]).abs() <= 1e-9)
                });
                assert!(
                    same,
                    "{kind} {handle:02X} frame {frame}: read {q:?} {p:?}, sent {:?}",
                    entry.poses
                );
                // Within a few σ of the truth seen through the distortion field.
                let (tq, tp) = entry.truth.expect("truth beside the sent frame");
                let truth_p = Point3::from(tp);
                let (e, r) = scene.field().eval(&truth_p);
                let expected = truth_p.coords + e;
                let d = Vector3::from(p) - expected;
                for i in 0..3 {
                    let z = d[i].abs() / sigma_p;
                    axes += 1;
                    sum_sq += z * z;
                    if d[i].abs() > 4.0 * sigma_p + rounding_p {
                        beyond_4sigma += 1;
                    }
                    assert!(
                        d[i].abs() <= 6.0 * sigma_p + rounding_p,
                        "{kind} {handle:02X} frame {frame}: axis {i} off by {} mm",
                        d[i]
                    );
                }
                let err = UnitQuaternion::from_scaled_axis(r);
                let bound = 6.0 * 3f64.sqrt() * sigma_r + 4.0 * rounding_q;
                let angle = if handle <= 0x0B {
                    // 6DOF: the whole orientation, the error in the sensor's frame.
                    (quat(tq) * err).angle_to(&quat(q))
                } else {
                    // 5DOF (the dual port): only the coil axis is measured, its error in the
                    // tracker's frame (a function of position and true axis); the roll is
                    // arbitrary.
                    let z = Vector3::z();
                    ((err * quat(tq)) * z).angle(&(quat(q) * z))
                };
                assert!(
                    angle <= bound,
                    "{kind} {handle:02X} frame {frame}: orientation off by {angle} rad"
                );
                checked += 1;
                prev_frame = frame;
                if handle == 0x0A {
                    first.get_or_insert((t, frame as f64));
                    last = (t, frame as f64);
                }
            }
        }
        // 40 Hz of wall time, measured on the client's clock over the run of this kind.
        let (t0, f0) = first.expect("frames");
        let rate = (last.1 - f0) / (last.0 - t0);
        eprintln!("{kind}: frames advance at {rate:.3} Hz of the client's clock");
        assert!(
            (rate - 40.0).abs() < 2.0,
            "{kind}: frames advance at {rate:.2} Hz"
        );
    }
    assert_eq!(checked, 400 * 4);
    let rms_z = (sum_sq / axes as f64).sqrt();
    eprintln!(
        "position residual rms {rms_z:.3} σ over {axes} axis samples, {beyond_4sigma} beyond 4σ"
    );
    assert!(
        (0.7..1.3).contains(&rms_z),
        "position noise is {rms_z:.3} σ (rms), expected ~1"
    );
    assert!(
        beyond_4sigma * 1000 <= axes,
        "{beyond_4sigma} of {axes} axis samples beyond 4σ"
    );
}
