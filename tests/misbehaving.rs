//! Issue 11, the scripted misbehaving device: a fake Aurora on a pty that answers each `BX` with
//! the next step of a script of replies and faults (junk between replies, a reply cut short, a
//! wrong length field, a wrong header or body CRC, one byte at a time with gaps, two replies in
//! one write, a reset inside a binary reply, an answer after 4.9 s). The same script is played
//! twice: to a client on the device's own pty (a cable), and to a client through `emcal proxy`
//! (no calibration). The client must read the same bytes after every command, and the proxy's
//! log must hold every byte the device sent and a frame for every well-formed BX reply.

use std::fs::File;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use emcal_ndi::codec::Reply;
use emcal_ndi::codec::bx::{BxHandle, BxReply, HandleData};
use emcal_ndi::crc16;
use nix::sys::termios::{SetArg, cfmakeraw, tcgetattr, tcsetattr};

use crate::proxy_common::{RawClient, next_commands, read_log, start_proxy};

/// One reply of the script: pieces written in order, each followed by its pause.
type Step = Vec<(Vec<u8>, Duration)>;

/// A well-formed BX reply with `tools` valid tools, frame number `frame`.
fn bx(tools: u8, frame: u32) -> Vec<u8> {
    BxReply {
        handles: (0..tools)
            .map(|k| BxHandle {
                handle: 0x0A + k,
                data: HandleData::Valid {
                    q: [0.5, 0.5, -0.5, 0.5],
                    t: [10.0 + f32::from(k), -20.0, -250.0],
                    rms: 0.1,
                    port_status: 0x31,
                    frame,
                },
            })
            .collect(),
        system_status: 0,
    }
    .to_bytes()
    .expect("encode BX")
}

fn at_once(bytes: Vec<u8>) -> Step {
    vec![(bytes, Duration::ZERO)]
}

/// The script: (what it tries, the reply to the BX it answers).
fn script() -> Vec<(&'static str, Step)> {
    let ms = Duration::from_millis;
    let good = bx(4, 1);
    let mut wrong_length = bx(4, 4);
    wrong_length[2] = wrong_length[2].wrapping_add(7);
    let head_crc = crc16(&wrong_length[..4]).to_le_bytes();
    wrong_length[4..6].copy_from_slice(&head_crc);
    let mut wrong_header_crc = bx(4, 5);
    wrong_header_crc[4] ^= 0x21;
    let mut wrong_body_crc = bx(4, 6);
    let n = wrong_body_crc.len();
    wrong_body_crc[n - 1] ^= 0x5A;
    let cut = bx(4, 3);
    let mid = bx(8, 9);
    vec![
        ("a good reply", at_once(good.clone())),
        (
            "junk after a reply",
            vec![(bx(4, 2), ms(30)), (b"\x00junk\xFF\r\n".to_vec(), ms(0))],
        ),
        // 30 bytes lost: the reply ends inside the last tool's pose, which the proxy holds.
        ("a reply cut short", at_once(cut[..cut.len() - 30].to_vec())),
        (
            "a wrong length field (right header CRC)",
            at_once(wrong_length),
        ),
        ("a wrong header CRC", at_once(wrong_header_crc)),
        ("a wrong body CRC", at_once(wrong_body_crc)),
        (
            "one byte at a time with gaps",
            bx(2, 7).into_iter().map(|b| (vec![b], ms(3))).collect(),
        ),
        (
            "two replies in one write",
            at_once([bx(1, 8), bx(1, 8)].concat()),
        ),
        (
            "a reset inside a binary reply",
            vec![
                (mid[..40].to_vec(), ms(20)),
                (b"RESETBE6F\r".to_vec(), ms(0)),
            ],
        ),
        (
            "an answer after 4.9 s",
            vec![(Vec::new(), ms(4900)), (bx(4, 10), ms(0))],
        ),
        ("a good reply again", at_once(good)),
    ]
}

/// `body` + CRC + CR.
fn ascii(body: &str) -> Vec<u8> {
    format!("{body}{:04X}\r", crc16(body.as_bytes())).into_bytes()
}

/// The fake device: a pty whose master this thread plays. `VER` gets a version text, anything
/// but `BX` an `OKAY`; the n-th `BX` the n-th step of the script. Returns the slave path, the
/// bytes it wrote, and a stop flag.
fn fake_device(script: Vec<Step>) -> (PathBuf, Arc<std::sync::Mutex<Vec<u8>>>, Arc<AtomicBool>) {
    let pair = nix::pty::openpty(None, None).expect("openpty");
    let slave_path = nix::unistd::ttyname(&pair.slave).expect("ttyname");
    let mut tio = tcgetattr(&pair.slave).expect("tcgetattr");
    cfmakeraw(&mut tio);
    tcsetattr(&pair.slave, SetArg::TCSANOW, &tio).expect("raw slave");
    let sent = Arc::new(std::sync::Mutex::new(Vec::new()));
    let stop = Arc::new(AtomicBool::new(false));
    let (sent2, stop2) = (Arc::clone(&sent), Arc::clone(&stop));
    let step = AtomicUsize::new(0);
    thread::spawn(move || {
        let _slave = pair.slave; // kept open: no hang-up between opens
        let mut master = File::from(pair.master);
        let mut line = Vec::new();
        while !stop2.load(Ordering::SeqCst) {
            let Some(commands) = next_commands(&mut master, &mut line) else {
                break;
            };
            for line in commands {
                let pieces = if line.starts_with(b"BX") {
                    let k = step.fetch_add(1, Ordering::SeqCst);
                    script.get(k).cloned().unwrap_or_default()
                } else if line.starts_with(b"VER") {
                    at_once(ascii("Fake Aurora\nSerial Number: FAKE-0001\n"))
                } else {
                    at_once(b"OKAYA896\r".to_vec())
                };
                for (bytes, pause) in pieces {
                    let _ = master.write_all(&bytes);
                    sent2.lock().expect("lock").extend_from_slice(&bytes);
                    thread::sleep(pause);
                }
            }
        }
    });
    (slave_path, sent, stop)
}

/// What the client reads after sending `BX:0801`: everything until 400 ms of silence after the
/// first byte (at most 7 s).
fn read_answer(c: &mut RawClient) -> Vec<u8> {
    c.send("BX:0801");
    let start = Instant::now();
    let mut got = Vec::new();
    let mut last = Instant::now();
    while start.elapsed() < Duration::from_secs(7) {
        let more = c.try_read_line(Duration::from_millis(50));
        if more.is_empty() {
            if !got.is_empty() && last.elapsed() > Duration::from_millis(400) {
                break;
            }
        } else {
            got.extend(more);
            last = Instant::now();
        }
    }
    got
}

#[test]
fn the_client_sees_through_the_proxy_what_it_sees_on_a_cable() {
    let steps = script();
    let replies: Vec<Step> = steps.iter().map(|(_, s)| s.clone()).collect();

    let (device, _, stop) = fake_device(replies.clone());
    let mut direct = RawClient::open(&device);
    let on_cable: Vec<Vec<u8>> = steps.iter().map(|_| read_answer(&mut direct)).collect();
    drop(direct);
    stop.store(true, Ordering::SeqCst);

    let dir = tempfile::tempdir().expect("tempdir");
    let (device, sent, stop) = fake_device(replies);
    let (proxy, link, log_path) = start_proxy(dir.path(), &device, &[]);
    let mut c = RawClient::open(&link);
    let through: Vec<Vec<u8>> = steps.iter().map(|_| read_answer(&mut c)).collect();
    drop(c);
    let (status, stderr) = proxy.terminate(Duration::from_secs(20));
    stop.store(true, Ordering::SeqCst);
    assert!(status.success(), "{stderr}");

    for (((what, _), cable), proxied) in steps.iter().zip(&on_cable).zip(&through) {
        assert!(!cable.is_empty(), "{what}: the cable gave nothing");
        assert_eq!(proxied, cable, "{what}: the proxy's client saw other bytes");
    }
    let log = read_log(&log_path);
    let sent = sent.lock().expect("lock").clone();
    // The device's answer to the proxy's start-up `VER 0` comes before the log is opened.
    let script_bytes: Vec<u8> = steps
        .iter()
        .flat_map(|(_, s)| s.iter().flat_map(|(b, _)| b.clone()))
        .collect();
    assert!(sent.ends_with(&script_bytes), "the device sent its script");
    assert_eq!(
        log.from_device, script_bytes,
        "the log holds every byte the device sent"
    );
    assert_eq!(
        log.to_client,
        on_cable.concat(),
        "and every byte the client got"
    );
    // Frames: the good replies, junk after a reply, one byte at a time, two replies in one write
    // (the second is an extra reply to no command: bytes only), after 4.9 s, good again.
    let frames: Vec<u32> = log
        .raw
        .iter()
        .filter_map(|(_, f)| f.tools.first().and_then(|t| t.frame))
        .collect();
    assert_eq!(frames, [1, 2, 7, 8, 10, 1], "{frames:?}");
}

/// A device behind a symlink at `link` (as `/dev/serial/by-id/...`) that vanishes in the middle
/// of its third BX reply (the pty closes: the port's fd hangs up, as at a USB re-enumeration)
/// and comes back 500 ms later on a new pty behind the same link, still at the rate it was at.
/// Returns the bytes it sent and a stop flag.
fn vanishing_device(link: PathBuf) -> (Arc<std::sync::Mutex<Vec<u8>>>, Arc<AtomicBool>) {
    let sent = Arc::new(std::sync::Mutex::new(Vec::new()));
    let stop = Arc::new(AtomicBool::new(false));
    let (sent2, stop2) = (Arc::clone(&sent), Arc::clone(&stop));
    let publish = move |slave: &std::path::Path| {
        let tmp = link.with_extension("tmp");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(slave, &tmp).expect("symlink");
        std::fs::rename(&tmp, &link).expect("rename");
    };
    let pty = || {
        let pair = nix::pty::openpty(None, None).expect("openpty");
        // Not inherited by the proxy started next (its copy would keep the master open, and the
        // device could never vanish).
        for fd in [&pair.master, &pair.slave] {
            let cloexec = nix::fcntl::FcntlArg::F_SETFD(nix::fcntl::FdFlag::FD_CLOEXEC);
            nix::fcntl::fcntl(fd, cloexec).expect("FD_CLOEXEC");
        }
        let mut tio = tcgetattr(&pair.slave).expect("tcgetattr");
        cfmakeraw(&mut tio);
        tcsetattr(&pair.slave, SetArg::TCSANOW, &tio).expect("raw slave");
        pair
    };
    let first = pty();
    publish(&nix::unistd::ttyname(&first.slave).expect("ttyname"));
    thread::spawn(move || {
        let mut pair = Some(first);
        let mut count = 0u32;
        for life in 0..2 {
            let p = pair.take().unwrap_or_else(pty);
            if life > 0 {
                publish(&nix::unistd::ttyname(&p.slave).expect("ttyname"));
            }
            let _slave = p.slave;
            let mut master = File::from(p.master);
            let mut line = Vec::new();
            'serve: while !stop2.load(Ordering::SeqCst) {
                let Some(commands) = next_commands(&mut master, &mut line) else {
                    break;
                };
                for line in commands {
                    let mut reply = if line.starts_with(b"BX") {
                        count += 1;
                        bx(4, count)
                    } else if line.starts_with(b"VER") {
                        ascii("Fake Aurora\nSerial Number: FAKE-0001\n")
                    } else {
                        b"OKAYA896\r".to_vec()
                    };
                    let vanish = life == 0 && count == 3 && reply.starts_with(&[0xC4, 0xA5]);
                    if vanish {
                        reply.truncate(60); // inside the second tool's pose
                    }
                    let _ = master.write_all(&reply);
                    sent2.lock().expect("lock").extend_from_slice(&reply);
                    if vanish {
                        thread::sleep(Duration::from_millis(50));
                        break 'serve;
                    }
                }
            }
            drop(master);
            thread::sleep(Duration::from_millis(500));
        }
    });
    (sent, stop)
}

/// The device vanishes inside a reply while the session runs at 115200 (finding 4) and returns
/// at that rate: the proxy reopens the port at 115200 and the client, still at 115200, is heard
/// again; the bytes of the reply cut short reach the client (before its next command), and the
/// client got exactly the bytes the device sent, all of them in the log.
#[test]
fn a_device_vanishing_mid_reply_returns_at_115200_and_nothing_is_lost() {
    let t = Duration::from_secs(10);
    let dir = tempfile::tempdir().expect("tempdir");
    let device = dir.path().join("by-id");
    let (sent, stop) = vanishing_device(device.clone());
    let (proxy, link, log_path) = start_proxy(dir.path(), &device, &["--device-timeout", "30"]);
    let mut c = RawClient::open(&link);
    assert_eq!(c.ask("INIT:"), "OKAYA896\r");
    assert_eq!(c.ask("COMM:50000"), "OKAYA896\r");
    c.set_baud(nix::sys::termios::BaudRate::B115200);
    for _ in 0..2 {
        c.send("BX:0801");
        let _ = c.read_bx(t);
    }
    // The third reply is cut by the device vanishing; the client keeps asking until a whole
    // reply comes again.
    c.send("BX:0801");
    let mut got = c.try_read_line(Duration::from_millis(500));
    let deadline = Instant::now() + Duration::from_secs(15);
    let whole = |got: &[u8]| {
        let at = got.windows(2).rposition(|w| w == [0xC4, 0xA5]);
        at.is_some_and(|i| BxReply::decode(&got[i..]).is_ok())
    };
    while !whole(&got) && Instant::now() < deadline {
        c.send("BX:0801");
        got.extend(c.try_read_line(Duration::from_millis(500)));
        got.extend(c.try_read_line(Duration::from_millis(100)));
    }
    drop(c);
    let (status, stderr) = proxy.terminate(Duration::from_secs(20));
    stop.store(true, Ordering::SeqCst);
    assert!(status.success(), "{stderr}");
    assert!(whole(&got), "never heard again: {got:02X?}\n{stderr}");
    assert!(
        got.starts_with(&bx(4, 3)[..60]),
        "the cut reply's bytes came first"
    );
    assert!(stderr.contains("at 115200 baud"), "{stderr}");
    let log = read_log(&log_path);
    let sent = sent.lock().expect("lock").clone();
    // All but the two `VER 0` answers (to the proxy's start-up and reopen probes) are in the log.
    let ver = ascii("Fake Aurora\nSerial Number: FAKE-0001\n").len();
    assert_eq!(log.from_device.len() + 2 * ver, sent.len());
    assert_eq!(
        log.to_client, log.from_device,
        "every device byte reached the client"
    );
    assert!(
        log.events
            .iter()
            .any(|e| matches!(e, emcal_log::Event::DeviceReconnected { .. })),
        "{:?}",
        log.events
    );
}

/// A client port opened like a serial line: raw, 9600 baud.
fn open_port(link: &std::path::Path) -> File {
    let port = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(link)
        .expect("open the link");
    let mut tio = tcgetattr(&port).expect("tcgetattr");
    cfmakeraw(&mut tio);
    nix::sys::termios::cfsetspeed(&mut tio, nix::sys::termios::BaudRate::B9600).expect("9600");
    tcsetattr(&port, SetArg::TCSANOW, &tio).expect("raw");
    port
}

/// What arrives on `port` within `wait` (until 300 ms of silence after the first byte).
fn read_for(port: &mut File, wait: Duration) -> Vec<u8> {
    use std::io::Read;
    use std::os::fd::AsFd;
    let (start, mut last, mut got) = (Instant::now(), Instant::now(), Vec::new());
    while start.elapsed() < wait && (got.is_empty() || last.elapsed() < ms(300)) {
        let mut fds = [nix::poll::PollFd::new(
            port.as_fd(),
            nix::poll::PollFlags::POLLIN,
        )];
        if nix::poll::poll(&mut fds, nix::poll::PollTimeout::from(50u16)).unwrap_or(0) > 0 {
            let mut buf = [0u8; 256];
            if let Ok(n) = port.read(&mut buf) {
                got.extend_from_slice(&buf[..n]);
                last = Instant::now();
            }
        }
    }
    got
}

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

/// Finding 3: a client that opens the port, flushes it as pyserial (`TCIFLUSH`) and ndicapi's
/// probe (`TCIOFLUSH`) do, and pauses 1 s is not reset (before: reset after 150 ms); ndicapi's own
/// break (at 9600: `TCIOFLUSH` twice, then `tcflush` + `tcsendbreak`, then waiting) still is.
#[test]
fn a_client_pausing_after_open_is_not_reset_and_ndicapis_break_still_is() {
    use nix::sys::termios::{FlushArg, tcflush, tcsendbreak};
    let dir = tempfile::tempdir().expect("tempdir");
    let (device, sent, stop) = fake_device(Vec::new());
    let (proxy, link, _log) = start_proxy(dir.path(), &device, &[]);
    let mut port = open_port(&link);
    tcflush(&port, FlushArg::TCIFLUSH).expect("flush");
    tcflush(&port, FlushArg::TCIOFLUSH).expect("flush");
    thread::sleep(ms(1000));
    port.write_all(b"INIT:E3A5\r").expect("write");
    assert_eq!(read_for(&mut port, ms(3000)), b"OKAYA896\r", "no reset");
    thread::sleep(ms(1000));
    assert_eq!(read_for(&mut port, ms(300)), b"", "nothing unasked");
    // ndicapi's ndiCommand(NULL) on Linux.
    tcflush(&port, FlushArg::TCIOFLUSH).expect("flush");
    tcflush(&port, FlushArg::TCIOFLUSH).expect("flush");
    let _ = tcsendbreak(&port, 0);
    let t = Instant::now();
    assert_eq!(
        read_for(&mut port, ms(5000)),
        b"RESETBE6F\r",
        "ndicapi's break"
    );
    assert!(t.elapsed() < ms(5000), "within ndicapi's 5 s");
    drop(port);
    let (status, stderr) = proxy.terminate(Duration::from_secs(20));
    stop.store(true, Ordering::SeqCst);
    assert!(status.success(), "{stderr}");
    assert_eq!(
        stderr.matches("client break inferred").count(),
        1,
        "one reset, at the break: {stderr}"
    );
    let sent = sent.lock().expect("lock").clone();
    assert!(!sent.is_empty());
}

/// The client closes in the middle of a reply (the rest comes 300 ms later) and a new client
/// opens after it: as on a cable (a closed port receives nothing), the new client reads nothing of
/// the old reply, and its own BX gets exactly its reply; the log holds every byte the device sent
/// and a frame for both whole replies.
#[test]
fn a_client_closing_mid_reply_and_a_new_client() {
    let first = bx(4, 1);
    let script = vec![
        vec![
            (first[..20].to_vec(), ms(300)),
            (first[20..].to_vec(), ms(0)),
        ],
        at_once(bx(4, 2)),
    ];
    let dir = tempfile::tempdir().expect("tempdir");
    let (device, sent, stop) = fake_device(script);
    let (proxy, link, log_path) = start_proxy(dir.path(), &device, &[]);
    let mut a = open_port(&link);
    a.write_all(b"BX:080100EC\r").expect("write");
    let got = read_for(&mut a, ms(150));
    assert_eq!(got, &first[..20], "the first client read the start");
    drop(a);
    thread::sleep(ms(600));
    let mut b = open_port(&link);
    assert_eq!(read_for(&mut b, ms(400)), b"", "nothing of the old reply");
    b.write_all(b"BX:080100EC\r").expect("write");
    assert_eq!(read_for(&mut b, ms(3000)), bx(4, 2), "its own reply, whole");
    drop(b);
    let (status, stderr) = proxy.terminate(Duration::from_secs(20));
    stop.store(true, Ordering::SeqCst);
    assert!(status.success(), "{stderr}");
    let log = read_log(&log_path);
    let script_bytes = [first, bx(4, 2)].concat();
    assert!(sent.lock().expect("lock").ends_with(&script_bytes));
    assert_eq!(log.from_device, script_bytes, "every byte the device sent");
    let frames: Vec<u32> = log
        .raw
        .iter()
        .filter_map(|(_, f)| f.tools.first().and_then(|t| t.frame))
        .collect();
    assert_eq!(frames, [1, 2], "{frames:?}");
}
