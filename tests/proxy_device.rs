//! `emcal proxy` and its device: COMM mirrored and refused, a device that vanishes and returns,
//! the timeout without a device, a calibration for another device, a device reply with a bad CRC
//! reaching the client exactly as bad (a small fake device on a pty), and the log of a proxy
//! killed with SIGKILL.

use std::fs::File;
use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use emcal_log::{Event, LogReader, Port};
use emcal_ndi::codec::Reply;
use emcal_ndi::codec::bx::{BxHandle, BxReply, HandleData};
use emcal_ndi::crc16;
use nix::sys::termios::{BaudRate, SetArg, cfmakeraw, tcgetattr, tcsetattr};

use crate::proxy_common::{
    RawClient, SIM_SERIAL, assert_calibration_refused_unless_forced, next_commands, read_log,
    start_proxy, write_calibration,
};
use crate::util::{emcal, python, python_script, run_with_timeout, start_sim, wait_deadline};

const T: Duration = Duration::from_secs(5);

#[test]
fn comm_is_mirrored_and_an_unsupported_rate_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, device) = start_sim(dir.path(), None, &[]);
    let (proxy, link, log_path) =
        start_proxy(dir.path(), &device, &["--device-bauds", "9600,115200"]);
    let mut c = RawClient::open(&link);
    assert_eq!(c.ask("INIT:"), "OKAYA896\r");
    // 230400: the device port cannot; the device's own error form, with a right CRC.
    let refused = c.ask("COMM:A0000");
    assert_eq!(&refused[..7], "ERROR06", "{refused:?}");
    assert!(emcal_ndi::ascii_crc_ok(refused.as_bytes()));
    assert_eq!(c.ask("COMM:50000"), "OKAYA896\r");
    // Still at 9600 the client is not heard (a real line would garble it) ...
    c.send("BEEP:1");
    thread::sleep(Duration::from_millis(300));
    // ... at 115200, as the device now is, it is.
    c.set_baud(BaudRate::B115200);
    assert_eq!(c.ask("INIT:"), "OKAYA896\r");
    assert!(c.ask("VER:0").contains(SIM_SERIAL));
    drop(c);
    let (status, stderr) = proxy.terminate(T);
    assert!(status.success(), "{stderr}");
    sim.stop_ok();
    let log = read_log(&log_path);
    assert!(log.events.contains(&Event::BaudChanged {
        port: Port::Aurora,
        baud: 115_200
    }));
    assert!(
        !String::from_utf8_lossy(&log.to_device).contains("COMM:A0000"),
        "the refused COMM never reached the device"
    );
    assert!(!String::from_utf8_lossy(&log.to_device).contains("BEEP"));
}

#[test]
fn a_device_that_vanishes_and_returns_is_reopened() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, device) = start_sim(dir.path(), None, &[]);
    let (proxy, link, log_path) = start_proxy(dir.path(), &device, &["--device-timeout", "30"]);
    let mut c = RawClient::open(&link);
    assert_eq!(c.ask("INIT:"), "OKAYA896\r");
    sim.stop_ok();
    thread::sleep(Duration::from_millis(500));
    let (sim2, _) = start_sim(dir.path(), None, &[]);
    // The proxy tries the path every 200 ms; the client's next commands reach the new device.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        c.send("INIT:");
        let got = c.try_read_line(Duration::from_millis(500));
        if got == b"OKAYA896\r" {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the new device never answered: {got:?}"
        );
    }
    drop(c);
    let (status, stderr) = proxy.terminate(T);
    assert!(status.success(), "{stderr}");
    sim2.stop_ok();
    let log = read_log(&log_path);
    let lost = log
        .events
        .iter()
        .position(|e| *e == Event::DeviceLost { port: Port::Aurora });
    let back = log
        .events
        .iter()
        .position(|e| matches!(e, Event::DeviceReconnected { port: Port::Aurora, gap_ns } if *gap_ns > 400_000_000));
    assert!(
        lost.is_some() && back > lost,
        "gap events: {:?}",
        log.events
    );
}

#[test]
fn no_device_within_the_timeout_is_an_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cmd = emcal(&["proxy", "--device-timeout", "0.5", "--device"]);
    cmd.arg(dir.path().join("nothing"))
        .arg("--link")
        .arg(dir.path().join("link"));
    let started = Instant::now();
    let out = run_with_timeout(cmd, Duration::from_secs(20));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--device-timeout"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(10));
}

#[test]
fn a_calibration_for_another_device_is_refused_unless_forced() {
    assert_calibration_refused_unless_forced(
        Some("P6-99999"),
        &["P6-99999", SIM_SERIAL, "--force-device"],
    );
}

/// The replies a fake device sent.
type Sent = Arc<std::sync::Mutex<Vec<Vec<u8>>>>;

/// A fake device on a pty: OKAY to everything, and to `BX` a valid one-tool reply whose body CRC
/// is corrupted on every second BX. Returns the slave path, the replies it sent, and a stop flag.
fn fake_device() -> (PathBuf, Sent, Arc<AtomicBool>) {
    let pair = nix::pty::openpty(None, None).expect("openpty");
    let slave_path = nix::unistd::ttyname(&pair.slave).expect("ttyname");
    let mut tio = tcgetattr(&pair.slave).expect("tcgetattr");
    cfmakeraw(&mut tio);
    tcsetattr(&pair.slave, SetArg::TCSANOW, &tio).expect("raw slave");
    let sent = Arc::new(std::sync::Mutex::new(Vec::new()));
    let stop = Arc::new(AtomicBool::new(false));
    let (sent2, stop2) = (Arc::clone(&sent), Arc::clone(&stop));
    thread::spawn(move || {
        let _slave = pair.slave; // kept open: no hang-up between the proxy's opens
        let mut master = File::from(pair.master);
        let mut line = Vec::new();
        let mut bx = 0u32;
        while !stop2.load(Ordering::SeqCst) {
            let Some(commands) = next_commands(&mut master, &mut line) else {
                break;
            };
            for line in commands {
                let reply = if line.starts_with(b"BX") {
                    bx += 1;
                    let mut r = BxReply {
                        handles: vec![BxHandle {
                            handle: 0x0A,
                            data: HandleData::Valid {
                                q: [0.5, 0.5, -0.5, 0.5],
                                t: [10.0, -20.0, -250.0],
                                rms: 0.1,
                                port_status: 0x31,
                                frame: bx,
                            },
                        }],
                        system_status: 0,
                    }
                    .to_bytes()
                    .expect("encode");
                    if bx.is_multiple_of(2) {
                        let k = r.len() - 1;
                        r[k] ^= 0x33;
                    }
                    r
                } else {
                    b"OKAYA896\r".to_vec()
                };
                let _ = master.write_all(&reply);
                sent2.lock().expect("lock").push(reply);
            }
        }
    });
    (slave_path, sent, stop)
}

#[test]
fn a_bad_crc_reaches_the_client_exactly_as_bad() {
    let dir = tempfile::tempdir().expect("tempdir");
    let calib = write_calibration(dir.path(), None);
    let (device, sent, stop) = fake_device();
    let calib_arg = calib.to_str().expect("utf-8");
    // The fake device answers no VER 0 and the file names no serial: forced (reliability 10).
    let (proxy, link, log_path) = start_proxy(
        dir.path(),
        &device,
        &["--calib", calib_arg, "--force-device"],
    );
    let mut c = RawClient::open(&link);
    let mut got = Vec::new();
    for _ in 0..4 {
        c.send("BX:0801");
        got.push(c.read_bx(T));
    }
    drop(c);
    let (status, stderr) = proxy.terminate(T);
    stop.store(true, Ordering::SeqCst);
    assert!(status.success(), "{stderr}");
    let sent: Vec<Vec<u8>> = sent
        .lock()
        .expect("lock")
        .iter()
        .filter(|r| r.starts_with(&[0xC4, 0xA5]))
        .cloned()
        .collect();
    assert_eq!(sent.len(), 4);
    for (k, (s, g)) in sent.iter().zip(&got).enumerate() {
        let n = s.len();
        assert_eq!(g.len(), n);
        assert_eq!(&g[..6], &s[..6], "header unchanged");
        if k % 2 == 1 {
            // Reliability 5: a reply with a bad CRC goes out as the device sent it.
            assert_eq!(g, s, "reply {k}: a bad CRC reaches the client byte-exact");
            continue;
        }
        let (body_s, body_g) = (&s[6..n - 2], &g[6..n - 2]);
        assert_ne!(body_s, body_g, "reply {k}: the pose was corrected");
        let crc_s = u16::from_le_bytes([s[n - 2], s[n - 1]]);
        let crc_g = u16::from_le_bytes([g[n - 2], g[n - 1]]);
        assert_eq!(
            crc_g ^ crc16(body_g),
            crc_s ^ crc16(body_s),
            "reply {k}: exactly as wrong"
        );
        assert_eq!(
            crc_g == crc16(body_g),
            k % 2 == 0,
            "reply {k}: good stays good, bad stays bad"
        );
    }
    let log = read_log(&log_path);
    assert_eq!(
        log.raw.len(),
        2,
        "only the replies with a right CRC are frames"
    );
}

#[test]
fn the_log_of_a_killed_proxy_reads_back_to_1_5_s_before_the_kill() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, device) = start_sim(dir.path(), None, &[]);
    let (mut proxy, link, log_path) = start_proxy(dir.path(), &device, &[]);
    let mut client = Command::new(python());
    client
        .arg(python_script("ndicapi_client.py"))
        .arg(&link)
        .arg("2000")
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    let mut client = client.spawn().expect("spawn the client");
    // Wait for frames to flow, then kill.
    let deadline = Instant::now() + Duration::from_secs(30);
    while read_frames_tolerant(&log_path).1 < 40 {
        assert!(Instant::now() < deadline, "no frames logged");
        thread::sleep(Duration::from_millis(200));
    }
    thread::sleep(Duration::from_secs(2));
    let kill_ns = wall_ns();
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(proxy.child.id() as i32),
        nix::sys::signal::Signal::SIGKILL,
    )
    .expect("SIGKILL");
    let _ = wait_deadline(&mut proxy.child, T);
    let _ = client.kill();
    let _ = client.wait();
    sim.stop_ok();
    let (last, n) = read_frames_tolerant(&log_path);
    let behind = kill_ns.saturating_sub(last);
    eprintln!("{n} frames read back; the last {behind} ns before the kill");
    assert!(
        behind < 1_500_000_000,
        "last frame {behind} ns before the kill"
    );
}

/// The last `/aurora/frames` log_time and the frame count, reading until the file ends or breaks.
fn read_frames_tolerant(path: &std::path::Path) -> (u64, usize) {
    let Ok(reader) = LogReader::open(path) else {
        return (0, 0);
    };
    let (mut last, mut n) = (0, 0);
    for message in reader {
        let Ok(message) = message else { break };
        if message.topic() == emcal_log::AURORA_FRAMES {
            last = last.max(message.log_time);
            n += 1;
        }
    }
    (last, n)
}

fn wall_ns() -> u64 {
    let d = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default();
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

#[test]
fn a_device_left_at_115200_is_found_and_brought_back_to_9600() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, device) = start_sim(dir.path(), None, &[]);
    {
        // A previous session left the device at 115200 (as SKS and ndicapi do).
        let mut direct = RawClient::open(&device);
        assert_eq!(direct.ask("INIT:"), "OKAYA896\r");
        assert_eq!(direct.ask("COMM:50000"), "OKAYA896\r");
    }
    let (proxy, link, log_path) = start_proxy(dir.path(), &device, &[]);
    let mut c = RawClient::open(&link);
    assert_eq!(
        c.ask("INIT:"),
        "OKAYA896\r",
        "a 9600 client is heard at once"
    );
    assert!(c.ask("VER:0").contains(SIM_SERIAL));
    drop(c);
    let (status, stderr) = proxy.terminate(T);
    assert!(status.success(), "{stderr}");
    let sim_err = sim.stop_ok();
    assert!(sim_err.contains(" 0 breaks"), "{sim_err}");
    let log = read_log(&log_path);
    assert!(
        !log.events
            .iter()
            .any(|e| matches!(e, Event::DeviceReset { port: Port::Client }))
    );
}
