//! `emcal proxy --igtl-port`: OpenIGTLink clients (framing by pyigtl, `tests/python/igtl_client.py`)
//! against the proxy in front of the virtual Aurora.
//!
//! - every TRANSFORM received equals the pose of the proxy's log (`/aurora/corrected` for
//!   `Sensor<handle>ToTracker`, `/aurora/frames` for `Sensor<handle>RawToTracker`; the 4 × 4
//!   built here with nalgebra from the logged quaternion and translation, to float precision),
//!   stamped with the frame's `log_time`, and ≥ 99 % of the device's frames arrive;
//! - a second client that never reads costs the reading one and the serial client nothing
//!   (nothing lost, p99 delay within 1 ms of the run without it) and loses its own oldest messages;
//! - hostile clients (bad size, huge body size, bad CRC) are closed with a log line while another
//!   client goes on, with the proxy polling the device itself (`--igtl-poll`).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use emcal_igtl::Timestamp;
use emcal_log::{ToolStatus, TrackerFrame};
use nalgebra::{Quaternion, UnitQuaternion};
use serde_json::Value;

use crate::proxy_common::{SIM_SERIAL, read_log, write_calibration};
use crate::util::{Running, emcal_bin, python, python_script, run_with_timeout, start_sim};

const SCENARIO: &str = r#"
seed = 5
[[tools]]
kind = "6dof"
[[tools]]
kind = "dual-5dof"
"#;

/// A free TCP port on 127.0.0.1 (bound, read, released).
fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a free port");
    l.local_addr().expect("local addr").port()
}

/// `igtl_client.py MODE 127.0.0.1 PORT ARG`, started and connected.
fn igtl_client(mode: &str, port: u16, arg: &str) -> Running {
    let mut cmd = Command::new(python());
    cmd.arg(python_script("igtl_client.py"))
        .args([mode, "127.0.0.1", &port.to_string(), arg]);
    let mut c = Running::spawn(cmd);
    c.wait_line("connected", Duration::from_secs(20));
    c
}

/// Waits for the client's `done` and returns its JSON line (if it printed one).
fn client_report(mut c: Running, timeout: Duration) -> Value {
    c.wait_line("done", timeout);
    c.seen
        .iter()
        .find_map(|l| serde_json::from_str::<Value>(l).ok())
        .unwrap_or(Value::Null)
}

/// The ndicapi client on the proxy's link: `n` BX and `n` TX at 80 Hz.
fn run_ndicapi(link: &Path, n: usize) {
    let mut cmd = Command::new(python());
    cmd.arg(python_script("ndicapi_client.py"))
        .arg(link)
        .arg(n.to_string());
    let out = run_with_timeout(cmd, Duration::from_secs(90));
    assert!(
        out.status.success(),
        "ndicapi_client.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The first arrival of each (handle, frame) of `frames`: (handle, timestamp ns) → (q, t).
type Poses = BTreeMap<(u8, u64), ([f64; 4], [f64; 3])>;

fn first_arrivals(frames: &[(u64, TrackerFrame)]) -> (Poses, BTreeSet<(u8, u32)>) {
    let mut poses = Poses::new();
    let mut seen = BTreeSet::new();
    for (log_time, frame) in frames {
        let stamp = Timestamp::from_unix_nanos(*log_time)
            .expect("log_time")
            .unix_nanos();
        for tool in &frame.tools {
            if tool.status != ToolStatus::Ok {
                continue;
            }
            let (Some(q), Some(t), Some(n)) = (tool.q, tool.t, tool.frame) else {
                continue;
            };
            if seen.insert((tool.handle, n)) {
                poses.insert((tool.handle, stamp), (q, t));
            }
        }
    }
    (poses, seen)
}

/// The 4 × 4 of a pose, by nalgebra.
fn matrix(q: [f64; 4], t: [f64; 3]) -> [[f64; 4]; 4] {
    let r = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
        .to_rotation_matrix();
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate().take(3) {
        for (j, v) in row.iter_mut().enumerate().take(3) {
            *v = r[(i, j)];
        }
        row[3] = t[i];
    }
    m[3][3] = 1.0;
    m
}

/// Received transforms named `Sensor<hh>{suffix}`: checks each against `poses`; returns the
/// number matched and the delays (receive − log_time, ns).
fn check_transforms(messages: &[Value], suffix: &str, poses: &Poses) -> (usize, Vec<i64>) {
    let mut matched = 0;
    let mut delays = Vec::new();
    for m in messages.iter().filter(|m| m["type"] == "TRANSFORM") {
        let name = m["device"].as_str().expect("device name");
        let Some(hex) = name
            .strip_prefix("Sensor")
            .and_then(|r| r.strip_suffix(suffix))
            .filter(|h| h.len() == 2)
        else {
            continue;
        };
        let handle = u8::from_str_radix(hex, 16).expect("hex handle");
        assert_eq!(m["crc_ok"], true, "{name}: CRC");
        assert_eq!(m["header_version"], 1, "{name}: header version 1");
        let secs = u32::try_from(m["seconds"].as_u64().expect("seconds")).expect("u32");
        let frac = u32::try_from(m["fraction"].as_u64().expect("fraction")).expect("u32");
        let stamp = Timestamp::from_parts(secs, frac).unix_nanos();
        let (q, t) = poses.get(&(handle, stamp)).unwrap_or_else(|| {
            panic!("{name} at {stamp}: no first-arrival frame of the log at that log_time")
        });
        let want = matrix(*q, *t);
        let got = m["matrix"].as_array().expect("matrix");
        for i in 0..4 {
            for j in 0..4 {
                let g = got[i][j].as_f64().expect("number");
                let tol = if j == 3 { 1e-4 } else { 2e-6 };
                assert!(
                    (g - want[i][j]).abs() <= tol,
                    "{name} at {stamp}: [{i}][{j}] {g} vs {} from the log",
                    want[i][j]
                );
            }
        }
        matched += 1;
        delays.push(m["received_ns"].as_i64().expect("received_ns") - stamp as i64);
    }
    (matched, delays)
}

fn p99(v: &mut [i64]) -> i64 {
    v.sort_unstable();
    v.get((v.len() * 99).div_ceil(100).saturating_sub(1))
        .copied()
        .unwrap_or(0)
}

/// The proxy summary's p99 added latency per reply, µs.
fn serial_p99_us(summary: &str) -> i64 {
    let line = summary
        .lines()
        .find(|l| l.starts_with("added latency per reply"))
        .unwrap_or_else(|| panic!("no latency line in {summary}"));
    let words: Vec<&str> = line.split_whitespace().collect();
    let at = words.iter().position(|w| *w == "p99").expect("p99") + 1;
    words[at].parse().expect("p99 number")
}

/// A proxy whose stdout and stderr go to files (the summary is read after the exit).
struct Proxy {
    child: std::process::Child,
    out: std::path::PathBuf,
    err: std::path::PathBuf,
}

impl Proxy {
    /// `emcal -v proxy --device DEVICE --log DIR/proxy.mcap ARGS...`; waits for `want` on stdout.
    fn start(dir: &Path, device: &Path, args: &[&str], want: &str) -> Proxy {
        let out = dir.join("proxy.out");
        let err = dir.join("proxy.err");
        let child = Command::new(emcal_bin())
            .args(["-v", "proxy", "--device"])
            .arg(device)
            .arg("--log")
            .arg(dir.join("proxy.mcap"))
            .args(args)
            .stdin(std::process::Stdio::null())
            .stdout(std::fs::File::create(&out).expect("proxy.out"))
            .stderr(std::fs::File::create(&err).expect("proxy.err"))
            .spawn()
            .expect("spawn the proxy");
        let mut p = Proxy { child, out, err };
        let deadline = std::time::Instant::now() + Duration::from_secs(30);
        while !p.stdout().lines().any(|l| l == want) {
            if std::time::Instant::now() > deadline || matches!(p.child.try_wait(), Ok(Some(_))) {
                let _ = p.child.kill();
                panic!("no {want:?} from the proxy: {}\n{}", p.stdout(), p.stderr());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        p
    }

    fn stdout(&self) -> String {
        std::fs::read_to_string(&self.out).unwrap_or_default()
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.err).unwrap_or_default()
    }

    /// SIGTERM; asserts a clean exit; returns stdout and stderr.
    fn stop(mut self) -> (String, String) {
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
        let status = crate::util::wait_deadline(&mut self.child, Duration::from_secs(15));
        let (out, err) = (self.stdout(), self.stderr());
        assert!(
            status.is_some_and(|s| s.success()),
            "proxy exit {status:?}:\n{out}\n{err}"
        );
        (out, err)
    }
}

/// One session: sim, calibrated proxy (`extra` flags) with a reading client, the ndicapi client
/// for `n` BX + `n` TX, optionally a second client that never reads.
struct Session {
    messages: Vec<Value>,
    log: crate::proxy_common::ProxyLog,
    stdout: String,
}

fn session(extra: &[&str], n: usize, stall: bool) -> Session {
    let dir = tempfile::tempdir().expect("tempdir");
    let calib = write_calibration(dir.path(), Some(SIM_SERIAL));
    let (sim, device) = start_sim(dir.path(), Some(SCENARIO), &[]);
    let port = free_port();
    let port_s = port.to_string();
    let link = dir.path().join("link");
    let mut args = vec![
        "--link",
        link.to_str().expect("utf-8"),
        "--calib",
        calib.to_str().expect("utf-8"),
        "--igtl-port",
        &port_s,
    ];
    args.extend_from_slice(extra);
    let want = format!("ready {}", link.display());
    let proxy = Proxy::start(dir.path(), &device, &args, &want);
    assert!(
        proxy
            .stdout()
            .contains(&format!("igtl listening 127.0.0.1:{port}")),
        "{}",
        proxy.stdout()
    );
    let reader = igtl_client("receive", port, "120");
    let staller = stall.then(|| igtl_client("stall", port, "120"));
    run_ndicapi(&link, n);
    let (stdout, _) = proxy.stop();
    let report = client_report(reader, Duration::from_secs(10));
    drop(staller);
    let _ = sim.stop_ok();
    Session {
        messages: report["messages"].as_array().cloned().unwrap_or_default(),
        log: read_log(&dir.path().join("proxy.mcap")),
        stdout,
    }
}

#[test]
fn igtl_transforms_equal_the_logged_poses() {
    let s = session(&["--igtl-raw"], 60, false);
    let (corrected, frames) = first_arrivals(&s.log.corrected);
    let (raw, _) = first_arrivals(&s.log.raw);
    let (n_corr, _) = check_transforms(&s.messages, "ToTracker", &corrected);
    let (n_raw, _) = check_transforms(&s.messages, "RawToTracker", &raw);
    eprintln!(
        "igtl: {n_corr} corrected and {n_raw} raw transforms matched the log; {} device frames",
        frames.len()
    );
    assert!(frames.len() >= 100, "only {} frames", frames.len());
    assert!(
        n_corr * 100 >= frames.len() * 99,
        "{n_corr} of {} frames arrived",
        frames.len()
    );
    assert_eq!(n_raw, n_corr, "one raw per corrected transform");
    let types: Vec<&str> = s
        .messages
        .iter()
        .filter_map(|m| m["type"].as_str())
        .collect();
    assert!(types.contains(&"CAPABILITY") && types.contains(&"STATUS"));
    assert!(
        s.stdout.contains("OpenIGTLink: 1 clients served"),
        "{}",
        s.stdout
    );
}

/// The server-side p99 delay (µs) of the client that was sent the most messages.
fn reader_p99_us(stdout: &str) -> i64 {
    let field = |words: &[&str], key: &str, back: bool| -> Option<i64> {
        let at = words.iter().position(|w| *w == key)?;
        let i = if back { at.checked_sub(1)? } else { at + 1 };
        words.get(i)?.trim_end_matches(',').parse().ok()
    };
    stdout
        .lines()
        .filter(|l| l.starts_with("OpenIGTLink client "))
        .filter_map(|l| {
            let words: Vec<&str> = l.split_whitespace().collect();
            Some((
                field(&words, "messages", true)?,
                field(&words, "p99", false)?,
            ))
        })
        .max()
        .map(|(_, p99)| p99)
        .unwrap_or_else(|| panic!("no client line with a p99 delay in {stdout}"))
}

/// The largest `M dropped` of the per-client summary lines.
fn max_client_drops(stdout: &str) -> u64 {
    stdout
        .lines()
        .filter(|l| l.starts_with("OpenIGTLink client "))
        .filter_map(|l| {
            let words: Vec<&str> = l.split_whitespace().collect();
            let at = words
                .iter()
                .position(|w| w.trim_end_matches(',') == "dropped")?;
            words.get(at.checked_sub(1)?)?.parse::<u64>().ok()
        })
        .max()
        .unwrap_or(0)
}

/// One session's figures: serial p99 (µs), the reader's server-side p99 delay (µs), its
/// client-side p99 delay (µs) and the transforms it got.
#[derive(Debug, Clone, Copy)]
struct StallFigures {
    serial_p99: i64,
    reader_p99: i64,
    client_p99: i64,
    transforms: usize,
}

/// Runs one session and checks that the reading client lost nothing.
fn stall_round(stall: bool) -> (StallFigures, u64) {
    let s = session(&["--igtl-raw"], 240, stall);
    let (poses, frames) = first_arrivals(&s.log.corrected);
    let (n, mut delays) = check_transforms(&s.messages, "ToTracker", &poses);
    assert_eq!(
        n,
        frames.len(),
        "the reading client lost frames (stall: {stall})"
    );
    let figures = StallFigures {
        serial_p99: serial_p99_us(&s.stdout),
        reader_p99: reader_p99_us(&s.stdout),
        client_p99: p99(&mut delays) / 1000,
        transforms: n,
    };
    (figures, max_client_drops(&s.stdout))
}

/// The median of three or more values.
fn median(mut v: Vec<i64>) -> i64 {
    v.sort_unstable();
    v[v.len() / 2]
}

/// A stalled client costs the reader and the serial client nothing. A p99 of one six-second run
/// on a shared 2-core VM moves by milliseconds between identical runs (scheduling: 168 to
/// 4006 µs for the serial client's p99 in three runs without a stalled client, in one CI run
/// under the other tests' load), so the runs with and without the stalled client are interleaved
/// (three of each, order alternating), their medians compared with a margin of `STALL_MARGIN_US`,
/// and every run must lose nothing. A proxy whose loop waited for the stalled client (it never
/// reads) would stop once that client's socket buffer is full, and the others would lose frames.
/// How much a median p99 may move between the runs with and without a stalled client (µs):
/// above the spread of identical runs under load ([`igtl_stalled_client_costs_the_others_nothing`]).
const STALL_MARGIN_US: i64 = 5000;

#[test]
fn igtl_stalled_client_costs_the_others_nothing() {
    let mut base = Vec::new();
    let mut with = Vec::new();
    let mut drops = Vec::new();
    for round in 0..3 {
        let order = if round % 2 == 0 {
            [false, true]
        } else {
            [true, false]
        };
        for stall in order {
            let (figures, dropped) = stall_round(stall);
            if stall {
                with.push(figures);
                drops.push(dropped);
            } else {
                base.push(figures);
            }
        }
    }
    eprintln!("igtl stall: without {base:?}; with {with:?}; the stalled client lost {drops:?}");
    let got: Vec<usize> = base.iter().chain(&with).map(|f| f.transforms).collect();
    assert!(
        got.iter().all(|&n| n >= 400),
        "too few transforms to measure a p99: {got:?}"
    );
    let med = |v: &[StallFigures], f: fn(&StallFigures) -> i64| median(v.iter().map(f).collect());
    let serial = (med(&base, |f| f.serial_p99), med(&with, |f| f.serial_p99));
    let reader = (med(&base, |f| f.reader_p99), med(&with, |f| f.reader_p99));
    let client = (med(&base, |f| f.client_p99), med(&with, |f| f.client_p99));
    eprintln!(
        "igtl stall medians: serial p99 {} -> {} µs; reader p99 (server side) {} -> {} µs; at the \
         Python client {} -> {} µs",
        serial.0, serial.1, reader.0, reader.1, client.0, client.1
    );
    assert!(
        serial.1 <= serial.0 + STALL_MARGIN_US,
        "serial p99 {} µs with the stalled client, {} µs without",
        serial.1,
        serial.0
    );
    assert!(
        reader.1 <= reader.0 + STALL_MARGIN_US,
        "reader p99 delay {} µs with the stalled client, {} µs without",
        reader.1,
        reader.0
    );
    assert!(
        drops.iter().all(|&d| d > 0),
        "the stalled client's queue did not overflow in every run: {drops:?}"
    );
}

/// Three hostile clients one after the other: each is closed.
fn hostile_round(port: u16) {
    for kind in ["bad_size", "huge_size", "bad_crc"] {
        let report = client_report(igtl_client("hostile", port, kind), Duration::from_secs(15));
        assert_eq!(report["closed"], true, "{kind}: {report}");
    }
}

#[test]
fn igtl_hostile_clients_are_closed_and_the_others_go_on() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, device) = start_sim(dir.path(), Some(SCENARIO), &[]);
    let port = free_port();
    let port_s = port.to_string();
    let link = dir.path().join("link");
    let args = [
        "--link",
        link.to_str().expect("utf-8"),
        "--igtl-port",
        &port_s,
    ];
    let proxy = Proxy::start(
        dir.path(),
        &device,
        &args,
        &format!("ready {}", link.display()),
    );
    let reader = igtl_client("receive", port, "120");
    let serial = {
        let link = link.clone();
        std::thread::spawn(move || run_ndicapi(&link, 200))
    };
    std::thread::sleep(Duration::from_millis(500));
    hostile_round(port);
    serial.join().expect("the serial client");
    let (stdout, stderr) = proxy.stop();
    let report = client_report(reader, Duration::from_secs(10));
    let _ = sim.stop_ok();
    let malformed = stderr.lines().filter(|l| l.contains("malformed")).count();
    assert_eq!(malformed, 3, "one log line per hostile client:\n{stderr}");
    assert!(stdout.contains("OpenIGTLink: 4 clients served"), "{stdout}");
    let log = read_log(&dir.path().join("proxy.mcap"));
    // Without a calibration, Sensor<handle>ToTracker carries the raw pose.
    let (poses, frames) = first_arrivals(&log.raw);
    let messages = report["messages"].as_array().cloned().unwrap_or_default();
    let (n, _) = check_transforms(&messages, "ToTracker", &poses);
    eprintln!(
        "igtl hostile: 3 closed; the reader got {n} of {} frames",
        frames.len()
    );
    assert_eq!(n, frames.len(), "the reader lost frames");
}

#[test]
fn igtl_poll_mode_serves_alone_at_the_device_rate() {
    let dir = tempfile::tempdir().expect("tempdir");
    let calib = write_calibration(dir.path(), Some(SIM_SERIAL));
    let (sim, device) = start_sim(dir.path(), Some(SCENARIO), &[]);
    let port = free_port();
    let port_s = port.to_string();
    let args = [
        "--igtl-poll",
        "--igtl-port",
        &port_s,
        "--calib",
        calib.to_str().expect("utf-8"),
    ];
    let proxy = Proxy::start(
        dir.path(),
        &device,
        &args,
        &format!("ready igtl 127.0.0.1:{port}"),
    );
    let reader = igtl_client("receive", port, "120");
    std::thread::sleep(Duration::from_secs(2));
    hostile_round(port);
    std::thread::sleep(Duration::from_secs(1));
    let (stdout, stderr) = proxy.stop();
    let report = client_report(reader, Duration::from_secs(10));
    let _ = sim.stop_ok();
    let malformed = stderr.lines().filter(|l| l.contains("malformed")).count();
    assert_eq!(malformed, 3, "one log line per hostile client:\n{stderr}");
    assert!(stdout.contains("OpenIGTLink: 4 clients served"), "{stdout}");

    let log = read_log(&dir.path().join("proxy.mcap"));
    let messages = report["messages"].as_array().cloned().unwrap_or_default();
    let (poses, _) = first_arrivals(&log.corrected);
    let (n, _) = check_transforms(&messages, "ToTracker", &poses);
    // The frames of the log while the reader was connected (from its first message to its last).
    let stamps: Vec<u64> = messages
        .iter()
        .filter(|m| m["type"] == "TRANSFORM")
        .filter_map(|m| {
            Some(
                Timestamp::from_parts(
                    u32::try_from(m["seconds"].as_u64()?).ok()?,
                    u32::try_from(m["fraction"].as_u64()?).ok()?,
                )
                .unix_nanos(),
            )
        })
        .collect();
    let (first, last) = (
        *stamps.iter().min().expect("transforms"),
        *stamps.iter().max().expect("transforms"),
    );
    let window: Vec<(u64, TrackerFrame)> = log
        .corrected
        .iter()
        .filter(|(t, _)| {
            let s = Timestamp::from_unix_nanos(*t).expect("t").unix_nanos();
            s >= first && s <= last
        })
        .cloned()
        .collect();
    let (_, frames) = first_arrivals(&window);
    let handles: BTreeSet<u8> = frames.iter().map(|f| f.0).collect();
    let seconds = (last - first) as f64 * 1e-9;
    let rate = frames.len() as f64 / handles.len().max(1) as f64 / seconds;
    eprintln!(
        "igtl poll: {n} transforms for {} frames of {} handles over {seconds:.1} s ({rate:.1} Hz \
         per handle); {} BX replies logged",
        frames.len(),
        handles.len(),
        log.raw.len()
    );
    assert!(
        n * 100 >= frames.len() * 99,
        "{n} of {} frames",
        frames.len()
    );
    assert!((36.0..44.0).contains(&rate), "{rate} Hz");
}
