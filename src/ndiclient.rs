//! A small blocking client of the NDI Combined API (Aurora, and Polaris-type optical trackers)
//! over a serial port opened with the `serialport` crate: a real `/dev/ttyUSB*`, a pty path such as
//! `emcal sim`'s links, or `emcal proxy`'s client link.
//!
//! It speaks what a recorder needs (ndi-protocol.md §3): probe at 9600 (and at the other COMM
//! rates, then with a break, when a previous session left the device elsewhere), `INIT`, the `COMM`
//! switch with the 100 ms wait after `OKAY`, `VER 0` (the serial number), the `PHSR 02` / `PINIT`
//! loop (which also brings up the second handle of a dual-5DOF port), `PHRQ` + `PVWR` for passive
//! tools with their tool definition files, `PHSR 03` / `PENA`, `TSTART`, `BX` polling, `TSTOP`, and
//! `COMM 00000` when it closes, so that the next session finds the device at 9600. Framing and
//! decoding are emcal-ndi's; every wait has a deadline and every failure names the command.

use std::io::{Read, Write};
use std::os::fd::{AsRawFd, BorrowedFd};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail};
use emcal_ndi::codec::Reply as _;
use emcal_ndi::codec::bx::BxReply;
use emcal_ndi::codec::phsr::Phsr;
use emcal_ndi::codec::ver::Ver;
use emcal_ndi::{
    Baud, CommSettings, ReplyEvent, ReplyExpectation, ReplyFramer, ReplyKind, encode_command,
};
use serialport::{ClearBuffer, DataBits, FlowControl, Parity, SerialPort, StopBits, TTYPort};

/// The rate every NDI device talks at after power-up or a reset.
pub const DEFAULT_BAUD: u32 = 9600;

/// How the client talks to a device.
#[derive(Debug, Clone, PartialEq)]
pub struct ClientOptions {
    /// The rate to switch to with `COMM` after `INIT` (9600: stay).
    pub baud: u32,
    /// How long an ordinary reply may take (GUIDE4 §2.5: commands answer within 10 s; `PINIT`,
    /// `TSTART` up to 5 s).
    pub timeout: Duration,
    /// How long the probe `INIT` at each rate waits for `OKAY`.
    pub probe_timeout: Duration,
    /// How long to wait for `RESETBE6F` after a break (a reset may take 12 s).
    pub reset_timeout: Duration,
    /// BX reply option (0x0801: transforms, also out of volume).
    pub reply_option: u16,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            baud: 115_200,
            timeout: Duration::from_secs(10),
            probe_timeout: Duration::from_millis(400),
            reset_timeout: Duration::from_secs(15),
            reply_option: 0x0801,
        }
    }
}

impl ClientOptions {
    /// Sets [`ClientOptions::baud`].
    pub fn with_baud(mut self, baud: u32) -> Self {
        self.baud = baud;
        self
    }
}

/// A device's `ERROR<xx>` reply to a command (kept as a type so callers can react to a code).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceError {
    /// The command, as sent (without CRC and CR).
    pub command: String,
    /// The device's error code.
    pub code: u8,
}

impl std::fmt::Display for DeviceError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the device answered `{}` with ERROR{:02X} ({})",
            self.command,
            self.code,
            error_text(self.code)
        )
    }
}

impl std::error::Error for DeviceError {}

/// No reply (or no complete one) within the deadline.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplyTimeout {
    /// The command, as sent.
    pub command: String,
    /// How long it waited.
    pub waited: Duration,
    /// Bytes that did arrive.
    pub received: usize,
}

impl std::fmt::Display for ReplyTimeout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "no reply to `{}` within {:.1} s ({} bytes received)",
            self.command,
            self.waited.as_secs_f64(),
            self.received
        )
    }
}

impl std::error::Error for ReplyTimeout {}

/// Names of the device error codes (ndi-protocol.md §5, GUIDE4 table 4-1).
pub fn error_text(code: u8) -> &'static str {
    match code {
        0x01 => "invalid command",
        0x02 => "command too long",
        0x03 => "command too short",
        0x04 => "invalid CRC",
        0x05 => "command timed out",
        0x06 => "bad COMM settings",
        0x07 => "wrong number of parameters",
        0x08 => "invalid port handle",
        0x09 => "invalid mode or priority",
        0x0C => "invalid in the current mode",
        0x0D => "no tool on that handle",
        0x0E => "handle not initialised",
        0x0F => "handle not enabled",
        0x10 => "system not initialised",
        0x11 => "unable to stop tracking",
        0x12 => "unable to start tracking",
        0x13 => "unable to initialise the handle (tool definition missing?)",
        0x14 => "invalid field generator characterisation",
        0x15 => "unable to initialise the system",
        0x23 => "parameter out of range",
        0x2B => "handle not allocated",
        0x2C => "handle became unoccupied",
        0x2D => "all handles allocated",
        _ => "see the NDI API guide",
    }
}

/// One BX reply as it arrived.
#[derive(Debug, Clone, PartialEq)]
pub struct BxFrame {
    /// Host wall-clock ns (Unix epoch) when its last byte arrived.
    pub log_time: u64,
    /// The decoded reply.
    pub reply: BxReply,
}

/// Wall-clock ns since the Unix epoch.
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// A connection to one NDI device. Dropping it stops tracking and returns the device to 9600
/// (best effort), as [`NdiClient::close`] does.
pub struct NdiClient {
    port: TTYPort,
    path: PathBuf,
    options: ClientOptions,
    framer: ReplyFramer,
    buf: Vec<u8>,
    baud: u32,
    tracking: bool,
    closed: bool,
}

impl std::fmt::Debug for NdiClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NdiClient")
            .field("path", &self.path)
            .field("baud", &self.baud)
            .field("tracking", &self.tracking)
            .finish_non_exhaustive()
    }
}

impl NdiClient {
    /// Opens the port at 9600 8N1, no handshake, raw. Sends nothing.
    pub fn open(path: &Path, options: ClientOptions) -> anyhow::Result<NdiClient> {
        let name = path.to_string_lossy().into_owned();
        let port = serialport::new(name, DEFAULT_BAUD)
            .data_bits(DataBits::Eight)
            .parity(Parity::None)
            .stop_bits(StopBits::One)
            .flow_control(FlowControl::None)
            .timeout(Duration::from_millis(100))
            .open_native()
            .with_context(|| format!("cannot open {}", path.display()))?;
        let mut client = NdiClient {
            port,
            path: path.to_path_buf(),
            options,
            framer: ReplyFramer::new(),
            buf: vec![0u8; 4096],
            baud: DEFAULT_BAUD,
            tracking: false,
            closed: false,
        };
        client
            .set_port_baud(DEFAULT_BAUD)
            .with_context(|| format!("cannot set 9600 baud on {}", path.display()))?;
        Ok(client)
    }

    /// The rate the link runs at now.
    pub fn baud(&self) -> u32 {
        self.baud
    }

    fn set_port_baud(&mut self, bps: u32) -> anyhow::Result<()> {
        match crate::io::serial::classic_rate(bps) {
            Some(rate) => {
                use nix::sys::termios::{SetArg, cfsetspeed, tcgetattr, tcsetattr};
                // SAFETY: the fd belongs to `self.port`, which outlives this borrow.
                let fd = unsafe { BorrowedFd::borrow_raw(self.port.as_raw_fd()) };
                let mut tio = tcgetattr(fd)?;
                cfsetspeed(&mut tio, rate)?;
                tcsetattr(fd, SetArg::TCSADRAIN, &tio)?;
            }
            None => self.port.set_baud_rate(bps)?,
        }
        self.baud = bps;
        Ok(())
    }

    /// Sends one command (colon form with CRC) and reads its complete reply: the reply bytes and
    /// the host time (ns) its last byte arrived. `ERROR<xx>` becomes a [`DeviceError`], silence a
    /// [`ReplyTimeout`]; a bad CRC or an unexpected reset is an error too.
    pub fn command(
        &mut self,
        name: &str,
        params: &str,
        timeout: Duration,
    ) -> anyhow::Result<(Vec<u8>, u64)> {
        let expectation = if matches!(name, "BX" | "BX2" | "GETLOG" | "VGET") {
            ReplyExpectation::Binary
        } else {
            ReplyExpectation::Ascii
        };
        let text = if params.is_empty() {
            name.to_owned()
        } else {
            format!("{name} {params}")
        };
        let bytes = encode_command(name, params, true);
        // Stale input (a late reply, a spurious reset) would be taken for this reply.
        let _ = self.port.clear(ClearBuffer::Input);
        self.framer = ReplyFramer::new();
        self.framer.expect(expectation);
        self.port
            .write_all(&bytes)
            .with_context(|| format!("writing `{text}` to {}", self.path.display()))?;
        let start = Instant::now();
        let deadline = start + timeout;
        let mut received = 0usize;
        loop {
            loop {
                match self.framer.next_event() {
                    ReplyEvent::NeedMore => break,
                    ReplyEvent::Unframed(n) => {
                        tracing::debug!("{}: {n} unexpected bytes ignored", self.path.display());
                    }
                    ReplyEvent::Invalid(problem) => {
                        bail!("the reply to `{text}` cannot be framed: {problem:?}")
                    }
                    ReplyEvent::Complete { kind, crc_ok, .. } => {
                        let t = now_ns();
                        let frame = self.framer.frame().to_vec();
                        if kind == ReplyKind::Reset {
                            self.tracking = false;
                            self.baud_after_reset();
                            bail!("the device reset itself while answering `{text}`");
                        }
                        if !crc_ok {
                            bail!(
                                "the reply to `{text}` has a bad CRC: {}",
                                String::from_utf8_lossy(&frame).escape_debug()
                            );
                        }
                        if kind == ReplyKind::Ascii && frame.starts_with(b"ERROR") {
                            let code = std::str::from_utf8(frame.get(5..7).unwrap_or_default())
                                .ok()
                                .and_then(|s| u8::from_str_radix(s, 16).ok())
                                .unwrap_or(0);
                            return Err(DeviceError {
                                command: text,
                                code,
                            }
                            .into());
                        }
                        return Ok((frame, t));
                    }
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(ReplyTimeout {
                    command: text,
                    waited: now - start,
                    received,
                }
                .into());
            }
            let _ = self
                .port
                .set_timeout((deadline - now).min(Duration::from_millis(200)));
            match self.port.read(&mut self.buf) {
                Ok(0) => bail!("{} closed while waiting for `{text}`", self.path.display()),
                Ok(n) => {
                    received += n;
                    let chunk = self.buf.get(..n).unwrap_or_default();
                    self.framer.push(chunk);
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(anyhow::Error::from(e).context(format!(
                        "reading the reply to `{text}` from {}",
                        self.path.display()
                    )));
                }
            }
        }
    }

    /// An ASCII command whose reply must be `OKAY` (a `WARNING` is accepted and logged).
    pub fn okay(&mut self, name: &str, params: &str) -> anyhow::Result<()> {
        let (reply, _) = self.command(name, params, self.options.timeout)?;
        if reply.starts_with(b"OKAY") {
            return Ok(());
        }
        if reply.starts_with(b"WARNING") {
            tracing::warn!(
                "{}: `{name} {params}` answered {}",
                self.path.display(),
                String::from_utf8_lossy(&reply).trim_end()
            );
            return Ok(());
        }
        bail!(
            "`{name} {params}` expected OKAY, got {}",
            String::from_utf8_lossy(&reply).escape_debug()
        )
    }

    fn baud_after_reset(&mut self) {
        if self.baud != DEFAULT_BAUD {
            let _ = self.set_port_baud(DEFAULT_BAUD);
        }
    }

    /// Finds the device and initialises it: `INIT` at 9600; failing that at the other COMM rates
    /// (a previous client may have left it there); failing that a break and `RESETBE6F`. A device
    /// left tracking is stopped first. Then switches to [`ClientOptions::baud`].
    pub fn connect(&mut self) -> anyhow::Result<()> {
        let mut found = false;
        let mut rates = vec![DEFAULT_BAUD];
        if self.options.baud != DEFAULT_BAUD {
            rates.push(self.options.baud);
        }
        for r in [115_200, 230_400, 57_600, 38_400, 19_200, 921_600] {
            if !rates.contains(&r) {
                rates.push(r);
            }
        }
        for rate in rates {
            if self.set_port_baud(rate).is_err() {
                continue;
            }
            match self.init_once(self.options.probe_timeout) {
                Ok(()) => {
                    found = true;
                    break;
                }
                Err(e) => tracing::debug!("{}: INIT at {rate}: {e:#}", self.path.display()),
            }
        }
        if !found {
            tracing::info!(
                "{}: no answer at any rate; sending a break",
                self.path.display()
            );
            self.reset_with_break()?;
            self.init_once(self.options.timeout)
                .with_context(|| format!("INIT after the reset of {}", self.path.display()))?;
        }
        if self.options.baud != self.baud {
            self.set_baud(self.options.baud)?;
        }
        Ok(())
    }

    /// One `INIT`; a device left tracking (`ERROR0C`) gets `TSTOP` and a second `INIT`.
    fn init_once(&mut self, timeout: Duration) -> anyhow::Result<()> {
        match self.command("INIT", "", timeout) {
            Ok((reply, _)) if reply.starts_with(b"OKAY") || reply.starts_with(b"WARNING") => Ok(()),
            Ok((reply, _)) => bail!(
                "INIT answered {}",
                String::from_utf8_lossy(&reply).escape_debug()
            ),
            Err(e)
                if e.downcast_ref::<DeviceError>()
                    .is_some_and(|d| d.code == 0x0C) =>
            {
                self.okay("TSTOP", "")?;
                self.okay("INIT", "")
            }
            Err(e) => Err(e),
        }
    }

    /// A serial break (a full flush first, then silence, which is how a break shows on a pty), then
    /// waits for `RESETBE6F` at 9600.
    pub fn reset_with_break(&mut self) -> anyhow::Result<()> {
        self.set_port_baud(DEFAULT_BAUD)?;
        let _ = self.port.clear(ClearBuffer::All);
        self.port
            .set_break()
            .with_context(|| format!("cannot send a break on {}", self.path.display()))?;
        std::thread::sleep(Duration::from_millis(300));
        self.port.clear_break()?;
        self.framer = ReplyFramer::new();
        let deadline = Instant::now() + self.options.reset_timeout;
        while Instant::now() < deadline {
            let _ = self.port.set_timeout(Duration::from_millis(200));
            match self.port.read(&mut self.buf) {
                Ok(n) if n > 0 => {
                    let chunk = self.buf.get(..n).unwrap_or_default();
                    self.framer.push(chunk);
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
                _ => {}
            }
        }
        bail!(
            "{} did not answer INIT at any rate, nor reset after a break",
            self.path.display()
        )
    }

    /// `COMM` to `bps` (8N1, no handshake), then, 100 ms after `OKAY` (GUIDE4 COMM note 3), the
    /// port follows.
    pub fn set_baud(&mut self, bps: u32) -> anyhow::Result<()> {
        let baud = Baud::from_bits_per_second(bps)
            .with_context(|| format!("{bps} baud is not a rate of the COMM command"))?;
        let settings = CommSettings {
            baud,
            ..CommSettings::default()
        };
        self.okay("COMM", &settings.to_params())?;
        std::thread::sleep(Duration::from_millis(100));
        self.set_port_baud(bps)
            .with_context(|| format!("cannot set {bps} baud on {}", self.path.display()))
    }

    /// `VER <n>`: the version text.
    pub fn ver(&mut self, n: u8) -> anyhow::Result<Ver> {
        let (reply, _) = self.command("VER", &n.to_string(), self.options.timeout)?;
        Ver::decode(&reply).with_context(|| format!("decoding the reply to VER {n}"))
    }

    /// `PHSR <opt>`.
    pub fn phsr(&mut self, option: u8) -> anyhow::Result<Phsr> {
        let (reply, _) = self.command("PHSR", &format!("{option:02X}"), self.options.timeout)?;
        Phsr::decode(&reply).with_context(|| format!("decoding the reply to PHSR {option:02X}"))
    }

    /// Initialises every wired tool: `PHSR 02` then `PINIT` of each handle it lists, repeated
    /// until it lists none (each round may assign new handles, e.g. the second channel of a
    /// dual-5DOF port, which comes initialised). Returns the handles initialised here.
    pub fn init_wired_tools(&mut self) -> anyhow::Result<Vec<u8>> {
        let mut done = Vec::new();
        for _ in 0..32 {
            let pending = self.phsr(2)?;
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
                self.okay("PINIT", &format!("{h:02X}"))
                    .with_context(|| format!("initialising port handle {h:02X}"))?;
                done.push(h);
            }
        }
        bail!("PHSR 02 kept listing new handles after 32 rounds")
    }

    /// Frees (`PHF`) the handles `PHSR <option>` lists: option 1 the stale ones (their tool went
    /// away), option 0 every handle (a clean slate before loading passive tools again: a previous
    /// session's `PHRQ` handles stay allocated). Wired tools get theirs back from the next `PHSR`.
    /// Returns the handles freed.
    pub fn free_handles(&mut self, option: u8) -> anyhow::Result<Vec<u8>> {
        let mut freed = Vec::new();
        for e in self.phsr(option)?.0 {
            self.okay("PHF", &format!("{:02X}", e.handle))
                .with_context(|| format!("freeing port handle {:02X}", e.handle))?;
            freed.push(e.handle);
        }
        Ok(freed)
    }

    /// Loads a passive (wireless) tool: `PHRQ` for a new handle, its tool definition file with
    /// `PVWR` in 64-byte chunks (hex, the last one padded with zeros), then `PINIT`. Returns the
    /// handle the device assigned.
    pub fn load_passive_tool(&mut self, rom: &[u8]) -> anyhow::Result<u8> {
        if rom.is_empty() {
            bail!("the tool definition file is empty");
        }
        if rom.len() > 0x1_0000 {
            bail!(
                "the tool definition file has {} bytes (at most 65536)",
                rom.len()
            );
        }
        // Any hardware device, system type, port; tool type 1 (passive); dummy part.
        let (reply, _) = self.command("PHRQ", "*********1****", self.options.timeout)?;
        let text = emcal_ndi::codec::ascii_text(&reply).context("decoding the reply to PHRQ")?;
        let handle = std::str::from_utf8(text)
            .ok()
            .filter(|s| s.len() == 2)
            .and_then(|s| u8::from_str_radix(s, 16).ok())
            .with_context(|| {
                format!(
                    "PHRQ answered {}, not a port handle",
                    String::from_utf8_lossy(text).escape_debug()
                )
            })?;
        for (i, chunk) in rom.chunks(64).enumerate() {
            let mut data = String::with_capacity(128);
            for k in 0..64 {
                data.push_str(&format!("{:02X}", chunk.get(k).copied().unwrap_or(0)));
            }
            let address = i * 64;
            self.okay("PVWR", &format!("{handle:02X}{address:04X}{data}"))
                .with_context(|| {
                    format!("writing the tool definition to handle {handle:02X} at {address:04X}")
                })?;
        }
        self.okay("PINIT", &format!("{handle:02X}"))
            .with_context(|| format!("initialising passive tool handle {handle:02X}"))?;
        Ok(handle)
    }

    /// Enables, with dynamic priority, the initialised handles (`PHSR 03`) that `select` accepts,
    /// and disables (`PDIS`) handles a previous session left enabled that it does not accept.
    /// Returns the handles enabled now (`PHSR 04`).
    pub fn enable_tools(&mut self, mut select: impl FnMut(u8) -> bool) -> anyhow::Result<Vec<u8>> {
        let ready = self.phsr(3)?;
        for e in ready.0 {
            if !select(e.handle) {
                continue;
            }
            self.okay("PENA", &format!("{:02X}D", e.handle))
                .with_context(|| format!("enabling port handle {:02X}", e.handle))?;
        }
        let mut enabled = Vec::new();
        for e in self.phsr(4)?.0 {
            if select(e.handle) {
                enabled.push(e.handle);
            } else {
                self.okay("PDIS", &format!("{:02X}", e.handle))
                    .with_context(|| format!("disabling port handle {:02X}", e.handle))?;
            }
        }
        Ok(enabled)
    }

    /// `TSTART`.
    pub fn start_tracking(&mut self) -> anyhow::Result<()> {
        self.okay("TSTART", "")?;
        self.tracking = true;
        Ok(())
    }

    /// `TSTOP`.
    pub fn stop_tracking(&mut self) -> anyhow::Result<()> {
        self.okay("TSTOP", "")?;
        self.tracking = false;
        Ok(())
    }

    /// One `BX` with the configured reply option, decoded.
    pub fn bx(&mut self) -> anyhow::Result<BxFrame> {
        let option = format!("{:04X}", self.options.reply_option);
        let (reply, log_time) = self.command("BX", &option, self.options.timeout)?;
        let reply = BxReply::decode(&reply).context("decoding a BX reply")?;
        Ok(BxFrame { log_time, reply })
    }

    /// Stops tracking and returns the device to 9600 (`COMM 00000`), then closes the port.
    pub fn close(mut self) -> anyhow::Result<()> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> anyhow::Result<()> {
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
            match self.okay("COMM", &CommSettings::default().to_params()) {
                Ok(()) => {
                    std::thread::sleep(Duration::from_millis(100));
                    let _ = self.set_port_baud(DEFAULT_BAUD);
                }
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        let _ = self.port.flush();
        match first_error {
            Some(e) => Err(e.context(format!("closing {}", self.path.display()))),
            None => Ok(()),
        }
    }
}

impl Drop for NdiClient {
    fn drop(&mut self) {
        if let Err(e) = self.shutdown() {
            tracing::debug!("{e:#}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classic_rates_cover_the_usual_comm_rates() {
        for bps in [9600, 19_200, 38_400, 57_600, 115_200, 230_400, 921_600] {
            assert!(crate::io::serial::classic_rate(bps).is_some(), "{bps}");
            assert!(Baud::from_bits_per_second(bps).is_some(), "{bps}");
        }
        assert!(crate::io::serial::classic_rate(14_400).is_none());
    }

    #[test]
    fn device_errors_name_the_command_and_code() {
        let e = DeviceError {
            command: "PINIT 0A".into(),
            code: 0x13,
        };
        let text = e.to_string();
        assert!(
            text.contains("PINIT 0A") && text.contains("ERROR13"),
            "{text}"
        );
        assert!(text.contains("tool definition"), "{text}");
    }

    #[test]
    fn comm_default_is_9600_8n1() {
        assert_eq!(CommSettings::default().to_params(), "00000");
        let fast = CommSettings {
            baud: Baud::from_bits_per_second(115_200).expect("rate"),
            ..CommSettings::default()
        };
        assert_eq!(fast.to_params(), "50000");
    }
}
