//! Helpers of the `emcal proxy` tests: a calibration made in the test, the proxy as a child,
//! the proxy's log read back, and a minimal raw client on the proxy's link.

#![allow(dead_code)] // each proxy test file uses its own subset

use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use emcal_log::{Event, LogReader, SerialDirection, SerialMessage, TrackerFrame};
use emcal_math::calibration::{
    Calibration, DeviceInfo, FORMAT, FitSummary, Pairing, RegistrationRecord, RegistrationResidual,
    VERSION,
};
use emcal_math::{
    ErrorSample, FitOptions, ModelSpec, PoseJson, SafetyBound, cross_validate, fit_model,
};
use nalgebra::{Point3, Vector3};
use nix::sys::termios::{BaudRate, SetArg, cfmakeraw, cfsetspeed, tcgetattr, tcsetattr};

use crate::util::{Running, emcal_bin};

/// The serial number the virtual Aurora reports in `VER 0`.
pub const SIM_SERIAL: &str = "D4-04652";

/// The field of the test calibration: smooth, a few tenths of a mm and of a degree.
pub fn field(p: &Point3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    (
        Vector3::new(
            0.5 + 0.002 * p.x,
            -0.3 + 0.001 * p.y,
            0.8 - 0.001 * (p.z + 250.0),
        ),
        Vector3::new(0.001, -0.0005 + 0.00001 * p.x, 0.002),
    )
}

/// Writes a calibration (a degree-1 Bernstein model of [`field`] over the default scenario's
/// volume, x, y in [-150, 150], z in [-400, -100]) made for the device `serial`; returns its path.
pub fn write_calibration(dir: &Path, serial: Option<&str>) -> PathBuf {
    let mut samples = Vec::new();
    for i in 0..7 {
        for j in 0..7 {
            for k in 0..7 {
                let p = Point3::new(
                    -150.0 + 50.0 * f64::from(i),
                    -150.0 + 50.0 * f64::from(j),
                    -400.0 + 50.0 * f64::from(k),
                );
                let (e, r) = field(&p);
                samples.push(ErrorSample::new(p, e, r));
            }
        }
    }
    let spec = ModelSpec::Bernstein { degree: 1 };
    let model = fit_model(&spec, &samples, &FitOptions::default()).expect("fit the test field");
    let cv = cross_validate(&samples, &[spec], 3).expect("cross-validate");
    let bound = SafetyBound::from_samples(&samples);
    let calibration = Calibration {
        format: FORMAT.into(),
        version: VERSION,
        fit_summary: FitSummary::from_samples(&samples, &model),
        model,
        registration: RegistrationRecord {
            f_a: PoseJson {
                q: [1.0, 0.0, 0.0, 0.0],
                t: [0.0, 0.0, 0.0],
            },
            f_b: PoseJson {
                q: [1.0, 0.0, 0.0, 0.0],
                t: [0.0, 0.0, 0.0],
            },
            residual: RegistrationResidual {
                mean_abs_mm: [0.1, 0.1, 0.1],
                rms_mm: 0.2,
                max_mm: 0.5,
                n: 100,
            },
        },
        latency_ms: 0.0,
        pairing: Pairing {
            em_tool: "0A".into(),
            ref_tool: "01".into(),
            ref_base: None,
        },
        device: DeviceInfo {
            serial: serial.map(str::to_owned),
        },
        safety_bound: SafetyBound {
            position_mm: bound.position_mm * 1.5,
            orientation_deg: bound.orientation_deg * 1.5,
        },
        cross_validation: cv,
        validation: None,
        expected_error: None,
        sensors: Vec::new(),
        emcal_version: "0.1.0".into(),
        sha256: String::new(),
    };
    let path = dir.join("calib.json");
    std::fs::write(&path, calibration.to_json()).expect("write the calibration");
    path
}

/// Starts `emcal -v proxy --device DEVICE --link DIR/link --log DIR/proxy.mcap EXTRA...` and
/// waits for its `ready` line; returns it, the link and the log path.
pub fn start_proxy(dir: &Path, device: &Path, extra: &[&str]) -> (Running, PathBuf, PathBuf) {
    let link = dir.join("link");
    let log = dir.join("proxy.mcap");
    let mut cmd = Command::new(emcal_bin());
    cmd.args(["-v", "proxy", "--device"])
        .arg(device)
        .arg("--link")
        .arg(&link)
        .arg("--log")
        .arg(&log)
        .args(extra);
    let mut proxy = Running::spawn(cmd);
    proxy.wait_ready(&link, Duration::from_secs(20));
    (proxy, link, log)
}

/// Starts `emcal sim` and a proxy with the calibration of `serial`: the proxy must refuse it
/// with a message holding every one of `needles`, and accept it with `--force-device`.
pub fn assert_calibration_refused_unless_forced(serial: Option<&str>, needles: &[&str]) {
    let t = Duration::from_secs(20);
    let dir = tempfile::tempdir().expect("tempdir");
    let calib = write_calibration(dir.path(), serial);
    let (sim, device) = crate::util::start_sim(dir.path(), None, &[]);
    let mut cmd = crate::util::emcal(&["proxy", "--device"]);
    cmd.arg(&device)
        .arg("--link")
        .arg(dir.path().join("link"))
        .arg("--calib")
        .arg(&calib);
    let out = crate::util::run_with_timeout(cmd, t);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(needles.iter().all(|n| err.contains(n)), "{err}");
    let calib_arg = calib.to_str().expect("utf-8");
    let (proxy, _, _) = start_proxy(
        dir.path(),
        &device,
        &["--calib", calib_arg, "--force-device"],
    );
    let (status, stderr) = proxy.terminate(t);
    assert!(status.success(), "{stderr}");
    sim.stop_ok();
}

/// Everything the proxy logged, in file order.
#[derive(Debug, Default)]
pub struct ProxyLog {
    /// `/aurora/frames`: (log_time, frame).
    pub raw: Vec<(u64, TrackerFrame)>,
    /// `/aurora/corrected`.
    pub corrected: Vec<(u64, TrackerFrame)>,
    /// `/emcal/serial`, by direction, concatenated.
    pub from_device: Vec<u8>,
    /// Bytes written to the client.
    pub to_client: Vec<u8>,
    /// Bytes written to the device.
    pub to_device: Vec<u8>,
    /// `/emcal/events`.
    pub events: Vec<Event>,
    /// Messages of every topic.
    pub messages: usize,
}

/// Reads a proxy log (tolerating a missing footer).
pub fn read_log(path: &Path) -> ProxyLog {
    let mut log = ProxyLog::default();
    let reader = LogReader::open(path).expect("open the proxy log");
    for message in reader {
        let message = message.expect("proxy log message");
        log.messages += 1;
        let topic = message.topic().to_owned();
        match topic.as_str() {
            emcal_log::AURORA_FRAMES => log.raw.push((
                message.log_time,
                message.tracker_frame().expect("raw frame"),
            )),
            emcal_log::AURORA_CORRECTED => log.corrected.push((
                message.log_time,
                message.tracker_frame().expect("corrected frame"),
            )),
            emcal_log::SERIAL => {
                let m = SerialMessage::decode(&topic, message.log_time, &message.data)
                    .expect("serial message");
                match m.direction {
                    SerialDirection::FromDevice => log.from_device.extend(m.bytes),
                    SerialDirection::ToClient => log.to_client.extend(m.bytes),
                    SerialDirection::ToDevice => log.to_device.extend(m.bytes),
                    _ => {}
                }
            }
            emcal_log::EVENTS => log
                .events
                .push(Event::decode(&topic, message.log_time, &message.data).expect("event")),
            _ => {}
        }
    }
    log
}

/// A raw client on a link: 8N1, raw, the baud it is told.
pub struct RawClient {
    file: File,
    /// Bytes read past the last reply.
    pending: Vec<u8>,
}

impl RawClient {
    /// Opens `link` at 9600.
    pub fn open(link: &Path) -> RawClient {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(link)
            .unwrap_or_else(|e| panic!("open {}: {e}", link.display()));
        let client = RawClient {
            file,
            pending: Vec::new(),
        };
        client.set_baud(BaudRate::B9600);
        client
    }

    /// Sets the client's line speed.
    pub fn set_baud(&self, rate: BaudRate) {
        let mut tio = tcgetattr(self.file.as_fd()).expect("tcgetattr");
        cfmakeraw(&mut tio);
        cfsetspeed(&mut tio, rate).expect("cfsetspeed");
        tcsetattr(self.file.as_fd(), SetArg::TCSANOW, &tio).expect("tcsetattr");
    }

    /// Sends `body` with its CRC (`BODY` + 4 hex + CR).
    pub fn send(&mut self, body: &str) {
        let crc = emcal_ndi::crc16(body.as_bytes());
        let cmd = format!("{body}{crc:04X}\r");
        self.file.write_all(cmd.as_bytes()).expect("write command");
    }

    /// Reads one ASCII reply (up to CR), at most `timeout`.
    pub fn read_line(&mut self, timeout: Duration) -> Vec<u8> {
        let got = self.try_read_line(timeout);
        assert!(
            got.ends_with(b"\r"),
            "no reply within {timeout:?}; got {:?}",
            String::from_utf8_lossy(&got)
        );
        got
    }

    /// Reads up to a CR for at most `timeout`; what came (maybe nothing).
    pub fn try_read_line(&mut self, timeout: Duration) -> Vec<u8> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(i) = self.pending.iter().position(|&b| b == b'\r') {
                return self.pending.drain(..=i).collect();
            }
            if Instant::now() >= deadline {
                return std::mem::take(&mut self.pending);
            }
            let more = self.read_some(deadline);
            self.pending.extend(more);
        }
    }

    /// Reads exactly `n` bytes, at most `timeout`.
    pub fn read_exact(&mut self, n: usize, timeout: Duration) -> Vec<u8> {
        let deadline = Instant::now() + timeout;
        while self.pending.len() < n {
            assert!(
                Instant::now() < deadline,
                "{} of {n} bytes within {timeout:?}",
                self.pending.len()
            );
            let more = self.read_some(deadline);
            self.pending.extend(more);
        }
        self.pending.drain(..n).collect()
    }

    /// Reads one BX reply (header, length, body, CRC).
    pub fn read_bx(&mut self, timeout: Duration) -> Vec<u8> {
        let mut head = self.read_exact(6, timeout);
        assert_eq!(&head[..2], &[0xC4, 0xA5], "not a BX reply: {head:02X?}");
        let n = usize::from(u16::from_le_bytes([head[2], head[3]]));
        head.extend(self.read_exact(n + 2, timeout));
        head
    }

    fn read_some(&mut self, deadline: Instant) -> Vec<u8> {
        use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
        let left = deadline.saturating_duration_since(Instant::now());
        let ms = u16::try_from(left.as_millis().clamp(1, 100)).unwrap_or(100);
        let mut fds = [PollFd::new(self.file.as_fd(), PollFlags::POLLIN)];
        let ready = poll(&mut fds, PollTimeout::from(ms)).unwrap_or(0);
        if ready == 0 {
            return Vec::new();
        }
        let mut buf = [0u8; 1024];
        match self.file.read(&mut buf) {
            Ok(n) => buf[..n].to_vec(),
            Err(_) => Vec::new(),
        }
    }

    /// Sends `body` and returns the ASCII reply.
    pub fn ask(&mut self, body: &str) -> String {
        self.send(body);
        String::from_utf8_lossy(&self.read_line(Duration::from_secs(5))).into_owned()
    }
}

/// One turn of a fake device on a pty master: waits up to 50 ms for bytes and returns the
/// commands they complete (each up to its CR; a partial one stays in `line`). `None` once the
/// pty is gone.
pub fn next_commands(master: &mut File, line: &mut Vec<u8>) -> Option<Vec<Vec<u8>>> {
    use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
    let mut fds = [PollFd::new(master.as_fd(), PollFlags::POLLIN)];
    if poll(&mut fds, PollTimeout::from(50u16)).unwrap_or(0) == 0 {
        return Some(Vec::new());
    }
    let mut buf = [0u8; 256];
    let n = master.read(&mut buf).ok()?;
    let mut done = Vec::new();
    for &b in &buf[..n] {
        line.push(b);
        if b == b'\r' {
            done.push(std::mem::take(line));
        }
    }
    Some(done)
}
