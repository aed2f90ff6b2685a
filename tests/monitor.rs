//! `emcal proxy --monitor` against the virtual Aurora (`emcal sim`), through the proxy's link:
//! a distortion event that moves a fixed sensor's corrected pose by 1 mm raises the alarm within
//! 0.5 s; ten quiet minutes raise none; with `--flag-distortion` ndicapi sees the
//! partially-out-of-volume bit on the corrected tool while the alarm lasts and nothing else changes.
//!
//! The virtual Aurora runs unpaced (`emcal sim --rate max`: every BX/TX is the next 40 Hz frame of
//! device time), so ten minutes of device time take seconds of wall time; the monitor times
//! samples by their frame numbers, so its "0.5 s" and "10 minutes" are device time, as they would
//! be on a real Aurora.

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use emcal_log::{AlarmState, Event, LogReader, MonitorSpec, TrackerFrame};
use emcal_ndi::client::{Client, ClientOptions};

use crate::proxy_common::{ProxyLog, read_log, start_proxy, write_calibration};
use crate::util::{PtyTransport, python, run_client, start_sim};

/// One sensor held still (the first of two static poses, held 800 s), no static field: only the event
/// moves it.
const STILL: &str = r#"
seed = 5
[field]
family = "none"
[registration]
kind = "static"
poses = 2
hold_s = 800.0
move_s = 0.5
"#;

/// A metal object 1 m above the volume with a 1 m reach: about 1 mm everywhere in the volume,
/// from `start_s` of device time.
fn with_event(start_s: f64) -> String {
    format!(
        "{STILL}\n[[events]]\nkind = \"distortion\"\nstart_s = {start_s}\nstrength = 1.0\n\
         centre = [0.0, 0.0, 750.0]\nradius_mm = 1000.0\n"
    )
}

const MONITOR: [&str; 4] = ["--monitor", "fixed:0A", "--monitor-threshold", "0.5,0.5"];

/// An alarm event: (log_time, state, spec, deviation_mm).
type Alarm = (u64, AlarmState, MonitorSpec, f64);

/// What a polling run left.
struct Polled {
    log: ProxyLog,
    alarms: Vec<Alarm>,
    stderr: String,
    /// The proxy's stdout (its exit summary).
    stdout: String,
    /// Wall time of the polling.
    wall: Duration,
    /// The frame numbers of 0x0A in the BX replies the client got.
    frames: Vec<u32>,
}

/// Runs the sim (unpaced) and the proxy with the monitor, polls `n` BX through the proxy with the
/// typed client; returns the proxy's log, its alarms and stderr, and the wall time of the polling.
fn poll_through_proxy(scenario: &str, n: usize) -> Polled {
    poll_with(scenario, n, &MONITOR)
}

/// [`poll_through_proxy`] with other monitor flags.
fn poll_with(scenario: &str, n: usize, monitor: &[&str]) -> Polled {
    let dir = tempfile::tempdir().expect("tempdir");
    let calib = write_calibration(dir.path(), None);
    let (sim, device) = start_sim(dir.path(), Some(scenario), &["--rate", "max"]);
    let calib_arg = calib.to_str().expect("utf-8");
    let mut extra = vec!["--calib", calib_arg, "--force-device"];
    extra.extend(monitor);
    let (proxy, link, log) = start_proxy(dir.path(), &device, &extra);
    let started = Instant::now();
    let mut frames = Vec::with_capacity(n);
    {
        let mut port = PtyTransport::open(&link);
        let options = ClientOptions::default().with_baud(115_200);
        let mut c = Client::new(&mut port, options);
        c.connect().expect("connect");
        c.init_wired_tools().expect("PINIT");
        c.enable_tools(|_| true).expect("PENA");
        c.start_tracking().expect("TSTART");
        for _ in 0..n {
            let bx = c.bx().expect("BX");
            let h = bx.reply.handles.iter().find(|h| h.handle == 0x0A);
            if let Some(emcal_ndi::codec::bx::HandleData::Valid { frame, .. }) = h.map(|h| h.data) {
                frames.push(frame);
            }
        }
        c.close().expect("close");
    }
    let wall = started.elapsed();
    let (status, stderr, stdout) = proxy.terminate_with_stdout(Duration::from_secs(20));
    assert!(status.success(), "{stderr}");
    sim.stop_ok();
    Polled {
        log: read_log(&log),
        alarms: alarms(&log),
        stderr,
        stdout: stdout.join("\n") + "\n",
        wall,
        frames,
    }
}

/// The alarm events of a log.
fn alarms(path: &Path) -> Vec<Alarm> {
    let mut out = Vec::new();
    for message in LogReader::open(path).expect("open the proxy log") {
        let m = message.expect("message");
        if m.topic() != emcal_log::EVENTS {
            continue;
        }
        if let Event::DistortionAlarm {
            state,
            spec,
            deviation_mm,
            ..
        } = Event::decode(m.topic(), m.log_time, &m.data).expect("event")
        {
            out.push((m.log_time, state, spec, deviation_mm));
        }
    }
    out
}

/// (frame number, position) of tool 0x0A in each frame of a topic.
fn track(frames: &[(u64, TrackerFrame)]) -> Vec<(u64, u32, [f64; 3])> {
    frames
        .iter()
        .filter_map(|(lt, f)| {
            let tool = f.tools.iter().find(|t| t.handle == 0x0A)?;
            Some((*lt, tool.frame?, tool.t?))
        })
        .collect()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn mean(points: &[[f64; 3]]) -> [f64; 3] {
    let n = points.len().max(1) as f64;
    [0, 1, 2].map(|i| points.iter().map(|p| p[i]).sum::<f64>() / n)
}

/// The one alarm of a run whose `track` (log time, frame, position) moves by 1 mm after the first
/// 3 s: asserts the move (0.8-1.2 mm, from the first frame 0.5 mm off the first 3 s's mean and
/// staying off), one `raised` alarm for `want` with a deviation over the threshold, logged at a
/// frame of the track within 0.5 s of device time of the move; returns (move mm, onset frame,
/// alarm frame, delay s).
fn assert_alarm_follows_move(
    track: &[(u64, u32, [f64; 3])],
    events: &[Alarm],
    want: MonitorSpec,
) -> (f64, u32, u32, f64) {
    assert!(track.len() >= 470, "{} frames tracked", track.len());
    let before = mean(&track[..120].iter().map(|c| c.2).collect::<Vec<_>>());
    let off = |k: usize| dist(track[k].2, before) > 0.5;
    let onset = (120..track.len() - 5)
        .find(|&k| (k..k + 5).all(off))
        .expect("the event moves the watched pose");
    let after = mean(&track[onset + 40..].iter().map(|c| c.2).collect::<Vec<_>>());
    let moved = dist(after, before);
    assert!((0.8..1.2).contains(&moved), "moved {moved} mm");
    assert_eq!(events.len(), 1, "{events:?}");
    let (t, state, spec, deviation) = events[0];
    assert_eq!((state, spec), (AlarmState::Raised, want));
    assert!(deviation > 0.5, "{deviation}");
    let alarm_frame = track
        .iter()
        .find(|c| c.0 == t)
        .expect("the alarm is logged at its frame's time")
        .1;
    let delay_s = f64::from(alarm_frame - track[onset].1) / 40.0;
    assert!(
        (0.0..=0.5).contains(&delay_s),
        "alarm {delay_s} s after the move"
    );
    (moved, track[onset].1, alarm_frame, delay_s)
}

#[test]
fn monitor_raises_within_half_a_second_of_a_1mm_distortion() {
    let Polled {
        log,
        alarms: events,
        stderr,
        stdout,
        wall,
        ..
    } = poll_through_proxy(&with_event(6.0), 480);
    let corrected = track(&log.corrected);
    let (moved, onset, alarm_frame, delay_s) =
        assert_alarm_follows_move(&corrected, &events, MonitorSpec::Fixed(0x0A));
    eprintln!(
        "moved {moved:.3} mm at frame {onset}; alarm at frame {alarm_frame}: {delay_s:.3} s of \
         device time later ({} BX in {wall:?} of wall time)",
        corrected.len()
    );
    assert!(
        stderr.contains("distortion alarm raised (fixed:0A)"),
        "{stderr}"
    );
    // The exit summary counts it, and the event has not gone: the alarm is still up.
    assert!(
        stdout.contains("distortion alarms (fixed:0A): 1 raised, one still up\n"),
        "{stdout}"
    );
}

#[test]
fn ten_quiet_minutes_raise_no_alarm() {
    // 10 min at 40 Hz, plus the 2 s reference.
    let n = 600 * 40 + 100;
    let polled = poll_through_proxy(STILL, n);
    let frames = &polled.frames;
    assert_eq!(frames.len(), n, "every BX reports 0x0A");
    assert!(
        frames.windows(2).all(|w| w[1] == w[0] + 1),
        "one new frame per BX"
    );
    let span_s = f64::from(frames[n - 1] - frames[0]) / 40.0;
    eprintln!(
        "{span_s:.1} s of device time in {:?} of wall time",
        polled.wall
    );
    assert!(span_s >= 600.0, "{span_s} s");
    // The stderr line is written for every change; the log may drop records under this load
    // (counted), never the stderr line.
    assert!(
        !polled.stderr.contains("distortion alarm"),
        "{}",
        polled.stderr
    );
    assert!(polled.alarms.is_empty(), "{:?}", polled.alarms);
    // The exit summary's count.
    assert!(
        polled
            .stdout
            .contains("distortion alarms (fixed:0A): 0 raised\n"),
        "{}",
        polled.stdout
    );
}

/// Two 6DOF sensors on one tool (0A, and 0B 70 mm beside it), held still as in [`STILL`].
fn pair_scenario() -> String {
    format!(
        "{STILL}\n[[tools]]\nkind = \"6dof\"\nf_b = {{ q = [1.0, 0.0, 0.0, 0.0], t = [0.0, 0.0, 80.0] }}\n\
         [[tools]]\nkind = \"6dof\"\nf_b = {{ q = [1.0, 0.0, 0.0, 0.0], t = [70.0, 0.0, 80.0] }}\n"
    )
}

/// The mean raw position of `handle` over a proxy log's frames.
fn raw_position(log: &ProxyLog, handle: u8) -> [f64; 3] {
    let at: Vec<[f64; 3]> = log
        .raw
        .iter()
        .filter_map(|(_, f)| f.tools.iter().find(|t| t.handle == handle)?.t)
        .collect();
    assert!(at.len() > 100, "{} frames of {handle:02X}", at.len());
    mean(&at)
}

const PAIR_MONITOR: [&str; 4] = ["--monitor", "pair:0A:0B", "--monitor-threshold", "0.5,0.5"];

#[test]
fn pair_monitor_raises_within_half_a_second_of_a_1mm_relative_move_and_not_without_one() {
    // Quiet: ten minutes of device time with both sensors still raise nothing.
    let quiet = poll_with(&pair_scenario(), 600 * 40 + 100, &PAIR_MONITOR);
    assert!(quiet.alarms.is_empty(), "{:?}", quiet.alarms);
    assert!(
        quiet
            .stdout
            .contains("distortion alarms (pair:0A:0B): 0 raised\n"),
        "{}",
        quiet.stdout
    );
    // Where the two sensors are (no field: measured is true up to noise), then a metal object
    // centred on 0B reaching 0A: 0A is pushed by 1 mm, 0B not at all (docs/scenario.md, events).
    let (a, b) = (
        raw_position(&quiet.log, 0x0A),
        raw_position(&quiet.log, 0x0B),
    );
    let reach = dist(a, b);
    let scenario = format!(
        "{}\n[[events]]\nkind = \"distortion\"\nstart_s = 6.0\nstrength = 1.0\n\
         centre = [{}, {}, {}]\nradius_mm = {reach}\n",
        pair_scenario(),
        b[0],
        b[1],
        b[2]
    );
    let polled = poll_with(&scenario, 480, &PAIR_MONITOR);
    let a_track = track(&polled.log.corrected);
    let b_of = |frame: u32| {
        polled.log.corrected.iter().find_map(|(_, f)| {
            let t = f.tools.iter().find(|t| t.handle == 0x0B)?;
            (t.frame == Some(frame)).then_some(t.t).flatten()
        })
    };
    // The relative position (B − A in the field's axes; the tool does not turn) per frame.
    let rel: Vec<(u64, u32, [f64; 3])> = a_track
        .iter()
        .filter_map(|&(lt, frame, pa)| {
            let pb = b_of(frame)?;
            Some((lt, frame, [0, 1, 2].map(|i| pb[i] - pa[i])))
        })
        .collect();
    let (moved, onset, alarm_frame, delay_s) =
        assert_alarm_follows_move(&rel, &polled.alarms, MonitorSpec::Pair(0x0A, 0x0B));
    eprintln!(
        "pair: relative move {moved:.3} mm at frame {onset}; alarm at frame {alarm_frame}: \
         {delay_s:.3} s later"
    );
    assert!(
        polled
            .stdout
            .contains("distortion alarms (pair:0A:0B): 1 raised, one still up\n"),
        "{}",
        polled.stdout
    );
}

#[test]
fn ndicapi_sees_partially_out_of_volume_while_the_alarm_lasts() {
    python();
    let dir = tempfile::tempdir().expect("tempdir");
    let calib = write_calibration(dir.path(), None);
    let (sim, device) = start_sim(dir.path(), Some(&with_event(4.0)), &["--rate", "max"]);
    let calib_arg = calib.to_str().expect("utf-8");
    let mut extra = vec!["--calib", calib_arg, "--force-device", "--flag-distortion"];
    extra.extend(MONITOR);
    let (proxy, link, log_path) = start_proxy(dir.path(), &device, &extra);
    // 300 BX then 300 TX, unpaced: the event arrives at about the 160th BX.
    let args = [link.as_os_str(), "300".as_ref(), "0".as_ref()];
    let (report, _) = run_client(sim, "ndicapi_client.py", &args);
    let (status, stderr) = proxy.terminate(Duration::from_secs(20));
    assert!(status.success(), "{stderr}");
    let events = alarms(&log_path);
    assert_eq!(events.len(), 1, "{events:?}");
    let log = read_log(&log_path);
    // What the proxy sent for each frame of 0x0A (its corrected log: the device's port status).
    let sent: HashMap<u32, (u32, [f64; 3])> = log
        .corrected
        .iter()
        .filter_map(|(_, f)| {
            let t = f.tools.iter().find(|t| t.handle == 0x0A)?;
            Some((t.frame?, (t.port_status?, t.t?)))
        })
        .collect();
    let alarm_frame = log
        .corrected
        .iter()
        .find(|(lt, _)| *lt == events[0].0)
        .and_then(|(_, f)| f.tools.iter().find(|t| t.handle == 0x0A)?.frame)
        .expect("the alarm's frame");
    let (mut flagged, mut plain) = (0, 0);
    for reply in report["replies"].as_array().expect("replies") {
        let kind = reply["cmd"].as_str().expect("cmd");
        let tool = &reply["tools"][0];
        assert_eq!(tool["handle"], 0x0A);
        let frame = u32::try_from(tool["frame"].as_u64().expect("frame")).expect("u32");
        // ndicapi sign-extends a status byte >= 0x80 (ndi-protocol.md, ndicapi quirks): 0xB1
        // comes back as 0xFF..FFB1. The wire's byte is the low one.
        let raw = tool["port_status"]
            .as_u64()
            .or_else(|| tool["port_status"].as_i64().map(|v| v as u64))
            .unwrap_or_else(|| panic!("{kind}: {tool}"));
        let (logged, t) = sent
            .get(&frame)
            .copied()
            .unwrap_or_else(|| panic!("{kind} frame {frame}"));
        // Flagged from the reply after the one that raised the alarm; the event stays, so does
        // the alarm.
        let want = if frame > alarm_frame {
            logged | 0x80
        } else {
            logged
        };
        assert_eq!(
            raw & 0xFF,
            u64::from(want),
            "{kind} frame {frame} (alarm at {alarm_frame})"
        );
        // BX's bytes are sign-extended by ndicapi, TX's hex digits are not.
        let extended = if want & 0x80 != 0 && kind == "BX" {
            u64::MAX >> 8
        } else {
            0
        };
        assert_eq!(raw >> 8, extended, "{kind} {raw:X}");
        if frame > alarm_frame {
            flagged += 1
        } else {
            plain += 1
        }
        // The pose is what the proxy corrected, to the wire's precision.
        let v: Vec<f64> = tool["transform"]
            .as_array()
            .unwrap_or_else(|| panic!("{kind} {frame}: {}", tool["transform"]))
            .iter()
            .map(|x| x.as_f64().expect("number"))
            .collect();
        let tol = if kind == "BX" { 1e-3 } else { 0.006 };
        for i in 0..3 {
            assert!(
                (v[4 + i] - t[i]).abs() <= tol,
                "{kind} frame {frame}: {v:?} vs {t:?}"
            );
        }
    }
    eprintln!("alarm at frame {alarm_frame}: {plain} replies plain, {flagged} flagged");
    assert!(
        plain >= 100 && flagged >= 400,
        "{plain} plain, {flagged} flagged"
    );
}
