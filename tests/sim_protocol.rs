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
        assert_eq!(
            c.command(&colon("VER:4")).starts_with(b"Rev 00"),
            true,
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
        let reset = c.read_reply(Duration::from_secs(2));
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
