//! `emcal sim` over its pseudo-terminal, driven by raw bytes the way a client's serial port would:
//! the link's life cycle, ERROR replies, every COMM rate, baud mismatch, and the inferred break.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::Path;
use std::time::{Duration, Instant};

use nix::sys::termios::{self, BaudRate, FlushArg, SetArg};

use crate::util::{emcal, run_with_timeout, start_sim};

/// A client's end of the link: raw mode, a baud rate, whole-reply reads with a deadline.
struct Client {
    port: File,
}

impl Client {
    fn open(link: &Path) -> Client {
        let port = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(nix::libc::O_NOCTTY | nix::libc::O_NONBLOCK)
            .open(link)
            .unwrap_or_else(|e| panic!("open {}: {e}", link.display()));
        let mut tio = termios::tcgetattr(&port).expect("tcgetattr");
        termios::cfmakeraw(&mut tio);
        termios::tcsetattr(&port, SetArg::TCSANOW, &tio).expect("tcsetattr");
        let mut c = Client { port };
        c.set_baud(BaudRate::B9600);
        termios::tcflush(&c.port, FlushArg::TCIOFLUSH).expect("flush");
        c
    }

    fn set_baud(&mut self, rate: BaudRate) {
        let mut tio = termios::tcgetattr(&self.port).expect("tcgetattr");
        termios::cfsetspeed(&mut tio, rate).expect("cfsetspeed");
        termios::tcsetattr(&self.port, SetArg::TCSADRAIN, &tio).expect("tcsetattr");
    }

    /// Reads what arrives within `wait` (stops early once a full reply is in).
    fn read_reply(&mut self, wait: Duration) -> Vec<u8> {
        let deadline = Instant::now() + wait;
        let mut got = Vec::new();
        let mut buf = [0u8; 512];
        while Instant::now() < deadline {
            match self.port.read(&mut buf) {
                Ok(0) => std::thread::sleep(Duration::from_millis(2)),
                Ok(n) => got.extend_from_slice(&buf[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_millis(2))
                }
                Err(e) => panic!("read: {e}"),
            }
            if complete(&got) {
                break;
            }
        }
        got
    }

    /// Sends `cmd` (with CR appended) after a pre-command input flush, as ndicapi does.
    fn command(&mut self, cmd: &[u8]) -> Vec<u8> {
        termios::tcflush(&self.port, FlushArg::TCIFLUSH).expect("flush");
        let mut line = cmd.to_vec();
        line.push(b'\r');
        self.port.write_all(&line).expect("write");
        self.read_reply(Duration::from_secs(2))
    }
}

/// Whether `reply` is one complete reply (binary by its length, ASCII up to CR).
fn complete(reply: &[u8]) -> bool {
    match reply {
        [0xC4, 0xA5, lo, hi, ..] => reply.len() >= usize::from(u16::from_le_bytes([*lo, *hi])) + 8,
        _ => reply.last() == Some(&b'\r'),
    }
}

/// `text` + CRC16 + CR, as the device frames an ASCII reply.
fn ascii(text: &str) -> Vec<u8> {
    let mut v = format!("{text}{:04X}", emcal_ndi::crc16(text.as_bytes())).into_bytes();
    v.push(b'\r');
    v
}

/// A command in the colon form with its CRC.
fn colon(cmd: &str) -> Vec<u8> {
    format!("{cmd}{:04X}", emcal_ndi::crc16(cmd.as_bytes())).into_bytes()
}

#[test]
fn link_lifecycle_stale_links_and_refusals() {
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("aurora");
    // A stale (dangling) symlink is replaced.
    std::os::unix::fs::symlink("/dev/pts/emcal-test-gone", &link).expect("symlink");
    let (sim, link) = start_sim(dir.path(), None, &[]);
    let target = std::fs::read_link(&link).expect("link exists once ready");
    assert!(target.starts_with("/dev/pts"), "{}", target.display());
    let mut c = Client::open(&link);
    assert_eq!(c.command(b"INIT "), ascii("OKAY"));
    drop(c);
    sim.stop_ok();
    assert!(
        std::fs::symlink_metadata(&link).is_err(),
        "link removed on SIGTERM"
    );

    // Any other file is refused with a clear error, and left alone.
    std::fs::write(&link, b"precious").expect("file");
    let out = run_with_timeout(
        emcal(&["sim", "--link", link.to_str().expect("utf-8")]),
        Duration::from_secs(20),
    );
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("not a symlink") && stderr.contains("aurora"),
        "{stderr}"
    );
    assert_eq!(std::fs::read(&link).expect("file"), b"precious");

    // A scenario with an unknown key: refused, naming the key; no link is made.
    let scenario = dir.path().join("bad.toml");
    std::fs::write(&scenario, "seed = 1\nno_such_key = 2\n").expect("scenario");
    let other = dir.path().join("other");
    let out = run_with_timeout(
        emcal(&[
            "sim",
            "--link",
            other.to_str().expect("utf-8"),
            "--scenario",
            scenario.to_str().expect("utf-8"),
        ]),
        Duration::from_secs(20),
    );
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("no_such_key"), "{stderr}");
    assert!(std::fs::symlink_metadata(&other).is_err());
}

#[test]
fn error_replies_over_the_pty() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, link) = start_sim(dir.path(), None, &[]);
    let mut c = Client::open(&link);
    // Before INIT most commands are refused with "system not initialised".
    assert_eq!(c.command(&colon("TSTART:")), ascii("ERROR10"));
    // A wrong command CRC.
    assert_eq!(c.command(b"INIT:0000"), ascii("ERROR04"));
    assert_eq!(c.command(&colon("INIT:")), ascii("OKAY"));
    // An unknown command.
    assert_eq!(c.command(b"FROB 01"), ascii("ERROR01"));
    // A handle that was never assigned.
    assert_eq!(c.command(&colon("PINIT:FF")), ascii("ERROR08"));
    // Wrong mode: BX and TX before TSTART.
    assert_eq!(c.command(&colon("BX:0801")), ascii("ERROR0C"));
    assert_eq!(c.command(&colon("TX:0801")), ascii("ERROR0C"));
    // Bad COMM parameters.
    assert_eq!(c.command(&colon("COMM:90000")), ascii("ERROR06"));
    // The lowercase, no-CRC form works too.
    assert_eq!(c.command(b"phsr 02"), c.command(&colon("PHSR:02")));
    drop(c);
    sim.stop_ok();
}

#[test]
fn every_comm_rate_then_mismatch_then_break() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, link) = start_sim(dir.path(), None, &[]);
    let mut c = Client::open(&link);
    assert_eq!(c.command(&colon("INIT:")), ascii("OKAY"));
    // Codes the Linux termios can follow: switch, then talk at the new rate.
    let rates = [
        ('1', None), // 14400: no termios rate; tested below as a mismatch
        ('2', Some(BaudRate::B19200)),
        ('3', Some(BaudRate::B38400)),
        ('4', Some(BaudRate::B57600)),
        ('5', Some(BaudRate::B115200)),
        ('6', Some(BaudRate::B921600)),
        ('A', Some(BaudRate::B230400)),
        ('0', Some(BaudRate::B9600)),
    ];
    for (code, rate) in rates {
        let Some(rate) = rate else { continue };
        // The OKAY comes at the old rate; the client switches after it, as ndicapi does.
        assert_eq!(
            c.command(&colon(&format!("COMM:{code}0000"))),
            ascii("OKAY"),
            "COMM {code}"
        );
        c.set_baud(rate);
        assert_eq!(
            c.command(b"ECHO hello"),
            ascii("hello"),
            "after COMM {code}"
        );
        assert!(
            c.command(&colon("VER:4")).starts_with(b"Rev 00"),
            "VER at {code}"
        );
    }
    // Also the codes Linux cannot follow are accepted by the device (real Aurora behaviour): the
    // client is then out of step, and its bytes are garbage to the device: no answer.
    for code in ['1', '7'] {
        assert_eq!(
            c.command(&colon(&format!("COMM:{code}0000"))),
            ascii("OKAY"),
            "COMM {code}"
        );
        termios::tcflush(&c.port, FlushArg::TCIFLUSH).expect("flush");
        c.port.write_all(&colon("INIT:")).expect("write");
        c.port.write_all(b"\r").expect("write");
        assert_eq!(
            c.read_reply(Duration::from_millis(400)),
            b"",
            "mismatch must give nothing"
        );
        // Recover the way ndicapi does: full flush + break (a no-op on a pty) and wait.
        termios::tcflush(&c.port, FlushArg::TCIOFLUSH).expect("flush");
        let _ = termios::tcsendbreak(&c.port, 0);
        let reset = c.read_reply(Duration::from_secs(5));
        assert_eq!(reset, b"RESETBE6F\r", "break inferred after COMM {code}");
        // The device is back at 9600 and not initialised.
        assert_eq!(c.command(&colon("TSTART:")), ascii("ERROR10"));
        assert_eq!(c.command(&colon("INIT:")), ascii("OKAY"));
    }
    // A client at 9600 talking to a device left at 115200 (the second scikit-surgery session).
    assert_eq!(c.command(&colon("COMM:50000")), ascii("OKAY"));
    assert_eq!(
        c.command(&colon("INIT:")),
        b"",
        "9600 client, 115200 device: no answer"
    );
    c.set_baud(BaudRate::B115200);
    assert_eq!(c.command(&colon("INIT:")), ascii("OKAY"));
    drop(c);
    sim.stop_ok();
}

#[test]
fn a_flush_followed_by_a_command_is_not_a_break() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, link) = start_sim(dir.path(), None, &[]);
    let mut c = Client::open(&link);
    assert_eq!(c.command(&colon("INIT:")), ascii("OKAY"));
    assert_eq!(c.command(&colon("COMM:50000")), ascii("OKAY"));
    c.set_baud(BaudRate::B115200);
    // Full flush and a command right away (what ndicapi's open does): no reset.
    termios::tcflush(&c.port, FlushArg::TCIOFLUSH).expect("flush");
    assert_eq!(c.command(b"ECHO still-115200"), ascii("still-115200"));
    std::thread::sleep(Duration::from_millis(400));
    assert_eq!(
        c.read_reply(Duration::from_millis(50)),
        b"",
        "no spurious RESET"
    );
    assert_eq!(c.command(b"ECHO x"), ascii("x"));
    drop(c);
    sim.stop_ok();
}

/// Sets a client up for tracking: INIT, every wired (Aurora) or passive (PHRQ + PVWR, Polaris)
/// tool initialised and enabled, TSTART. Returns the handles.
fn start_tracking(c: &mut Client, passive: usize) -> Vec<u8> {
    assert_eq!(c.command(&colon("INIT:")), ascii("OKAY"));
    let mut handles = Vec::new();
    for _ in 0..passive {
        let reply = c.command(&colon("PHRQ:*********1****"));
        let h = u8::from_str_radix(std::str::from_utf8(&reply[..2]).expect("ascii"), 16)
            .expect("handle");
        let rom = "00".repeat(64);
        assert_eq!(
            c.command(&colon(&format!("PVWR:{h:02X}0000{rom}"))),
            ascii("OKAY")
        );
        handles.push(h);
    }
    loop {
        let fresh = phsr_handles(&c.command(&colon("PHSR:02")));
        if fresh.is_empty() {
            break;
        }
        for h in fresh {
            assert_eq!(c.command(&colon(&format!("PINIT:{h:02X}"))), ascii("OKAY"));
            if !handles.contains(&h) {
                handles.push(h);
            }
        }
    }
    for h in phsr_handles(&c.command(&colon("PHSR:03"))) {
        assert_eq!(c.command(&colon(&format!("PENA:{h:02X}D"))), ascii("OKAY"));
        if !handles.contains(&h) {
            handles.push(h);
        }
    }
    assert_eq!(c.command(&colon("TSTART:")), ascii("OKAY"));
    handles
}

/// The handles of a PHSR reply (`<nn>` then `<hh><sss>` per handle).
fn phsr_handles(reply: &[u8]) -> Vec<u8> {
    let hex = |at: usize, len: usize| {
        let text = std::str::from_utf8(&reply[at..at + len]).expect("ascii PHSR reply");
        usize::from_str_radix(text, 16).expect("hex in PHSR reply")
    };
    (0..hex(0, 2))
        .map(|i| u8::try_from(hex(2 + 5 * i, 2)).expect("u8"))
        .collect()
}

/// The frame number and position of the first handle of a BX reply (which must be valid).
fn bx_first(reply: &[u8]) -> (u32, [f32; 3]) {
    assert!(
        complete(reply) && reply.starts_with(&[0xC4, 0xA5]),
        "BX reply {reply:02X?}"
    );
    let body = &reply[6..reply.len() - 2];
    assert_eq!(body[2], 0x01, "first handle valid");
    let f = |at: usize| f32::from_le_bytes([body[at], body[at + 1], body[at + 2], body[at + 3]]);
    let p = [f(3 + 16), f(3 + 20), f(3 + 24)];
    let frame = u32::from_le_bytes([body[3 + 36], body[3 + 37], body[3 + 38], body[3 + 39]]);
    (frame, p)
}

#[test]
fn reference_device_and_truth_log_topics() {
    let dir = tempfile::tempdir().expect("tempdir");
    let reference = dir.path().join("reference");
    let truth = dir.path().join("truth.mcap");
    let mut args: Vec<&str> = vec!["--reference-link", reference.to_str().expect("utf-8")];
    args.extend(["--truth-log", truth.to_str().expect("utf-8")]);
    let (mut sim, link) = start_sim(dir.path(), None, &args);
    sim.wait_ready(&reference, Duration::from_secs(5));
    // The reference: a Polaris-like device; its passive tool needs PHRQ + PVWR.
    let mut r = Client::open(&reference);
    assert!(r.command(&colon("VER:0")).starts_with(b"Polaris"));
    let ref_handles = start_tracking(&mut r, 1);
    assert_eq!(ref_handles, vec![0x01], "reference handles count from 01");
    // The Aurora at the same time.
    let mut a = Client::open(&link);
    let em_handles = start_tracking(&mut a, 0);
    assert_eq!(em_handles, vec![0x0A]);
    std::thread::sleep(Duration::from_millis(100));
    let (rf, rp) = bx_first(&r.command(&colon("BX:0801")));
    let (af, ap) = bx_first(&a.command(&colon("BX:0801")));
    // The camera is ~1.5 m away (default rig); the Aurora sensor is in front of the generator.
    let dist = rp.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>().sqrt();
    assert!(dist > 800.0, "reference tool {dist} mm from the camera");
    assert!(ap[2] < -50.0 && ap[2] > -550.0, "aurora z {}", ap[2]);
    assert_eq!(a.command(&colon("TSTOP:")), ascii("OKAY"));
    assert_eq!(r.command(&colon("TSTOP:")), ascii("OKAY"));
    drop((a, r));
    sim.stop_ok();
    assert!(
        std::fs::symlink_metadata(&reference).is_err(),
        "reference link removed"
    );
    let topics = emcal_log::read_frame_topics(
        &truth,
        &[
            emcal_log::AURORA_FRAMES,
            emcal_log::TRUTH_AURORA,
            emcal_log::REFERENCE_FRAMES,
            emcal_log::TRUTH_REFERENCE,
        ],
    )
    .expect("truth log");
    let find = |topic: &str, handle: u8, frame: u32| {
        topics[topic]
            .frames
            .iter()
            .flat_map(|(_, f)| f.tools.iter())
            .find(|t| t.handle == handle && t.frame == Some(frame))
            .cloned()
    };
    let sent = find(emcal_log::REFERENCE_FRAMES, 0x01, rf).expect("reference frame logged");
    let sent_t = sent.t.expect("pose");
    for i in 0..3 {
        assert_eq!(sent_t[i], f64::from(rp[i]), "logged = sent (float32)");
    }
    let truth_ref = find(emcal_log::TRUTH_REFERENCE, 0x01, rf)
        .expect("reference truth")
        .t
        .expect("t");
    let off: f64 = (0..3)
        .map(|i| (truth_ref[i] - sent_t[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(
        off < 0.5,
        "reference measurement {off} mm from its truth (noise 0.03 mm/axis)"
    );
    let sent = find(emcal_log::AURORA_FRAMES, 0x0A, af).expect("aurora frame logged");
    assert_eq!(sent.t.expect("t")[2], f64::from(ap[2]));
    assert!(
        find(emcal_log::TRUTH_AURORA, 0x0A, af).is_some(),
        "aurora truth logged"
    );
}

#[test]
fn rate_max_gives_a_new_frame_per_bx() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, link) = start_sim(dir.path(), None, &["--rate", "max"]);
    let mut c = Client::open(&link);
    start_tracking(&mut c, 0);
    let frames: Vec<u32> = (0..50)
        .map(|_| bx_first(&c.command(&colon("BX:0801"))).0)
        .collect();
    for w in frames.windows(2) {
        assert_eq!(
            w[1],
            w[0] + 1,
            "unpaced: one frame more per BX ({frames:?})"
        );
    }
    drop(c);
    // SIGINT stops it as cleanly as SIGTERM.
    let (status, stderr) = sim.signal(nix::sys::signal::Signal::SIGINT, Duration::from_secs(10));
    assert!(status.success(), "exit {status} after SIGINT: {stderr}");
    assert!(
        std::fs::symlink_metadata(&link).is_err(),
        "link removed on SIGINT"
    );
}

#[test]
fn scenario_episodes_reach_the_client() {
    // A tool missing for the whole first phase, and one out of the volume.
    let scenario = r#"
[[tools]]
kind = "6dof"
episodes = [{ kind = "missing", start_s = 0.0, duration_s = 10000.0 }]
[[tools]]
kind = "6dof"
episodes = [{ kind = "out_of_volume", start_s = 0.0, duration_s = 10000.0 }]
"#;
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, link) = start_sim(dir.path(), Some(scenario), &[]);
    let mut c = Client::open(&link);
    assert_eq!(start_tracking(&mut c, 0), vec![0x0A, 0x0B]);
    std::thread::sleep(Duration::from_millis(60));
    // BX 0801: 0A missing (status 02, port status + frame only), 0B reported with bit 0x40.
    let reply = c.command(&colon("BX:0801"));
    assert!(complete(&reply), "{reply:02X?}");
    let body = &reply[6..reply.len() - 2];
    assert_eq!(body[0], 2, "two handles");
    assert_eq!((body[1], body[2]), (0x0A, 0x02), "0A missing");
    let next = 3 + 8;
    assert_eq!(
        (body[next], body[next + 1]),
        (0x0B, 0x01),
        "0B valid with option 0800"
    );
    let at = next + 2 + 32;
    let ps = u32::from_le_bytes([body[at], body[at + 1], body[at + 2], body[at + 3]]);
    assert_eq!(ps & 0x40, 0x40, "out of volume bit in port status {ps:#x}");
    // BX 0001: without 0800 the out-of-volume tool is reported missing.
    let reply = c.command(&colon("BX:0001"));
    let body = &reply[6..reply.len() - 2];
    assert_eq!(
        (body[next], body[next + 1]),
        (0x0B, 0x02),
        "0B missing without 0800"
    );
    drop(c);
    sim.stop_ok();
}

#[test]
fn five_dof_and_dual_ports_enumerate_and_report_as_the_notes_say() {
    // ndi-protocol.md §7: a 5DOF tool on port 1, a dual-5DOF tool on port 2. The first PHSR shows
    // one handle per port; after PINIT the dual port's second handle appears, already
    // initialised (in PHSR 03, never in PHSR 02); PHINF 0020 gives the channel; BX reports every
    // 5DOF sensor with indicator value 0.
    let scenario = "[[tools]]\nkind = \"5dof\"\n[[tools]]\nkind = \"dual-5dof\"\n";
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, link) = start_sim(dir.path(), Some(scenario), &[]);
    let mut c = Client::open(&link);
    assert_eq!(c.command(&colon("INIT:")), ascii("OKAY"));
    assert_eq!(
        phsr_handles(&c.command(&colon("PHSR:02"))),
        vec![0x0A, 0x0B]
    );
    for h in ["0A", "0B"] {
        assert_eq!(c.command(&colon(&format!("PINIT:{h}"))), ascii("OKAY"));
    }
    assert!(phsr_handles(&c.command(&colon("PHSR:02"))).is_empty());
    let to_enable = phsr_handles(&c.command(&colon("PHSR:03")));
    assert_eq!(to_enable, vec![0x0A, 0x0B, 0x0C]);
    for h in &to_enable {
        assert_eq!(c.command(&colon(&format!("PENA:{h:02X}D"))), ascii("OKAY"));
    }
    // Tool type 0B (5DOF) on all three; ports 01, 02, 02 and channels 00, 00, 01.
    for (h, port, channel) in [("0A", "01", "00"), ("0B", "02", "00"), ("0C", "02", "01")] {
        let info = c.command(&colon(&format!("PHINF:{h}0021")));
        let text = String::from_utf8_lossy(&info).into_owned();
        assert!(text.starts_with("0B000000"), "{h}: {text}");
        // Tool information is 33 characters (port status included), then SCU serial (8) and
        // reserved (2): port and channel follow.
        assert_eq!(
            &text[33 + 10..33 + 14],
            format!("{port}{channel}"),
            "{h}: {text}"
        );
    }
    assert_eq!(c.command(&colon("TSTART:")), ascii("OKAY"));
    std::thread::sleep(Duration::from_millis(60));
    let reply = c.command(&colon("BX:0001"));
    assert!(complete(&reply), "{reply:02X?}");
    let body = &reply[6..reply.len() - 2];
    assert_eq!(body[0], 3, "three handles");
    for i in 0..3 {
        let at = 1 + 42 * i;
        assert_eq!((body[at], body[at + 1]), (0x0A + i as u8, 0x01), "valid");
        let f = |k: usize| f32::from_le_bytes([body[k], body[k + 1], body[k + 2], body[k + 3]]);
        let q = [f(at + 2), f(at + 6), f(at + 10), f(at + 14)];
        let norm = q.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-3, "unit quaternion {q:?}");
        assert_eq!(f(at + 2 + 28), 0.0, "5DOF indicator of {:02X}", 0x0A + i);
    }
    drop(c);
    sim.stop_ok();
}
