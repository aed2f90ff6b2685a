//! What a recorder does with a device beyond single requests (ndi-protocol.md §3): probe at 9600
//! (and at the other COMM rates, then with a break, when a previous session left the device
//! elsewhere), `INIT`, the `COMM` switch with the 100 ms wait after `OKAY`, the `PHSR 02` /
//! `PINIT` loop (which also brings up the second handle of a dual-5DOF port), `PHRQ` + `PVWR` for
//! passive tools with their tool definition files, `PHSR 03` / `PENA`, `TSTART`, `BX` polling,
//! `TSTOP`, and `COMM 00000` when it closes, so that the next session finds the device at 9600.

use std::time::{Duration, Instant};

use super::requests::{
    Bx, Comm, Init, Pdis, Pena, Phf, Phrq, Phsr, Pinit, Priority, Pvwr, Tstart, Tstop,
};
use super::{Client, ClientError, DEFAULT_BAUD, Result, Timed, Transport};
use crate::codec::bx::BxReply;
use crate::{Baud, CommSettings, ReplyEvent, ReplyFramer, ReplyKind};

/// Length of the serial break that resets a device.
pub const BREAK_LENGTH: Duration = Duration::from_millis(300);

/// The wait after a `COMM`'s `OKAY` before the port follows (GUIDE4 COMM note 3).
pub const COMM_SETTLE: Duration = Duration::from_millis(100);

/// Largest tool definition file `PVWR` can address.
pub const MAX_ROM_LEN: usize = 0x1_0000;

impl<T: Transport> Client<T> {
    /// Finds the device and initialises it: `INIT` at 9600; failing that at the other COMM rates
    /// (a previous client may have left it there); failing that a break and `RESETBE6F`. A device
    /// left tracking is stopped first. Then switches to [`ClientOptions::baud`](super::ClientOptions::baud).
    pub fn connect(&mut self) -> Result<()> {
        let mut rates = vec![DEFAULT_BAUD];
        if self.options.baud != DEFAULT_BAUD {
            rates.push(self.options.baud);
        }
        for r in [115_200, 230_400, 57_600, 38_400, 19_200, 921_600] {
            if !rates.contains(&r) {
                rates.push(r);
            }
        }
        let mut found = false;
        for rate in rates {
            if self.set_port_baud(rate).is_err() {
                continue;
            }
            if self.init_once(self.options.probe_timeout).is_ok() {
                found = true;
                break;
            }
        }
        if !found {
            self.reset_with_break()?;
            self.init_once(self.options.timeout)?;
        }
        if self.options.baud != self.baud {
            self.set_baud(self.options.baud)?;
        }
        Ok(())
    }

    /// One `INIT`; a device left tracking (`ERROR0C`) gets `TSTOP` and a second `INIT`.
    fn init_once(&mut self, timeout: Duration) -> Result<()> {
        match self.send_timed(&Init, timeout) {
            Ok(_) => Ok(()),
            Err(e) if e.device_code() == Some(0x0C) => {
                self.send(&Tstop)?;
                self.send(&Init).map(drop)
            }
            Err(e) => Err(e),
        }
    }

    /// A serial break (everything pending discarded first), then waits for `RESETBE6F` at 9600.
    pub fn reset_with_break(&mut self) -> Result<()> {
        self.set_port_baud(DEFAULT_BAUD)?;
        self.transport
            .send_break(BREAK_LENGTH)
            .map_err(|source| ClientError::Io {
                command: "a serial break".into(),
                source,
            })?;
        self.framer = ReplyFramer::new();
        let deadline = Instant::now() + self.options.reset_timeout;
        while Instant::now() < deadline {
            let wait = deadline
                .saturating_duration_since(Instant::now())
                .min(Duration::from_millis(200));
            match self.transport.read(&mut self.buf, wait) {
                Ok(n) if n > 0 => {
                    self.framer.push(self.buf.get(..n).unwrap_or_default());
                    loop {
                        match self.framer.next_event() {
                            ReplyEvent::NeedMore => break,
                            ReplyEvent::Complete {
                                kind: ReplyKind::Reset,
                                ..
                            } => {
                                self.tracking = false;
                                return Ok(());
                            }
                            _ => {}
                        }
                    }
                }
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                // A port that goes away while the device restarts may come back.
                Err(_) => self.transport.sleep(Duration::from_millis(20)),
            }
        }
        Err(ClientError::NoDevice)
    }

    /// `COMM` to `bps` (8N1, no handshake), then, [`COMM_SETTLE`] after `OKAY`, the port follows.
    pub fn set_baud(&mut self, bps: u32) -> Result<()> {
        let Some(baud) = Baud::from_bits_per_second(bps) else {
            return Err(ClientError::BadRequest {
                command: "COMM".into(),
                problem: format!("{bps} baud is not a rate of the COMM command"),
            });
        };
        let settings = CommSettings {
            baud,
            ..CommSettings::default()
        };
        self.send(&Comm(settings))?;
        self.transport.sleep(COMM_SETTLE);
        self.set_port_baud(bps)
    }

    /// Initialises every wired tool: `PHSR 02` then `PINIT` of each handle it lists, repeated
    /// until it lists none (each round may assign new handles, e.g. the second channel of a
    /// dual-5DOF port, which comes initialised). Returns the handles initialised here.
    pub fn init_wired_tools(&mut self) -> Result<Vec<u8>> {
        const ROUNDS: usize = 32;
        let mut done = Vec::new();
        for _ in 0..ROUNDS {
            let pending = self.send(&Phsr(2))?;
            let fresh: Vec<u8> = pending
                .0
                .iter()
                .map(|e| e.handle)
                .filter(|h| !done.contains(h))
                .collect();
            if fresh.is_empty() {
                return Ok(done);
            }
            for h in fresh {
                self.send(&Pinit(h))?;
                done.push(h);
            }
        }
        Err(ClientError::EndlessHandles { rounds: ROUNDS })
    }

    /// Frees (`PHF`) the handles `PHSR <option>` lists: option 1 the stale ones (their tool went
    /// away), option 0 every handle (a clean slate before loading passive tools again: a previous
    /// session's `PHRQ` handles stay allocated). Wired tools get theirs back from the next `PHSR`.
    /// Returns the handles freed.
    pub fn free_handles(&mut self, option: u8) -> Result<Vec<u8>> {
        let mut freed = Vec::new();
        for e in self.send(&Phsr(option))?.0 {
            self.send(&Phf(e.handle))?;
            freed.push(e.handle);
        }
        Ok(freed)
    }

    /// Loads a passive (wireless) tool: `PHRQ` for a new handle, its tool definition file with
    /// `PVWR` in 64-byte blocks (the last one padded with zeros), then `PINIT`. Returns the
    /// handle the device assigned.
    pub fn load_passive_tool(&mut self, rom: &[u8]) -> Result<u8> {
        if rom.is_empty() || rom.len() > MAX_ROM_LEN {
            return Err(ClientError::BadRequest {
                command: "PVWR".into(),
                problem: format!(
                    "the tool definition file has {} bytes (1 to {MAX_ROM_LEN})",
                    rom.len()
                ),
            });
        }
        let handle = self.send(&Phrq)?;
        for (address, chunk) in (0u16..).step_by(64).zip(rom.chunks(64)) {
            let mut data = [0u8; 64];
            for (slot, b) in data.iter_mut().zip(chunk) {
                *slot = *b;
            }
            self.send(&Pvwr {
                handle,
                address,
                data,
            })?;
        }
        self.send(&Pinit(handle))?;
        Ok(handle)
    }

    /// Enables, with dynamic priority, the initialised handles (`PHSR 03`) that `select` accepts,
    /// and disables (`PDIS`) handles a previous session left enabled that it does not accept.
    /// Returns the handles enabled now (`PHSR 04`).
    pub fn enable_tools(&mut self, mut select: impl FnMut(u8) -> bool) -> Result<Vec<u8>> {
        for e in self.send(&Phsr(3))?.0 {
            if select(e.handle) {
                self.send(&Pena {
                    handle: e.handle,
                    priority: Priority::Dynamic,
                })?;
            }
        }
        let mut enabled = Vec::new();
        for e in self.send(&Phsr(4))?.0 {
            if select(e.handle) {
                enabled.push(e.handle);
            } else {
                self.send(&Pdis(e.handle))?;
            }
        }
        Ok(enabled)
    }

    /// `TSTART`.
    pub fn start_tracking(&mut self) -> Result<()> {
        self.send(&Tstart(None))?;
        self.tracking = true;
        Ok(())
    }

    /// `TSTOP`.
    pub fn stop_tracking(&mut self) -> Result<()> {
        self.send(&Tstop)?;
        self.tracking = false;
        Ok(())
    }

    /// One `BX` with the configured reply option, decoded, with the time its last byte arrived.
    pub fn bx(&mut self) -> Result<Timed<BxReply>> {
        let timeout = self.options.timeout;
        self.send_timed(&Bx(self.options.reply_option), timeout)
    }

    /// Stops tracking and returns the device to 9600 (`COMM 00000`). Runs once; dropping the
    /// client later sends nothing more.
    pub fn close(&mut self) -> Result<()> {
        if self.closed {
            return Ok(());
        }
        self.closed = true;
        self.options.timeout = self.options.timeout.min(Duration::from_secs(2));
        let mut first_error = None;
        if self.tracking
            && let Err(e) = self.stop_tracking()
        {
            first_error.get_or_insert(e);
        }
        if self.baud != DEFAULT_BAUD {
            match self.send(&Comm(CommSettings::default())) {
                Ok(_) => {
                    self.transport.sleep(COMM_SETTLE);
                    let _ = self.set_port_baud(DEFAULT_BAUD);
                }
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        match first_error {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}
