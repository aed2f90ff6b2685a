//! Pseudo-terminals that stand in for a serial port: what `emcal sim` offers its clients, and what
//! `emcal proxy` offers navigation software.
//!
//! [`Pty::open`] makes a pty pair the way real clients need it (ndi-protocol.md §6.5):
//! - the slave is put in raw mode right after `openpty` (no CR→LF translation, no echo), at 9600 8N1;
//! - we keep our own slave fd open for the whole life of the pty (otherwise the master sees EIO/hang-up
//!   between a client's close and its next open), and we never take a lock on it (ndicapi takes an
//!   exclusive `F_SETLK` write lock on open and fails if someone else holds one);
//! - the master is non-blocking and in `TIOCPKT` packet mode, so the client's `tcflush` calls show up as
//!   control packets ([`Packet::Control`]); a serial break does not cross a pty, and [`BreakDetector`]
//!   infers it from what ndicapi's break leaves visible: a full flush at 9600 baud, then silence;
//! - [`Pty::client_line`] reads the line settings the client chose (baud, data bits, parity, stop bits)
//!   with `tcgetattr` on our own slave fd: a pty stores them but ignores them, so this is the only way to
//!   know whether the client and the (virtual) device agree on the baud rate.
//!
//! [`Pty::publish`] puts a stable symlink in front of the slave (`/dev/pts/N` changes from run to run)
//! and returns a [`LinkGuard`] that removes it again.

use std::fs;
use std::io;
use std::os::fd::{AsFd, AsRawFd, BorrowedFd, OwnedFd};
use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use nix::errno::Errno;
use nix::fcntl::{FcntlArg, OFlag, fcntl};
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
use nix::sys::signal::{SigSet, Signal};
use nix::sys::termios::{
    self, BaudRate, ControlFlags, SetArg, SpecialCharacterIndices, cfmakeraw, cfsetspeed,
    tcgetattr, tcsetattr,
};

/// `TIOCPKT` control byte bit: the slave flushed its input queue (`tcflush(TCIFLUSH)`).
pub const TIOCPKT_FLUSHREAD: u8 = 0x01;
/// `TIOCPKT` control byte bit: the slave flushed its output queue (`tcflush(TCOFLUSH)`).
pub const TIOCPKT_FLUSHWRITE: u8 = 0x02;

nix::ioctl_write_ptr_bad!(
    /// `ioctl(fd, TIOCPKT, &int)`: switch packet mode on (non-zero) or off.
    tiocpkt,
    nix::libc::TIOCPKT,
    nix::libc::c_int
);

/// One pseudo-terminal pair: the master we serve, and our own slave fd kept open.
#[derive(Debug)]
pub struct Pty {
    master: OwnedFd,
    slave: OwnedFd,
    slave_path: PathBuf,
}

/// What one read from the master gave.
#[derive(Debug, PartialEq, Eq)]
pub enum Packet<'b> {
    /// Bytes the client wrote (never empty).
    Data(&'b [u8]),
    /// A `TIOCPKT` control byte: [`TIOCPKT_FLUSHREAD`], [`TIOCPKT_FLUSHWRITE`] (0x03 = `TCIOFLUSH`),
    /// or the flow-control bits, which we ignore.
    Control(u8),
    /// Nothing to read right now.
    Empty,
}

/// Parity of a serial line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Parity {
    /// No parity bit.
    None,
    /// Odd parity.
    Odd,
    /// Even parity.
    Even,
}

/// The line settings a client put on the slave (stored by the pty, without effect on the bytes).
/// Linux ptys force 8 data bits without parity whatever the client asks, so only the baud, stop
/// bits and handshake tell anything there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LineSettings {
    /// Output baud rate in bit/s (`None` for a rate the table below does not know).
    pub baud: Option<u32>,
    /// Data bits (5..=8).
    pub data_bits: u8,
    /// Parity.
    pub parity: Parity,
    /// Stop bits (1 or 2).
    pub stop_bits: u8,
    /// Hardware (RTS/CTS) handshake.
    pub hardware_handshake: bool,
}

impl Pty {
    /// Opens a pty pair: slave raw at 9600 8N1 and kept open by us, master non-blocking in packet
    /// mode.
    pub fn open() -> anyhow::Result<Pty> {
        let pair =
            nix::pty::openpty(None, None).context("cannot open a pseudo-terminal (openpty)")?;
        let slave_path = nix::unistd::ttyname(&pair.slave).context("cannot name the pty slave")?;
        let mut tio = tcgetattr(&pair.slave).context("tcgetattr on the pty slave")?;
        cfmakeraw(&mut tio);
        tio.control_flags |= ControlFlags::CLOCAL | ControlFlags::CREAD;
        tio.control_flags &= !(ControlFlags::CSTOPB | ControlFlags::CRTSCTS);
        tio.control_chars[SpecialCharacterIndices::VMIN as usize] = 1;
        tio.control_chars[SpecialCharacterIndices::VTIME as usize] = 0;
        cfsetspeed(&mut tio, BaudRate::B9600).context("cfsetspeed on the pty slave")?;
        tcsetattr(&pair.slave, SetArg::TCSANOW, &tio).context("raw mode on the pty slave")?;
        let flags =
            fcntl(&pair.master, FcntlArg::F_GETFL).context("fcntl(F_GETFL) on the pty master")?;
        let flags = OFlag::from_bits_truncate(flags) | OFlag::O_NONBLOCK;
        fcntl(&pair.master, FcntlArg::F_SETFL(flags)).context("non-blocking pty master")?;
        let on: nix::libc::c_int = 1;
        // SAFETY: TIOCPKT takes a pointer to an int that lives across the call; the fd is open.
        unsafe { tiocpkt(pair.master.as_raw_fd(), &on) }.context("TIOCPKT on the pty master")?;
        Ok(Pty {
            master: pair.master,
            slave: pair.slave,
            slave_path,
        })
    }

    /// The slave device path (`/dev/pts/N`).
    pub fn slave_path(&self) -> &Path {
        &self.slave_path
    }

    /// The master fd, for `poll`.
    pub fn master_fd(&self) -> BorrowedFd<'_> {
        self.master.as_fd()
    }

    /// Reads one packet from the master into `buf` (which must hold at least 2 bytes: the packet
    /// byte and one data byte). Never blocks.
    pub fn read_packet<'b>(&self, buf: &'b mut [u8]) -> io::Result<Packet<'b>> {
        if buf.len() < 2 {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "read buffer too small",
            ));
        }
        match nix::unistd::read(&self.master, buf) {
            Ok(0) => Ok(Packet::Empty),
            Ok(n) => match buf.split_first() {
                Some((&0, rest)) if n > 1 => Ok(Packet::Data(&rest[..n - 1])),
                Some((&0, _)) => Ok(Packet::Empty),
                Some((&ctrl, _)) => Ok(Packet::Control(ctrl)),
                None => Ok(Packet::Empty),
            },
            Err(Errno::EAGAIN) | Err(Errno::EINTR) => Ok(Packet::Empty),
            // With our own slave fd open this does not happen; report it as nothing to read.
            Err(Errno::EIO) => Ok(Packet::Empty),
            Err(e) => Err(io::Error::from(e)),
        }
    }

    /// Writes all of `bytes` to the client, waiting (poll) while the pty buffer is full, at most
    /// `timeout` in total. Returns the number of bytes written (less than `bytes.len()` only when the
    /// client has not read for `timeout`: then the rest is dropped, as a serial line would lose it).
    pub fn write_all(&self, bytes: &[u8], timeout: Duration) -> io::Result<usize> {
        let deadline = Instant::now() + timeout;
        let mut done = 0;
        while done < bytes.len() {
            match nix::unistd::write(&self.master, &bytes[done..]) {
                Ok(n) => done += n,
                Err(Errno::EINTR) => {}
                Err(Errno::EAGAIN) => {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        break;
                    }
                    let ms = u16::try_from(left.as_millis().clamp(1, 100)).unwrap_or(100);
                    let mut fds = [PollFd::new(self.master.as_fd(), PollFlags::POLLOUT)];
                    match poll(&mut fds, PollTimeout::from(ms)) {
                        Ok(_) | Err(Errno::EINTR) => {}
                        Err(e) => return Err(io::Error::from(e)),
                    }
                }
                Err(e) => return Err(io::Error::from(e)),
            }
        }
        Ok(done)
    }

    /// The line settings the client last set on the slave.
    pub fn client_line(&self) -> io::Result<LineSettings> {
        let tio = tcgetattr(&self.slave).map_err(io::Error::from)?;
        let cflag = tio.control_flags;
        let data_bits = match cflag & ControlFlags::CSIZE {
            ControlFlags::CS5 => 5,
            ControlFlags::CS6 => 6,
            ControlFlags::CS7 => 7,
            _ => 8,
        };
        let parity = if !cflag.contains(ControlFlags::PARENB) {
            Parity::None
        } else if cflag.contains(ControlFlags::PARODD) {
            Parity::Odd
        } else {
            Parity::Even
        };
        Ok(LineSettings {
            baud: output_baud(&tio),
            data_bits,
            parity,
            stop_bits: if cflag.contains(ControlFlags::CSTOPB) {
                2
            } else {
                1
            },
            hardware_handshake: cflag.contains(ControlFlags::CRTSCTS),
        })
    }

    /// Puts a symlink at `link` pointing to the slave. A stale symlink there is replaced (one that
    /// dangles, or that points to a pty slave under `/dev/pts`: pty numbers are reused, so a link
    /// left by a killed run may point at someone else's terminal); anything else (a file, a
    /// directory, a symlink to a real device or file) is refused. The link is created under a
    /// temporary name and renamed into place, so it appears atomically.
    pub fn publish(&self, link: &Path) -> anyhow::Result<LinkGuard> {
        publish_link(&self.slave_path, link)
    }
}

/// Puts a symlink at `link` pointing to `target` (a pty slave), with the rules of [`Pty::publish`].
///
/// The link's directory is opened once (`O_DIRECTORY | O_NOFOLLOW`: its last component may not be
/// a symlink) and the temporary link is made and renamed into place relative to that open
/// directory (`symlinkat`, `renameat`): once the checks have passed, swapping the directory path
/// (or a component of it) for a symlink cannot redirect where the link lands.
fn publish_link(target: &Path, link: &Path) -> anyhow::Result<LinkGuard> {
    check_link_path(link)?;
    let dir = open_link_dir(link)?;
    publish_in(&dir, target, link)
}

/// The directory of `link`, opened without following a symlink in its last component.
fn open_link_dir(link: &Path) -> anyhow::Result<OwnedFd> {
    let dir = match link.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let flags = OFlag::O_DIRECTORY | OFlag::O_NOFOLLOW | OFlag::O_CLOEXEC | OFlag::O_RDONLY;
    nix::fcntl::open(dir, flags, nix::sys::stat::Mode::empty())
        .with_context(|| format!("cannot open the directory of the link {}", link.display()))
}

/// [`publish_link`] in the directory already open as `dir`.
fn publish_in(dir: &OwnedFd, target: &Path, link: &Path) -> anyhow::Result<LinkGuard> {
    let name = link
        .file_name()
        .with_context(|| format!("link path {} has no file name", link.display()))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".emcal-{}.tmp", std::process::id()));
    let tmp = Path::new(&tmp_name);
    let unlink = |p: &Path| {
        let _ = nix::unistd::unlinkat(dir, p, nix::unistd::UnlinkatFlags::NoRemoveDir);
    };
    unlink(tmp);
    nix::unistd::symlinkat(target, dir, tmp)
        .with_context(|| format!("cannot create a symlink beside {}", link.display()))?;
    if let Err(e) = nix::fcntl::renameat(dir, tmp, dir, Path::new(name)) {
        unlink(tmp);
        return Err(e).with_context(|| format!("cannot create the link {}", link.display()));
    }
    Ok(LinkGuard {
        link: link.to_path_buf(),
        target: target.to_path_buf(),
    })
}

/// Refuses a link path whose directory does not exist, or that holds anything but a stale symlink
/// (before anything is started; `emcal proxy` and `emcal sim`).
pub fn check_link_arg(link: &Path) -> anyhow::Result<()> {
    check_link_path(link)?;
    let dir = match link.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let mode = match fs::metadata(dir) {
        Ok(m) if m.is_dir() => m.permissions().mode(),
        _ => bail!(
            "the directory of the link {} does not exist",
            link.display()
        ),
    };
    // Anyone could swap the link between our check and our rename: no sticky bit, no link.
    if mode & 0o002 != 0 && mode & 0o1000 == 0 {
        bail!(
            "the directory of the link {} is writable by every user and has no sticky bit; \
             use $XDG_RUNTIME_DIR or /run/emcal",
            link.display()
        );
    }
    Ok(())
}

/// Refuses a link path that holds anything but a stale symlink (see [`Pty::publish`]); lets a
/// command refuse before it starts anything.
pub fn check_link_path(link: &Path) -> anyhow::Result<()> {
    let meta = match fs::symlink_metadata(link) {
        Ok(m) => m,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e).with_context(|| format!("cannot inspect {}", link.display())),
    };
    if !meta.file_type().is_symlink() {
        bail!(
            "{} exists and is not a symlink; refusing to replace it (remove it or choose another --link)",
            link.display()
        );
    }
    let target = fs::read_link(link)
        .with_context(|| format!("cannot read the symlink {}", link.display()))?;
    let target = if target.is_absolute() {
        target
    } else {
        link.parent().unwrap_or(Path::new(".")).join(target)
    };
    match fs::metadata(&target) {
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e).with_context(|| format!("cannot inspect {}", target.display())),
        // A /dev/pts node exists only while its master is open: another process serves it.
        Ok(m) if m.file_type().is_char_device() && target.starts_with("/dev/pts") => bail!(
            "{} is the link of a live pty ({}) that another process (a proxy or a sim) serves; \
             refusing to take it over (stop that process, or remove the link if it is stale)",
            link.display(),
            target.display()
        ),
        Ok(_) => bail!(
            "{} is a symlink to {}, which is not a stale pty link; refusing to replace it",
            link.display(),
            target.display()
        ),
    }
}

/// Removes the symlink made by [`Pty::publish`] when dropped (if it still points to our slave).
#[derive(Debug)]
pub struct LinkGuard {
    link: PathBuf,
    target: PathBuf,
}

impl LinkGuard {
    /// The link path.
    pub fn path(&self) -> &Path {
        &self.link
    }

    /// The pty slave the link points to.
    pub fn target(&self) -> &Path {
        &self.target
    }
}

impl Drop for LinkGuard {
    fn drop(&mut self) {
        if fs::read_link(&self.link).is_ok_and(|t| t == self.target) {
            let _ = fs::remove_file(&self.link);
        }
    }
}

/// The output speed of a termios in bit/s, or `None` for a speed with no standard code.
///
/// nix's `cfgetospeed` panics when the speed code is not one it knows (`BOTHER`, which the
/// `serialport` crate sets on Linux for custom rates), so the code is read through libc and
/// converted fallibly: a client's odd setting must never bring the device down.
fn output_baud(tio: &termios::Termios) -> Option<u32> {
    let raw: nix::libc::termios = tio.clone().into();
    // SAFETY: `raw` is a valid, initialised termios structure owned by this frame.
    let code = unsafe { nix::libc::cfgetospeed(&raw) };
    BaudRate::try_from(code).ok().and_then(baud_bps)
}

/// Baud rate in bit/s of a termios speed code.
pub fn baud_bps(rate: BaudRate) -> Option<u32> {
    use BaudRate as B;
    let bps = match rate {
        B::B0 => 0,
        B::B50 => 50,
        B::B75 => 75,
        B::B110 => 110,
        B::B134 => 134,
        B::B150 => 150,
        B::B200 => 200,
        B::B300 => 300,
        B::B600 => 600,
        B::B1200 => 1200,
        B::B1800 => 1800,
        B::B2400 => 2400,
        B::B4800 => 4800,
        B::B9600 => 9600,
        B::B19200 => 19200,
        B::B38400 => 38400,
        B::B57600 => 57600,
        B::B115200 => 115_200,
        B::B230400 => 230_400,
        B::B460800 => 460_800,
        B::B500000 => 500_000,
        B::B576000 => 576_000,
        B::B921600 => 921_600,
        B::B1000000 => 1_000_000,
        B::B1152000 => 1_152_000,
        B::B1500000 => 1_500_000,
        B::B2000000 => 2_000_000,
        _ => return None,
    };
    Some(bps)
}

/// Blocks SIGINT, SIGTERM and SIGHUP in the calling thread (and so in every thread it spawns
/// afterwards) and starts a thread that waits for any of them and then sets the returned flag. A
/// pty server (`emcal sim`, `emcal proxy`) calls it first, polls the flag in its loops, and cleans
/// up (links, logs) when it is set.
pub fn stop_on_signals() -> anyhow::Result<Arc<AtomicBool>> {
    let mut signals = SigSet::empty();
    signals.add(Signal::SIGINT);
    signals.add(Signal::SIGTERM);
    // A closed terminal (or a service manager's reload) must finalise the log like SIGTERM,
    // not kill the process with the log unfinished (reliability finding 7).
    signals.add(Signal::SIGHUP);
    signals
        .thread_block()
        .context("cannot block SIGINT/SIGTERM/SIGHUP")?;
    let stop = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&stop);
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            if signals.wait().is_ok() {
                flag.store(true, Ordering::SeqCst);
            }
        })
        .context("cannot start the signal thread")?;
    Ok(stop)
}

/// How long the line must stay quiet after a full flush at 9600 before it counts as a break: longer
/// than a client's pause after opening the port (1 s is tested not to reset), well inside the 5 s
/// ndicapi then waits for `RESETBE6F`.
pub const BREAK_SILENCE: Duration = Duration::from_millis(1500);

/// The client's line rate at which ndicapi (and emcal's own client) send a break: they set 9600
/// first, as the device answers a break at 9600.
pub const BREAK_BAUD: u32 = 9600;

/// Infers a client's serial break on a pty (ndi-protocol.md §6.5(a)). On Linux ndicapi breaks in
/// two places, both at 9600 baud: its probe's fallback (`INIT` unanswered for 100 ms: two
/// `tcflush(TCIOFLUSH)`, then `ndiSerialBreak` = `tcflush(TCIOFLUSH)` + `tcsendbreak`, then up to
/// 5 s waiting for `RESETBE6F`) and `ndiCommand(NULL)` (set 9600, `tcflush(TCIOFLUSH)`, then
/// `ndiSerialBreak`, then the read). A pty has no `break_ctl`: `tcsendbreak` on the slave returns at
/// once and nothing of it reaches the master. What the master sees is the flushes, merged by the
/// kernel into one control packet with both flush bits (0x03) when they come back to back, the
/// slave's line settings (readable on the master) and timing. So a break is: a 0x03 packet while the
/// client's line is at [`BREAK_BAUD`] (or its rate cannot be read), followed by [`BREAK_SILENCE`]
/// without a byte from the client, while the device is not in the middle of a reply. Not a break:
/// pyserial's open (`TCIFLUSH` only, 0x01), any flush followed by a command within the silence (a
/// client that opens, flushes as ndicapi's probe does, pauses 1 s and goes on), a flush at another
/// rate. A client that flushes both queues at 9600 and then says nothing for 1.5 s is taken for
/// a break: no pty can tell the two apart.
#[derive(Debug, Clone, Default)]
pub struct BreakDetector {
    pending_since: Option<Instant>,
}

impl BreakDetector {
    /// A detector waiting [`BREAK_SILENCE`].
    pub fn new() -> BreakDetector {
        BreakDetector::default()
    }

    /// A control packet arrived at `now`; `client_baud`: the client's line rate then, if known.
    pub fn on_control(&mut self, ctrl: u8, client_baud: Option<u32>, now: Instant) {
        let both = TIOCPKT_FLUSHREAD | TIOCPKT_FLUSHWRITE;
        if ctrl & both == both && client_baud.is_none_or(|b| b == BREAK_BAUD) {
            self.pending_since = Some(now);
        }
    }

    /// Client bytes arrived: whatever the flush was, it was not a break.
    pub fn on_data(&mut self) {
        self.pending_since = None;
    }

    /// Whether a break is to be acted on at `now` (then the detector is disarmed). `device_busy`:
    /// the device is in the middle of a reply (a real device behind a proxy); the decision waits.
    pub fn poll(&mut self, now: Instant, device_busy: bool) -> bool {
        match self.pending_since {
            Some(t) if !device_busy && now.saturating_duration_since(t) >= BREAK_SILENCE => {
                self.pending_since = None;
                true
            }
            _ => false,
        }
    }

    /// When [`BreakDetector::poll`] should be called next (for a poll timeout), if a flush is pending.
    pub fn deadline(&self) -> Option<Instant> {
        self.pending_since.map(|t| t + BREAK_SILENCE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nix::sys::termios::FlushArg;
    use std::io::{Read, Write};

    /// Opens the slave by path the way a client does.
    fn client(pty: &Pty) -> fs::File {
        fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(pty.slave_path())
            .expect("open slave")
    }

    /// Reads packets until one arrives or 1 s passes.
    fn next_packet(pty: &Pty, buf: &mut [u8]) -> (Vec<u8>, Option<u8>) {
        let deadline = Instant::now() + Duration::from_secs(1);
        while Instant::now() < deadline {
            let mut fds = [PollFd::new(pty.master_fd(), PollFlags::POLLIN)];
            let _ = poll(&mut fds, PollTimeout::from(50u16));
            match pty.read_packet(buf).expect("read") {
                Packet::Data(d) => return (d.to_vec(), None),
                Packet::Control(c) => return (Vec::new(), Some(c)),
                Packet::Empty => {}
            }
        }
        panic!("no packet within 1 s");
    }

    /// Regression (found through the proxy): a client that sets a custom rate the way the
    /// `serialport` crate does on Linux (termios2 with `BOTHER`) made `client_line` panic inside
    /// nix. The rate is now reported as unknown.
    #[test]
    fn custom_client_rate_is_unknown_not_a_panic() {
        let pty = Pty::open().expect("pty");
        let path = pty.slave_path().to_string_lossy().into_owned();
        let port = serialport::new(path, 250_000)
            .timeout(Duration::from_millis(10))
            .open()
            .expect("open slave with a custom rate");
        let line = pty.client_line().expect("line");
        assert_eq!(line.baud, None);
        drop(port);
    }

    #[test]
    fn raw_mode_packets_flushes_and_baud_readback() {
        let pty = Pty::open().expect("pty");
        assert!(pty.slave_path().starts_with("/dev/pts"));
        let line = pty.client_line().expect("line");
        assert_eq!(line.baud, Some(9600));
        assert_eq!(
            (line.data_bits, line.parity, line.stop_bits),
            (8, Parity::None, 1)
        );
        let mut c = client(&pty);
        // CR must arrive as CR (raw mode: no ICRNL on our side, no ONLCR on theirs).
        c.write_all(b"INIT:E3A5\r").expect("write");
        let mut buf = vec![0u8; 256];
        let mut got = Vec::new();
        while got.len() < 10 {
            let (d, ctrl) = next_packet(&pty, &mut buf);
            assert_eq!(ctrl, None);
            got.extend(d);
        }
        assert_eq!(got, b"INIT:E3A5\r");
        // Bytes to the client arrive unchanged, 8-bit clean, no echo came back to us above.
        let reply = [0xC4u8, 0xA5, 0x0D, 0x0A, 0x00, 0xFF, b'\r'];
        assert_eq!(
            pty.write_all(&reply, Duration::from_secs(1)).expect("w"),
            reply.len()
        );
        let mut back = [0u8; 7];
        c.read_exact(&mut back).expect("read back");
        assert_eq!(back, reply);
        // The client's flushes show up as control packets.
        termios::tcflush(&c, FlushArg::TCIOFLUSH).expect("flush");
        let (_, ctrl) = next_packet(&pty, &mut buf);
        assert_eq!(ctrl.map(|c| c & 0x03), Some(0x03));
        termios::tcflush(&c, FlushArg::TCIFLUSH).expect("flush");
        let (_, ctrl) = next_packet(&pty, &mut buf);
        assert_eq!(ctrl.map(|c| c & 0x03), Some(TIOCPKT_FLUSHREAD));
        // The baud the client sets is visible on our slave fd.
        let mut tio = tcgetattr(&c).expect("tcgetattr");
        cfsetspeed(&mut tio, BaudRate::B115200).expect("speed");
        tio.control_flags |= ControlFlags::PARENB | ControlFlags::CSTOPB;
        tcsetattr(&c, SetArg::TCSADRAIN, &tio).expect("tcsetattr");
        let line = pty.client_line().expect("line");
        assert_eq!(line.baud, Some(115_200));
        assert_eq!(line.stop_bits, 2);
        // Linux ptys force CS8 without parity, whatever the client asks.
        assert_eq!((line.data_bits, line.parity), (8, Parity::None));
        // The client closing does not hang up our master (we keep our slave fd).
        drop(c);
        assert_eq!(
            pty.read_packet(&mut buf).expect("after close"),
            Packet::Empty
        );
        let c2 = client(&pty);
        drop(c2);
    }

    #[test]
    fn ndicapi_style_lock_succeeds() {
        // ndicapi takes an exclusive write lock on open: it must not find one of ours.
        let pty = Pty::open().expect("pty");
        let c = client(&pty);
        let lock = nix::libc::flock {
            l_type: nix::libc::F_WRLCK as i16,
            l_whence: nix::libc::SEEK_SET as i16,
            l_start: 0,
            l_len: 0,
            l_pid: 0,
        };
        fcntl(&c, FcntlArg::F_SETLK(&lock)).expect("exclusive lock on the slave");
    }

    /// Points `link` at a fresh pty that is then closed (its `/dev/pts` node gone), as an
    /// earlier run that died would leave it; `guard` (the live one) is dropped first.
    fn pty_for_stale_link(link: &Path) -> PathBuf {
        let dead = Pty::open().expect("pty");
        let target = dead.slave_path().to_path_buf();
        std::os::unix::fs::symlink(&target, link).expect("symlink");
        drop(dead);
        target
    }

    #[test]
    fn a_link_in_a_world_writable_directory_without_sticky_bit_is_refused() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = tempfile::tempdir().expect("tempdir");
        fs::set_permissions(dir.path(), fs::Permissions::from_mode(0o777)).expect("chmod");
        let err = check_link_arg(&dir.path().join("aurora")).expect_err("refused");
        assert!(format!("{err:#}").contains("sticky"), "{err:#}");
        fs::set_permissions(dir.path(), fs::Permissions::from_mode(0o1777)).expect("chmod");
        check_link_arg(&dir.path().join("aurora")).expect("sticky: as /tmp");
    }

    #[test]
    fn the_link_lands_in_the_directory_checked_even_if_its_path_is_swapped() {
        let root = tempfile::tempdir().expect("tempdir");
        let checked = root.path().join("run");
        let elsewhere = root.path().join("elsewhere");
        fs::create_dir(&checked).expect("mkdir");
        fs::create_dir(&elsewhere).expect("mkdir");
        let link = checked.join("aurora");
        let dir = open_link_dir(&link).expect("open the directory");
        // Between the checks and the link: the directory path now names another directory.
        fs::rename(&checked, root.path().join("moved")).expect("mv");
        std::os::unix::fs::symlink(&elsewhere, &checked).expect("symlink");
        let _guard = publish_in(&dir, Path::new("/dev/pts/0"), &link).expect("publish");
        assert!(
            fs::symlink_metadata(root.path().join("moved/aurora")).is_ok(),
            "in the directory that was checked"
        );
        assert!(
            fs::symlink_metadata(elsewhere.join("aurora")).is_err(),
            "not redirected"
        );
        // A directory path whose last component is a symlink is not opened.
        assert!(open_link_dir(&checked.join("aurora")).is_err());
    }

    #[test]
    fn publish_replaces_stale_links_and_refuses_files() {
        let dir = tempfile::tempdir().expect("tempdir");
        let pty = Pty::open().expect("pty");
        let link = dir.path().join("aurora");
        // Dangling symlink: replaced.
        std::os::unix::fs::symlink("/dev/pts/does-not-exist-9999", &link).expect("symlink");
        let guard = pty.publish(&link).expect("publish over dangling link");
        assert_eq!(fs::read_link(&link).expect("link"), pty.slave_path());
        // A link to a live pty (another proxy's): refused, untouched (reliability finding 9).
        let other = Pty::open().expect("pty 2");
        let err = other.publish(&link).expect_err("must refuse a live link");
        assert!(format!("{err:#}").contains("live pty"), "{err:#}");
        assert_eq!(fs::read_link(&link).expect("link"), pty.slave_path());
        // A link to a pty whose master closed: stale, replaced.
        // The kernel hands a freed pty number to the next opener, and the tests beside this one open
        // ptys: retry while the dead pty's number was taken again before the publish.
        drop(guard);
        let mut guard2 = None;
        for _ in 0..50 {
            let dead = pty_for_stale_link(&link);
            match other.publish(&link) {
                Ok(g) => {
                    guard2 = Some(g);
                    break;
                }
                Err(e) => {
                    assert!(dead.exists(), "refused a stale link: {e:#}");
                    fs::remove_file(&link).expect("rm");
                }
            }
        }
        let guard2 = guard2.expect("publish over a stale pty link");
        assert_eq!(fs::read_link(&link).expect("link"), other.slave_path());
        drop(guard2);
        assert!(fs::symlink_metadata(&link).is_err(), "link removed on drop");
        let pty = Pty::open().expect("pty 3");
        // A regular file: refused, untouched.
        fs::write(&link, b"keep").expect("file");
        let err = pty.publish(&link).expect_err("must refuse a file");
        assert!(format!("{err:#}").contains("not a symlink"), "{err:#}");
        assert_eq!(fs::read(&link).expect("file"), b"keep");
        fs::remove_file(&link).expect("rm");
        // A symlink to a real file: refused.
        let target = dir.path().join("real");
        fs::write(&target, b"x").expect("file");
        std::os::unix::fs::symlink(&target, &link).expect("symlink");
        assert!(pty.publish(&link).is_err());
        // No temporary files left behind.
        let names: Vec<_> = fs::read_dir(dir.path())
            .expect("dir")
            .map(|e| e.expect("e").file_name())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }

    #[test]
    fn break_detector_needs_full_flush_then_silence() {
        let t0 = Instant::now();
        let ms = |n| t0 + Duration::from_millis(n);
        let mut d = BreakDetector::new();
        assert!(!d.poll(ms(1000), false));
        let at_9600 = Some(BREAK_BAUD);
        // A read flush alone (pyserial's open, ndicapi's pre-command TCIFLUSH) is not a break.
        d.on_control(TIOCPKT_FLUSHREAD, at_9600, ms(0));
        assert_eq!(d.deadline(), None);
        assert!(!d.poll(ms(5000), false));
        // Full flush at another rate: not a break (ndicapi sets 9600 before its break).
        d.on_control(0x03, Some(115_200), ms(0));
        assert_eq!(d.deadline(), None);
        // Full flush, then a command after a pause of 1 s (client open): not a break.
        d.on_control(0x03, at_9600, ms(0));
        assert_eq!(d.deadline(), Some(ms(1500)));
        assert!(!d.poll(ms(1000), false));
        d.on_data();
        assert!(!d.poll(ms(5000), false));
        // Full flush at 9600 (or at a rate not known) then silence: a break after 1.5 s, not
        // before, once only.
        for baud in [at_9600, None] {
            d.on_control(0x03, baud, ms(10_000));
            assert!(!d.poll(ms(11_499), false));
            assert!(
                !d.poll(ms(11_500), true),
                "waits while the device is mid-reply"
            );
            assert!(d.poll(ms(11_501), false));
            assert!(!d.poll(ms(12_000), false));
        }
    }

    #[test]
    fn baud_tables_agree() {
        use BaudRate as B;
        let table = [
            (B::B9600, 9600),
            (B::B19200, 19200),
            (B::B115200, 115_200),
            (B::B921600, 921_600),
        ];
        for (rate, bps) in table {
            assert_eq!(baud_bps(rate), Some(bps));
        }
    }
}
