//! The device side of the proxy: a serial port opened with the `serialport` crate (a real
//! `/dev/ttyUSB*`, or a pty slave such as `emcal sim`'s link), raw 8N1, no handshake.
//!
//! Reads are driven by the proxy's `poll` loop ([`DevicePort::fd`]); a read that finds the port gone
//! (EOF, `EIO`, hang-up) is reported as [`DeviceRead::Gone`] so the proxy can log a gap and reopen.
//! Baud changes wait until the bytes already written have left (`tcdrain`), as the device switches
//! only after it has received the command.

use std::io::{self, Write};
use std::os::fd::{AsRawFd, BorrowedFd, RawFd};
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use nix::errno::Errno;
use serialport::{DataBits, FlowControl, Parity, SerialPort, StopBits, TTYPort};

/// How long a write may wait for room in the port before it fails.
const WRITE_TIMEOUT: Duration = Duration::from_secs(2);
/// Length of a real serial break (ndicapi's `tcsendbreak(fd, 0)` is 0.25–0.5 s).
pub const BREAK_LENGTH: Duration = Duration::from_millis(300);

/// The COMM rates (ndi-protocol.md §2.2) in bit/s.
pub const COMM_RATES: [u32; 9] = [
    9600, 14_400, 19_200, 38_400, 57_600, 115_200, 230_400, 921_600, 1_228_739,
];

/// The device's serial port.
pub struct DevicePort {
    port: TTYPort,
    path: PathBuf,
    baud: u32,
    is_pty: bool,
}

impl std::fmt::Debug for DevicePort {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DevicePort")
            .field("path", &self.path)
            .field("baud", &self.baud)
            .finish_non_exhaustive()
    }
}

/// What one read gave.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceRead {
    /// `n` bytes.
    Data(usize),
    /// Nothing right now.
    Empty,
    /// The port went away (unplugged, or the virtual device exited).
    Gone,
}

impl DevicePort {
    /// Opens `path` at `baud`, 8N1, no handshake, exclusive (`TIOCEXCL`): a second process that
    /// opened the port would read reply bytes meant for the proxy's clients. The lock ends when
    /// the proxy closes the port; a virtual device keeps its own fd, so a restart is not kept out.
    /// (A process with `CAP_SYS_ADMIN` can still open an exclusive tty: the kernel's rule.)
    pub fn open(path: &Path, baud: u32) -> anyhow::Result<DevicePort> {
        let name = path.to_string_lossy().into_owned();
        let mut port = serialport::new(name, baud)
            .data_bits(DataBits::Eight)
            .parity(Parity::None)
            .stop_bits(StopBits::One)
            .flow_control(FlowControl::None)
            .timeout(WRITE_TIMEOUT)
            .open_native()
            .with_context(|| format!("cannot open the device {}", path.display()))?;
        port.set_exclusive(true)
            .with_context(|| format!("cannot lock the device {}", path.display()))?;
        let is_pty = std::fs::canonicalize(path).is_ok_and(|p| p.starts_with("/dev/pts"));
        let mut port = DevicePort {
            port,
            path: path.to_path_buf(),
            baud,
            is_pty,
        };
        // serialport sets every rate as BOTHER; use the classic code where there is one (a
        // virtual device reading the line with cfgetospeed expects it).
        port.set_baud(baud)
            .with_context(|| format!("cannot set {baud} baud on {}", path.display()))?;
        Ok(port)
    }

    /// The fd, for `poll`.
    pub fn fd(&self) -> BorrowedFd<'_> {
        // SAFETY: the fd stays open as long as `self.port` lives, which outlives the borrow.
        unsafe { BorrowedFd::borrow_raw(self.port.as_raw_fd()) }
    }

    fn raw(&self) -> RawFd {
        self.port.as_raw_fd()
    }

    /// Reads what is available (call after `poll` reported the fd readable, or to probe).
    pub fn read(&mut self, buf: &mut [u8]) -> io::Result<DeviceRead> {
        // SAFETY: as in `fd`.
        let fd = unsafe { BorrowedFd::borrow_raw(self.raw()) };
        let mut fds = [nix::poll::PollFd::new(fd, nix::poll::PollFlags::POLLIN)];
        match nix::poll::poll(&mut fds, nix::poll::PollTimeout::ZERO) {
            Ok(0) | Err(Errno::EINTR) => return Ok(DeviceRead::Empty),
            Ok(_) => {}
            Err(e) => return Err(io::Error::from(e)),
        }
        let revents = fds[0].revents().unwrap_or(nix::poll::PollFlags::empty());
        if revents.intersects(nix::poll::PollFlags::POLLNVAL) {
            return Ok(DeviceRead::Gone);
        }
        self.read_ready(buf)
    }

    /// [`DevicePort::read`] for a caller whose own `poll` just reported the port readable (or hung
    /// up, or in error): the read alone, without a second readiness probe.
    pub fn read_ready(&mut self, buf: &mut [u8]) -> io::Result<DeviceRead> {
        // SAFETY: as in `fd`.
        let fd = unsafe { BorrowedFd::borrow_raw(self.raw()) };
        match nix::unistd::read(fd, buf) {
            Ok(0) => Ok(DeviceRead::Gone),
            Ok(n) => Ok(DeviceRead::Data(n)),
            Err(Errno::EAGAIN) | Err(Errno::EINTR) => Ok(DeviceRead::Empty),
            Err(Errno::EIO) | Err(Errno::ENXIO) | Err(Errno::ENODEV) => Ok(DeviceRead::Gone),
            Err(e) => Err(io::Error::from(e)),
        }
    }

    /// Writes all of `bytes`.
    pub fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.port.write_all(bytes)
    }

    /// Switches to `bps` after everything written so far has gone out.
    pub fn set_baud(&mut self, bps: u32) -> io::Result<()> {
        // SAFETY: as in `fd`.
        let fd = unsafe { BorrowedFd::borrow_raw(self.raw()) };
        match classic_rate(bps) {
            Some(rate) => {
                use nix::sys::termios::{SetArg, cfsetspeed, tcgetattr, tcsetattr};
                let mut tio = tcgetattr(fd).map_err(io::Error::from)?;
                cfsetspeed(&mut tio, rate).map_err(io::Error::from)?;
                // TCSADRAIN: what was written goes out at the old rate first.
                tcsetattr(fd, SetArg::TCSADRAIN, &tio).map_err(io::Error::from)?;
            }
            None => {
                nix::sys::termios::tcdrain(fd).map_err(io::Error::from)?;
                self.port
                    .set_baud_rate(bps)
                    .map_err(|e| io::Error::other(format!("cannot set {bps} baud: {e}")))?;
            }
        }
        self.baud = bps;
        Ok(())
    }

    /// Sends a real break of [`BREAK_LENGTH`] (blocks that long; only when the device does not
    /// answer anything gentler).
    pub fn send_break(&mut self) -> io::Result<()> {
        self.port
            .set_break()
            .map_err(|e| io::Error::other(format!("cannot set a break: {e}")))?;
        std::thread::sleep(BREAK_LENGTH);
        self.port
            .clear_break()
            .map_err(|e| io::Error::other(format!("cannot clear the break: {e}")))
    }

    /// The COMM rates this port accepts and reads back unchanged (restores the current rate).
    /// On a pty (a virtual device) only the rates with a classic termios code: a virtual device
    /// reads the line with `cfgetospeed`, which knows no others.
    pub fn supported_bauds(&mut self) -> Vec<u32> {
        let current = self.baud;
        let mut ok = Vec::new();
        for &bps in &COMM_RATES {
            if self.is_pty && classic_rate(bps).is_none() {
                continue;
            }
            if self.set_baud(bps).is_ok() && self.port.baud_rate().ok() == Some(bps) {
                ok.push(bps);
            }
        }
        if self.set_baud(current).is_err() {
            tracing::warn!("cannot restore {current} baud on {}", self.path.display());
        }
        ok
    }
}

/// The classic termios code of a rate, if it has one (on a pty, where a client such as the virtual
/// device reads the line with `cfgetospeed`, only these rates are visible).
pub(crate) fn classic_rate(bps: u32) -> Option<nix::sys::termios::BaudRate> {
    use nix::sys::termios::BaudRate as B;
    Some(match bps {
        9600 => B::B9600,
        19_200 => B::B19200,
        38_400 => B::B38400,
        57_600 => B::B57600,
        115_200 => B::B115200,
        230_400 => B::B230400,
        460_800 => B::B460800,
        921_600 => B::B921600,
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::pty::Pty;

    /// Finding 8 of the reliability issue: a second opener of the device gets nothing (the flock
    /// holds even for root, whom `TIOCEXCL` lets through), and the lock ends with the port.
    #[test]
    fn the_device_port_is_exclusive() {
        let pty = Pty::open().expect("pty");
        let first = DevicePort::open(pty.slave_path(), 9600).expect("first open");
        let second = DevicePort::open(pty.slave_path(), 9600);
        assert!(second.is_err(), "a second process could share the device");
        drop(first);
        DevicePort::open(pty.slave_path(), 9600).expect("open after the first closed");
    }
}
