//! `emcal record` against `emcal sim` (virtual Aurora and virtual Polaris-like reference on ptys):
//! both topics, first arrivals only at the devices' frame rates, every frame equal to what the sim
//! says it sent (its truth log), dual-5DOF ports, and clear refusals; and emcal-ndi's typed client
//! against the virtual device over its pty (rate probing, device errors, the break path).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use emcal_log::{AURORA_FRAMES, LogReader, LogRecord, REFERENCE_FRAMES, ToolStatus, TrackerFrame};

use emcal_ndi::client::requests::{Comm, Pinit, Ver};
use emcal_ndi::client::{Client, ClientOptions};

use crate::util::{PtyTransport, Running, emcal, emcal_bin, run_with_timeout};

/// (handle, frame) -> (log_time, tool) of the ok tools of a topic (first arrivals).
type Tools = BTreeMap<(u8, u32), (u64, emcal_log::ToolRecord)>;

fn tools(path: &Path, topic: &str) -> Tools {
    let frames = emcal_log::read_frames(path, topic).expect("read frames");
    assert!(
        frames.truncated.is_none(),
        "{} is truncated",
        path.display()
    );
    let mut out = Tools::new();
    for (t, f) in &frames.frames {
        for tool in &f.tools {
            if let Some(frame) = tool.frame {
                out.entry((tool.handle, frame))
                    .or_insert((*t, tool.clone()));
            }
        }
    }
    out
}

fn raw_messages(path: &Path, topic: &str) -> Vec<(u64, TrackerFrame)> {
    LogReader::open(path)
        .expect("open")
        .filter_map(|m| {
            let m = m.expect("message");
            (m.topic() == topic).then(|| (m.log_time, m.tracker_frame().expect("frame")))
        })
        .collect()
}

fn session_metadata(path: &Path) -> BTreeMap<String, String> {
    let mut reader = LogReader::open(path).expect("open");
    while let Some(r) = reader.next_record() {
        if let LogRecord::Metadata { name, map } = r.expect("record")
            && name == emcal_log::SESSION_METADATA
        {
            return map;
        }
    }
    panic!(
        "no {} metadata in {}",
        emcal_log::SESSION_METADATA,
        path.display()
    );
}

fn start_sim(dir: &Path, scenario: &str, reference: bool) -> Running {
    let scenario_path = dir.join("scenario.toml");
    std::fs::write(&scenario_path, scenario).expect("scenario");
    let mut cmd = Command::new(emcal_bin());
    cmd.args(["sim", "--link"])
        .arg(dir.join("aurora"))
        .arg("--scenario")
        .arg(&scenario_path)
        .arg("--truth-log")
        .arg(dir.join("truth.mcap"));
    if reference {
        cmd.arg("--reference-link").arg(dir.join("ref"));
    }
    let mut sim = Running::spawn(cmd);
    sim.wait_ready(&dir.join("aurora"), Duration::from_secs(20));
    if reference {
        sim.wait_ready(&dir.join("ref"), Duration::from_secs(20));
    }
    sim
}

/// Consecutive frame numbers of one handle: the share of steps that are exactly +1.
fn unit_steps(frames: &BTreeSet<u32>) -> f64 {
    let v: Vec<u32> = frames.iter().copied().collect();
    let ones = v.windows(2).filter(|w| w[1] == w[0] + 1).count();
    ones as f64 / (v.len().saturating_sub(1)).max(1) as f64
}

#[test]
fn record_both_devices_first_arrivals_match_the_sims_truth_log() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let sim = start_sim(d, "seed = 5\n", true);
    let rom = d.join("body.rom");
    std::fs::write(&rom, (0..150u8).collect::<Vec<u8>>()).expect("rom");
    let out = d.join("rec.mcap");
    let mut cmd = emcal(&["record", "--duration", "2.5", "--device"]);
    cmd.arg(d.join("aurora"))
        .arg("--reference")
        .arg(d.join("ref"))
        .arg("--reference-rom")
        .arg(format!("01={}", rom.display()))
        .arg("--out")
        .arg(&out);
    let rec = run_with_timeout(cmd, Duration::from_secs(30));
    let sim_stderr = sim.stop_ok();
    assert!(
        rec.status.success(),
        "record failed: {}\nsim: {sim_stderr}",
        String::from_utf8_lossy(&rec.stderr)
    );
    let summary = String::from_utf8_lossy(&rec.stdout);
    assert!(
        summary.contains("aurora") && summary.contains("reference"),
        "{summary}"
    );

    let truth = d.join("truth.mcap");
    for (topic, handle, rate) in [
        (AURORA_FRAMES, 0x0Au8, 40.0),
        (REFERENCE_FRAMES, 0x01, 60.0),
    ] {
        // One message per new frame: the log itself holds no repeats.
        let messages = raw_messages(&out, topic);
        let mut seen = BTreeSet::new();
        for (_, f) in &messages {
            let tool = f.tools.iter().find(|t| t.handle == handle).expect("tool");
            assert_eq!(tool.status, ToolStatus::Ok, "{topic}: {tool:?}");
            assert!(
                seen.insert(tool.frame.expect("frame")),
                "{topic}: repeated frame"
            );
        }
        let n = messages.len() as f64;
        assert!(
            (n - 2.5 * rate).abs() < 0.12 * 2.5 * rate,
            "{topic}: {n} frames in 2.5 s at {rate} Hz"
        );
        assert!(
            unit_steps(&seen) > 0.97,
            "{topic}: frames skipped: {seen:?}"
        );
        // log_time increases.
        assert!(
            messages.windows(2).all(|w| w[0].0 < w[1].0),
            "{topic}: log_time order"
        );

        // Every frame equals what the sim sent, and nothing the sim sent is missing.
        let ours = tools(&out, topic);
        let sent = tools(&truth, topic);
        assert_eq!(
            ours.keys().collect::<Vec<_>>(),
            sent.keys().collect::<Vec<_>>(),
            "{topic}: the recorded frames are not the frames the sim sent"
        );
        for (key, (t, tool)) in &ours {
            let (t_sent, sent_tool) = &sent[key];
            assert_eq!(tool.q, sent_tool.q, "{topic} {key:?}");
            assert_eq!(tool.t, sent_tool.t, "{topic} {key:?}");
            assert_eq!(tool.port_status, sent_tool.port_status, "{topic} {key:?}");
            let dt = (*t as i64 - *t_sent as i64).abs();
            assert!(
                dt < 50_000_000,
                "{topic} {key:?}: log_time {dt} ns from the sim's"
            );
        }
    }
    let meta = session_metadata(&out);
    assert_eq!(meta.get("aurora_handles").map(String::as_str), Some("0A"));
    assert_eq!(
        meta.get("reference_handles").map(String::as_str),
        Some("01")
    );
    assert_eq!(
        meta.get("device_serial").map(String::as_str),
        Some("D4-04652")
    );
    assert!(
        meta.get("device_version")
            .is_some_and(|v| v.contains("NDI S/N"))
    );
    assert!(
        meta.get("reference_version")
            .is_some_and(|v| v.contains("Polaris"))
    );
}

#[test]
fn record_brings_up_both_channels_of_a_dual_5dof_port() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let sim = start_sim(
        d,
        "seed = 2\n[[tools]]\nkind = \"dual-5dof\"\n[[tools]]\nkind = \"6dof\"\n",
        false,
    );
    let out = d.join("rec.mcap");
    let mut cmd = emcal(&[
        "record",
        "--duration",
        "1.5",
        "--baud",
        "230400",
        "--device",
    ]);
    cmd.arg(d.join("aurora")).arg("--out").arg(&out);
    let rec = run_with_timeout(cmd, Duration::from_secs(30));
    let sim_stderr = sim.stop_ok();
    assert!(
        rec.status.success(),
        "record failed: {}\nsim: {sim_stderr}",
        String::from_utf8_lossy(&rec.stderr)
    );
    let meta = session_metadata(&out);
    let handles = meta.get("aurora_handles").cloned().unwrap_or_default();
    let mut hs: Vec<&str> = handles.split(',').collect();
    hs.sort_unstable();
    assert_eq!(hs, ["0A", "0B", "0C"], "handles {handles}");
    assert_eq!(meta.get("aurora_baud").map(String::as_str), Some("230400"));
    let messages = raw_messages(&out, AURORA_FRAMES);
    assert!(messages.len() > 45, "{} frames in 1.5 s", messages.len());
    for (_, f) in &messages {
        let mut ok: Vec<u8> = f
            .tools
            .iter()
            .filter(|t| t.status == ToolStatus::Ok)
            .map(|t| t.handle)
            .collect();
        ok.sort_unstable();
        assert_eq!(
            ok,
            [0x0A, 0x0B, 0x0C],
            "every reply carries all three sensors"
        );
        // The two channels of the dual port share the frame number and the port status bits 0-3.
        let frames: BTreeSet<u32> = f.tools.iter().filter_map(|t| t.frame).collect();
        assert_eq!(frames.len(), 1);
    }
}

#[test]
fn record_refuses_unknown_tools_and_a_reference_without_tool_definitions() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let sim = start_sim(d, "seed = 3\n", true);
    let out = d.join("rec.mcap");
    let mut cmd = emcal(&["record", "--duration", "1", "--tools", "0A,0D", "--device"]);
    cmd.arg(d.join("aurora")).arg("--out").arg(&out);
    let bad_tool = run_with_timeout(cmd, Duration::from_secs(30));
    let mut cmd = emcal(&["record", "--duration", "1", "--device"]);
    cmd.arg(d.join("aurora"))
        .arg("--reference")
        .arg(d.join("ref"))
        .arg("--out")
        .arg(&out);
    let no_rom = run_with_timeout(cmd, Duration::from_secs(30));
    // After both refusals the devices still work (they were returned to 9600).
    let mut cmd = emcal(&["record", "--duration", "0.5", "--device"]);
    cmd.arg(d.join("aurora")).arg("--out").arg(&out);
    let good = run_with_timeout(cmd, Duration::from_secs(30));
    sim.stop_ok();

    let err = String::from_utf8_lossy(&bad_tool.stderr);
    assert!(!bad_tool.status.success());
    assert!(
        err.contains("0D") && err.contains("the device has: 0A"),
        "stderr: {err}"
    );
    let err = String::from_utf8_lossy(&no_rom.stderr);
    assert!(!no_rom.status.success());
    assert!(err.contains("--reference-rom"), "stderr: {err}");
    assert!(
        good.status.success(),
        "{}",
        String::from_utf8_lossy(&good.stderr)
    );
    assert!(raw_messages(&out, AURORA_FRAMES).len() > 10);
}

#[test]
fn typed_client_probes_rates_reports_errors_and_resets_with_a_break() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, link) = crate::util::start_sim(dir.path(), None, &[]);
    let mut port = PtyTransport::open(&link);
    {
        // A session that switches to 115200 and leaves the device tracking there.
        let options = ClientOptions::default()
            .with_baud(115_200)
            .with_close_on_drop(false);
        let mut c = Client::new(&mut port, options);
        c.connect().expect("connect");
        assert_eq!(c.baud(), 115_200);
        let ver = c.send(&Ver(0)).expect("VER 0");
        assert!(ver.serial_number().is_some(), "{ver:?}");
        let e = c.send(&Pinit(0xFF)).expect_err("a handle never assigned");
        assert_eq!(e.device_code(), Some(0x08), "{e}");
        assert!(e.to_string().contains("PINIT FF"), "{e}");
        c.init_wired_tools().expect("PINIT");
        let handles = c.enable_tools(|_| true).expect("PENA");
        assert!(!handles.is_empty());
        c.start_tracking().expect("TSTART");
        let bx = c.bx().expect("BX");
        assert_eq!(bx.reply.handles.len(), handles.len());
    }
    {
        // The next session finds it at 115200, tracking: TSTOP, INIT, back to 9600.
        let mut c = Client::new(&mut port, ClientOptions::default().with_baud(9600));
        c.connect()
            .expect("connect to a device left tracking at 115200");
        assert_eq!(c.baud(), 9600);
        // A rate no pty client can follow: only a break brings the device back.
        let odd = emcal_ndi::CommSettings {
            baud: emcal_ndi::Baud::B14400,
            ..emcal_ndi::CommSettings::default()
        };
        c.send(&Comm(odd)).expect("COMM 14400");
        c.connect().expect("connect through a break");
        assert_eq!(c.baud(), 9600);
        c.send(&Ver(0)).expect("VER 0 after the reset");
        c.close().expect("close");
    }
    drop(port);
    let stderr = sim.stop_ok();
    assert!(stderr.contains("break inferred"), "{stderr}");
}
