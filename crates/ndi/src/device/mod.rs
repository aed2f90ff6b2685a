//! A virtual NDI tracker: an Aurora (or a Polaris-like optical reference) as a sans-IO state
//! machine driven by the caller's clock.
//!
//! The transport (a pseudo-terminal, a test) feeds the bytes the client sent with
//! [`VirtualDevice::on_command_bytes`] together with the current instant, and gets an [`Output`]:
//! the reply bytes to write, [`Effect`]s to carry out (line setting changes, resets, beeps) and
//! [`SentFrame`] records of every pose a BX/TX reply carried (for `--truth-log`). A serial break
//! is [`VirtualDevice::on_break`], power-up [`VirtualDevice::on_power_up`]. Nothing here sleeps,
//! reads a clock or touches a port; every reply byte is produced by this crate's codecs.
//!
//! Poses come from a [`ToolSource`], asked once per (sensor, frame).
//!
//! ```
//! use std::time::Duration;
//! use emcal_ndi::device::{DeviceConfig, StaticSource, VirtualDevice};
//!
//! let mut aurora = VirtualDevice::new(DeviceConfig::default(), StaticSource).unwrap();
//! let t = Duration::from_millis;
//! assert_eq!(aurora.on_power_up(t(0)).reply, b"RESETBE6F\r");
//! assert_eq!(aurora.on_command_bytes(b"INIT:E3A5\r", t(10)).reply, b"OKAYA896\r");
//! assert_eq!(aurora.on_command_bytes(b"PHSR:02E17E\r", t(20)).reply, b"010A001C1B5\r");
//! for c in [&b"PINIT 0A\r"[..], b"PENA 0AD\r", b"TSTART \r"] {
//!     assert_eq!(aurora.on_command_bytes(c, t(30)).reply, b"OKAYA896\r");
//! }
//! // 40 Hz: one second after power-up the latest frame is number 40.
//! let out = aurora.on_command_bytes(b"BX:080100EC\r", t(1000));
//! assert_eq!(&out.reply[..2], &[0xC4, 0xA5]);
//! assert_eq!((out.sent[0].handle, out.sent[0].frame), (0x0A, 40));
//! ```
//!
//! # Line settings
//! The device keeps its own [`CommSettings`] (9600 8N1 after reset; `COMM` changes them right
//! after its `OKAY`). The transport may tell the device what the client's port is set to with
//! [`VirtualDevice::set_client_line`]; while the two differ (baud, data bits, parity or stop bits)
//! the device sees only garbage: every incoming byte is discarded, nothing is answered and any
//! partial command is dropped. This is what makes a second scikit-surgery session (which finds the
//! device still at 115200 while it probes at 9600) go through the break/reset path. With
//! `set_client_line(None)` (the default) the line is assumed to match.
//!
//! # Frames
//! The frame counter counts from power-up at the frame rate (40 Hz Aurora, 60 Hz Polaris-like,
//! about 66.7 Hz after `TSTART 40`), is reset to 0 by `TSTART 80` and by a reset, and frame `k`
//! is the instant `epoch + k·period`. A BX/TX in tracking mode reports the latest frame whose
//! instant is not after `now` (in [`Pacing::Unpaced`] mode: exactly one frame more than the
//! previous BX/TX). All handles of a reply carry the same frame number.
//!
//! # Error codes chosen where the notes leave a choice
//! - `GETINFO` is unknown to the Aurora firmware this device plays: `ERROR01`.
//! - `PHRQ` on an Aurora: `ERROR01` (a Polaris-only command). `PVWR` (virtual SROM upload) is
//!   accepted on both kinds: PLUS sends it to wired Aurora tools configured with a ROM file.
//! - Leading spaces before a command name are skipped (PLUS sends `" VER 0"` between `PVWR`
//!   blocks as a keep-alive).
//! - A colon-form command with a wrong or missing CRC: `ERROR04`; overlong input: `ERROR02`.
//! - Malformed or missing parameters: `ERROR07`; a numeric parameter outside its set
//!   (`VER 3`, `PHSR 07`, `BEEP 0`, BX/TX reply options other than 0001/0800/0801): `ERROR23`;
//!   bad COMM parameters: `ERROR06`; a bad `PENA` priority: `ERROR09`.
//! - A handle that was never assigned (or was freed): `ERROR08`; `PINIT` of an unoccupied handle:
//!   `ERROR0D`; `PENA` of a handle not initialised: `ERROR0E`; a passive tool without its ROM:
//!   `ERROR13`; `PHRQ` with no passive tool left: `ERROR2D`.
//! - Commands other than INIT, COMM, VER, APIREV, BEEP, ECHO, RESET and TSTOP before INIT:
//!   `ERROR10`.
//! - In tracking mode INIT, PINIT, PENA, PDIS, PHF, PHRQ, PVWR and TSTART answer `ERROR0C`;
//!   BX/TX in setup mode answer `ERROR0C` (the real device does; no enabled handle while tracking
//!   gives a valid reply with 0 handles, never an error). `TSTOP` in setup mode answers `OKAY`.
//! - `BX 0800` (without 0001) is treated as `0801`: transforms are always included.

mod commands;
mod config;
mod output;
mod source;
mod tracking;
mod wire;

#[cfg(test)]
mod tests;

use std::time::Duration;

pub use config::{DeviceConfig, DeviceKind, Pacing, PortConfig, PortEvent, Tool, ToolIdentity};
pub use output::{Effect, Output, ReplyFormat, SentFrame, SentStatus};
pub use source::{Reading, SensorId, StaticSource, ToolSource};

use crate::{CommSettings, Command, CommandFramer, parse_command};
use commands::Needs;

/// Port status bits (ndi-protocol.md §4.1).
const PS_OCCUPIED: u32 = 0x01;
const PS_INITIALIZED: u32 = 0x10;
const PS_ENABLED: u32 = 0x20;
const PS_OUT_OF_VOLUME: u32 = 0x40;
const PS_PARTIALLY_OUT: u32 = 0x80;

/// System status bits.
const SYS_PORT_OCCUPIED: u16 = 0x40;
const SYS_PORT_UNOCCUPIED: u16 = 0x80;

/// BX/TX reply options.
const OPT_TRANSFORMS: u16 = 0x0001;
const OPT_ALL_TRANSFORMS: u16 = 0x0800;

/// Device error codes used here (ndi-protocol.md §5).
mod code {
    pub const INVALID_COMMAND: u8 = 0x01;
    pub const TOO_LONG: u8 = 0x02;
    pub const BAD_CRC: u8 = 0x04;
    pub const BAD_COMM: u8 = 0x06;
    pub const PARAMETERS: u8 = 0x07;
    pub const INVALID_HANDLE: u8 = 0x08;
    pub const PRIORITY: u8 = 0x09;
    pub const WRONG_MODE: u8 = 0x0C;
    pub const NO_TOOL: u8 = 0x0D;
    pub const NOT_INITIALIZED: u8 = 0x0E;
    pub const NOT_ENABLED: u8 = 0x0F;
    pub const SYSTEM_NOT_INITIALIZED: u8 = 0x10;
    pub const CANNOT_INIT_HANDLE: u8 = 0x13;
    pub const OUT_OF_RANGE: u8 = 0x23;
    pub const ALL_HANDLES: u8 = 0x2D;
}

/// One allocated port handle.
#[derive(Debug, Clone)]
struct Handle {
    id: u8,
    /// Index into `config.ports`.
    port_idx: usize,
    sensor: SensorId,
    /// False once the tool was unplugged: a handle "to be freed" (PHSR 01, PHINF UNOCCUPIED).
    occupied: bool,
    initialized: bool,
    enabled: bool,
    /// Polaris passive tools: ROM uploaded with PVWR.
    rom_loaded: bool,
}

impl Handle {
    fn phsr_status(&self) -> u16 {
        u16::from(self.occupied) | u16::from(self.initialized) << 4 | u16::from(self.enabled) << 5
    }
}

/// Tracking-mode state.
#[derive(Debug, Clone, Copy)]
struct Tracking {
    /// Unpaced mode: the frame the next BX/TX reports.
    next_unpaced: u64,
}

/// A cached reading of one sensor in one frame.
#[derive(Debug, Clone, Copy)]
struct Cached {
    sensor: SensorId,
    frame: u64,
    reading: Reading,
}

/// The virtual device. See the [module documentation](self) for the protocol choices.
#[derive(Debug)]
pub struct VirtualDevice<S> {
    config: DeviceConfig,
    source: S,
    comm: CommSettings,
    client_line: Option<CommSettings>,
    framer: CommandFramer,
    initialized: bool,
    tracking: Option<Tracking>,
    fast: bool,
    handles: Vec<Handle>,
    /// Frame counter: `base + floor((now - epoch) · rate)`.
    epoch: Option<Duration>,
    base: u64,
    /// The last frame reported by BX/TX (for unpaced mode continuity).
    last_reported: Option<u64>,
    cache: Vec<Cached>,
    /// Per configured port: plugged state seen at the last check (for system status bits 6/7).
    plugged_seen: Vec<bool>,
    system_pending: u16,
}

impl<S: ToolSource> VirtualDevice<S> {
    /// A device in its power-up state (9600 8N1, not initialised). Call
    /// [`on_power_up`](Self::on_power_up) to get the `RESETBE6F` a real unit sends at power-up, or
    /// start sending commands directly. Fails with [`crate::Error::BadParameter`] if the
    /// configuration does not [validate](DeviceConfig::validate).
    pub fn new(config: DeviceConfig, source: S) -> crate::Result<Self> {
        if let Err(problem) = config.validate() {
            return Err(crate::Error::BadParameter {
                what: "device configuration",
                value: problem,
            });
        }
        let n_ports = config.ports.len();
        let base = u64::from(config.initial_frame);
        Ok(VirtualDevice {
            config,
            source,
            comm: CommSettings::default(),
            client_line: None,
            framer: CommandFramer::new(),
            initialized: false,
            tracking: None,
            fast: false,
            handles: Vec::new(),
            epoch: None,
            base,
            last_reported: None,
            cache: Vec::new(),
            plugged_seen: vec![true; n_ports],
            system_pending: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DeviceConfig {
        &self.config
    }

    /// The pose source.
    pub fn source(&self) -> &S {
        &self.source
    }

    /// The pose source, mutably.
    pub fn source_mut(&mut self) -> &mut S {
        &mut self.source
    }

    /// The device's current line settings.
    pub fn comm(&self) -> CommSettings {
        self.comm
    }

    /// Whether the device is in tracking mode.
    pub fn is_tracking(&self) -> bool {
        self.tracking.is_some()
    }

    /// Whether INIT has been accepted since the last reset.
    pub fn is_initialized(&self) -> bool {
        self.initialized
    }

    /// The handles currently allocated, with their sensors, in handle order.
    pub fn handles(&self) -> Vec<(u8, SensorId)> {
        self.handles.iter().map(|h| (h.id, h.sensor)).collect()
    }

    /// Tells the device what the client's port is set to (`None`: unknown, assume it matches).
    pub fn set_client_line(&mut self, client: Option<CommSettings>) {
        self.client_line = client;
    }

    /// Whether bytes from the client currently reach the device intact.
    pub fn line_matches(&self) -> bool {
        match self.client_line {
            None => true,
            Some(c) => {
                c.baud == self.comm.baud
                    && c.data_bits == self.comm.data_bits
                    && c.parity == self.comm.parity
                    && c.stop_bits == self.comm.stop_bits
            }
        }
    }

    /// Power-up: the device resets and sends `RESETBE6F` at 9600 8N1.
    pub fn on_power_up(&mut self, now: Duration) -> Output {
        let mut out = Output::default();
        self.reset(now, true, &mut out);
        out
    }

    /// A serial break: hard reset of all processors, 9600 8N1, two beeps, reply `RESETBE6F`.
    pub fn on_break(&mut self, now: Duration) -> Output {
        let mut out = Output::default();
        self.reset(now, true, &mut out);
        out
    }

    /// Bytes from the client at instant `now`. Complete commands are answered in order; a partial
    /// command waits for more bytes.
    pub fn on_command_bytes(&mut self, bytes: &[u8], now: Duration) -> Output {
        let mut out = Output::default();
        self.on_command_bytes_into(bytes, now, &mut out);
        out
    }

    /// Like [`on_command_bytes`](Self::on_command_bytes), appending to `out` (which is not cleared).
    pub fn on_command_bytes_into(&mut self, bytes: &[u8], now: Duration, out: &mut Output) {
        self.epoch.get_or_insert(now);
        // Commands are framed one at a time so that a COMM that changes the device's settings
        // makes the rest of the chunk garbage when the client's line no longer matches.
        let mut rest = bytes;
        while !rest.is_empty() {
            if !self.line_matches() {
                self.framer.clear();
                return;
            }
            let take = rest
                .iter()
                .position(|&b| b == b'\r')
                .map_or(rest.len(), |i| i + 1);
            self.framer.push(&rest[..take]);
            rest = &rest[take..];
            while let Some(item) = self.framer.next() {
                match item {
                    Ok(line) => self.on_line(&line, now, out),
                    Err(_) => wire::error(code::TOO_LONG, &mut out.reply),
                }
            }
        }
    }

    fn on_line(&mut self, line: &[u8], now: Duration, out: &mut Output) {
        let start = line.iter().take_while(|&&b| b == b' ').count();
        let cmd = match parse_command(&line[start..]) {
            Ok(c) => c,
            Err(_) => return wire::error(code::INVALID_COMMAND, &mut out.reply),
        };
        if cmd.check_crc().is_err() {
            return wire::error(code::BAD_CRC, &mut out.reply);
        }
        if let Err(code) = self.dispatch(&cmd, now, out) {
            wire::error(code, &mut out.reply);
        }
    }

    /// Runs one command; `Err(code)` is answered with `ERROR<code>`.
    fn dispatch(&mut self, cmd: &Command, now: Duration, out: &mut Output) -> Result<(), u8> {
        let (needs, run) = self.handler(&cmd.name).ok_or(code::INVALID_COMMAND)?;
        if needs == Needs::Init && !self.initialized {
            return Err(code::SYSTEM_NOT_INITIALIZED);
        }
        run(self, &cmd.params, now, out)
    }

    fn setup_only(&self) -> Result<(), u8> {
        if self.tracking.is_some() {
            Err(code::WRONG_MODE)
        } else {
            Ok(())
        }
    }

    fn handle(&self, id: u8) -> Result<&Handle, u8> {
        self.handles
            .iter()
            .find(|h| h.id == id)
            .ok_or(code::INVALID_HANDLE)
    }

    fn handle_mut(&mut self, id: u8) -> Result<&mut Handle, u8> {
        self.handles
            .iter_mut()
            .find(|h| h.id == id)
            .ok_or(code::INVALID_HANDLE)
    }

    /// Drops handles, tracking and INIT; the counter restarts at the configured initial frame.
    fn reset_state(&mut self, now: Duration) {
        self.initialized = false;
        self.tracking = None;
        self.fast = false;
        self.handles.clear();
        self.cache.clear();
        self.framer.clear();
        self.epoch = Some(now);
        self.base = u64::from(self.config.initial_frame);
        self.last_reported = None;
        self.system_pending = 0;
        self.plugged_seen = vec![true; self.config.ports.len()];
    }

    /// A reset: back to 9600 8N1 before the reply; hard (break, `RESET 1`, power-up): two beeps
    /// and `RESETBE6F`; soft (`RESET 0`): `OKAY`.
    fn reset(&mut self, now: Duration, hard: bool, out: &mut Output) {
        self.reset_state(now);
        let settings = CommSettings::default();
        self.comm = settings;
        out.effects.push(Effect::CommChange {
            settings,
            after_reply: false,
        });
        out.effects.push(Effect::Reset { hard });
        if hard {
            out.effects.push(Effect::Beep { count: 2 });
            wire::reset(&mut out.reply);
        } else {
            wire::okay(&mut out.reply);
        }
    }
}

/// Exactly two hex digits (either case).
fn hex_u8(s: &str) -> Result<u8, u8> {
    if s.len() != 2 || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(code::PARAMETERS);
    }
    u8::from_str_radix(s, 16).map_err(|_| code::PARAMETERS)
}

/// Exactly four hex digits (either case).
fn hex_u16(s: &str) -> Result<u16, u8> {
    if s.len() != 4 || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(code::PARAMETERS);
    }
    u16::from_str_radix(s, 16).map_err(|_| code::PARAMETERS)
}
