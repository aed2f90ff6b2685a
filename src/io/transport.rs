//! The serial port (a real `/dev/ttyUSB*`, or a pty slave such as `emcal sim`'s link) as the
//! [`Transport`] of emcal-ndi's typed client: `record` and the proxy's start-up probing talk to a
//! device through it.

use std::io;
use std::os::fd::AsFd as _;
use std::time::Duration;

use emcal_ndi::client::Transport;
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};

use crate::io::serial::{DevicePort, DeviceRead};

impl Transport for DevicePort {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        DevicePort::write_all(self, bytes)
    }

    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        {
            let ms = u16::try_from(timeout.as_millis()).unwrap_or(u16::MAX);
            let mut fds = [PollFd::new(self.fd(), PollFlags::POLLIN)];
            match poll(&mut fds, PollTimeout::from(ms)) {
                Ok(_) | Err(nix::errno::Errno::EINTR) => {}
                Err(e) => return Err(io::Error::from(e)),
            }
        }
        match DevicePort::read(self, buf)? {
            DeviceRead::Data(n) => Ok(n),
            DeviceRead::Empty => Ok(0),
            DeviceRead::Gone => Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "the port went away",
            )),
        }
    }

    fn set_baud(&mut self, bps: u32) -> io::Result<()> {
        DevicePort::set_baud(self, bps)
    }

    fn send_break(&mut self, length: Duration) -> io::Result<()> {
        use nix::sys::termios::{FlushArg, tcflush};
        // Pending bytes in either direction would be taken for the device's answer.
        tcflush(self.fd().as_fd(), FlushArg::TCIOFLUSH).map_err(io::Error::from)?;
        if length != crate::io::serial::BREAK_LENGTH {
            tracing::debug!(
                "a break of {length:?} asked; the port sends {:?}",
                crate::io::serial::BREAK_LENGTH
            );
        }
        DevicePort::send_break(self)
    }

    fn clear_input(&mut self) -> io::Result<()> {
        use nix::sys::termios::{FlushArg, tcflush};
        tcflush(self.fd().as_fd(), FlushArg::TCIFLUSH).map_err(io::Error::from)
    }
}
