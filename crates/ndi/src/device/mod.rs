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

mod config;
mod output;
mod source;
mod wire;

#[cfg(test)]
mod tests;

use std::time::Duration;

pub use config::{DeviceConfig, DeviceKind, Pacing, PortConfig, PortEvent, Tool, ToolIdentity};
pub use output::{Effect, Output, ReplyFormat, SentFrame, SentStatus};
pub use source::{Reading, SensorId, StaticSource, ToolSource};

use crate::{CommSettings, Command, CommandFramer, parse_command};
use wire::HandleFrame;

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
        let params = cmd.params.as_str();
        let polaris = self.config.kind == DeviceKind::Polaris;
        let needs_init = !matches!(
            cmd.name.as_str(),
            "INIT" | "COMM" | "VER" | "APIREV" | "BEEP" | "ECHO" | "RESET" | "TSTOP"
        );
        let known = matches!(
            cmd.name.as_str(),
            "INIT"
                | "COMM"
                | "VER"
                | "APIREV"
                | "BEEP"
                | "ECHO"
                | "RESET"
                | "TSTOP"
                | "TSTART"
                | "PHSR"
                | "PHINF"
                | "PHF"
                | "PINIT"
                | "PENA"
                | "PDIS"
                | "BX"
                | "TX"
                | "PVWR"
        ) || (polaris && cmd.name == "PHRQ");
        if !known {
            return Err(code::INVALID_COMMAND);
        }
        if needs_init && !self.initialized {
            return Err(code::SYSTEM_NOT_INITIALIZED);
        }
        match cmd.name.as_str() {
            "INIT" => {
                self.setup_only()?;
                self.initialized = true;
                wire::okay(&mut out.reply);
            }
            "RESET" => match params.trim() {
                "0" => self.reset(now, false, out),
                "" | "1" => self.reset(now, true, out),
                _ => return Err(code::OUT_OF_RANGE),
            },
            "COMM" => {
                let settings = CommSettings::parse(params).map_err(|_| code::BAD_COMM)?;
                wire::okay(&mut out.reply);
                self.comm = settings;
                out.effects.push(Effect::CommChange {
                    settings,
                    after_reply: true,
                });
            }
            "VER" => {
                let n: u8 = params.trim().parse().map_err(|_| code::PARAMETERS)?;
                let text = match n {
                    0 => &self.config.ver0,
                    4 => &self.config.ver4,
                    5 => &self.config.ver5,
                    _ => return Err(code::OUT_OF_RANGE),
                };
                wire::text(text, &mut out.reply);
            }
            "APIREV" => wire::apirev(&self.config.apirev, &mut out.reply),
            "ECHO" => wire::text(params, &mut out.reply),
            "BEEP" => {
                let n: u8 = params.trim().parse().map_err(|_| code::PARAMETERS)?;
                if !(1..=9).contains(&n) {
                    return Err(code::OUT_OF_RANGE);
                }
                out.effects.push(Effect::Beep { count: n });
                wire::beep(true, &mut out.reply);
            }
            "TSTART" => {
                self.setup_only()?;
                let opt = if params.is_empty() {
                    0
                } else {
                    hex_u8(params)?
                };
                if opt & !0xC0 != 0 {
                    return Err(code::OUT_OF_RANGE);
                }
                self.start_tracking(now, opt & 0x80 != 0, opt & 0x40 != 0);
                wire::okay(&mut out.reply);
            }
            "TSTOP" => {
                if self.tracking.is_some() {
                    self.rebase(now);
                    self.tracking = None;
                }
                wire::okay(&mut out.reply);
            }
            "PHSR" => {
                let opt = if params.is_empty() {
                    0
                } else {
                    hex_u8(params)?
                };
                if opt > 4 {
                    return Err(code::OUT_OF_RANGE);
                }
                self.refresh_ports(now);
                let entries: Vec<(u8, u16)> = self
                    .handles
                    .iter()
                    .filter(|h| match opt {
                        0 => true,
                        1 => !h.occupied,
                        2 => h.occupied && !h.initialized,
                        3 => h.occupied && h.initialized && !h.enabled,
                        _ => h.occupied && h.enabled,
                    })
                    .map(|h| (h.id, h.phsr_status()))
                    .collect();
                wire::phsr(&entries, &mut out.reply);
            }
            "PHINF" => {
                if !(params.len() == 2 || params.len() == 6) {
                    return Err(code::PARAMETERS);
                }
                let id = hex_u8(&params[..2])?;
                let opt = if params.len() == 6 {
                    hex_u16(&params[2..])?
                } else {
                    0x0001
                };
                if opt == 0 || opt & !0x0025 != 0 {
                    return Err(code::OUT_OF_RANGE);
                }
                let h = self.handle(id)?;
                if !h.occupied {
                    wire::unoccupied(&mut out.reply);
                } else {
                    let h = h.clone();
                    let port = &self.config.ports[h.port_idx];
                    let identity = port.tool.identity(h.sensor.channel);
                    let port_status = self.base_port_status(&h);
                    wire::phinf(
                        opt,
                        identity,
                        port_status,
                        self.config.scu_serial,
                        port.port,
                        h.sensor.channel,
                        &mut out.reply,
                    );
                }
            }
            "PHF" => {
                self.setup_only()?;
                let id = hex_u8(params)?;
                self.handle(id)?;
                self.handles.retain(|h| h.id != id);
                wire::okay(&mut out.reply);
            }
            "PINIT" => {
                self.setup_only()?;
                let id = hex_u8(params)?;
                let ports = &self.config.ports;
                let h = self
                    .handles
                    .iter_mut()
                    .find(|h| h.id == id)
                    .ok_or(code::INVALID_HANDLE)?;
                if !h.occupied {
                    return Err(code::NO_TOOL);
                }
                if matches!(ports[h.port_idx].tool, Tool::Passive(_)) && !h.rom_loaded {
                    return Err(code::CANNOT_INIT_HANDLE);
                }
                h.initialized = true;
                h.enabled = false;
                wire::okay(&mut out.reply);
            }
            "PENA" => {
                self.setup_only()?;
                if params.len() != 3 {
                    return Err(code::PARAMETERS);
                }
                let id = hex_u8(&params[..2])?;
                let priority = params.as_bytes()[2].to_ascii_uppercase();
                let h = self.handle_mut(id)?;
                if !h.occupied {
                    return Err(code::NO_TOOL);
                }
                if !h.initialized {
                    return Err(code::NOT_INITIALIZED);
                }
                if !matches!(priority, b'S' | b'D' | b'B') {
                    return Err(code::PRIORITY);
                }
                h.enabled = true;
                wire::okay(&mut out.reply);
            }
            "PDIS" => {
                self.setup_only()?;
                let id = hex_u8(params)?;
                let h = self.handle_mut(id)?;
                if !h.initialized {
                    return Err(code::NOT_INITIALIZED);
                }
                if !h.enabled {
                    return Err(code::NOT_ENABLED);
                }
                h.enabled = false;
                wire::okay(&mut out.reply);
            }
            "PHRQ" => {
                self.setup_only()?;
                if params.len() != 14 {
                    return Err(code::PARAMETERS);
                }
                let taken: Vec<usize> = self.handles.iter().map(|h| h.port_idx).collect();
                let idx = self
                    .config
                    .ports
                    .iter()
                    .enumerate()
                    .find(|(i, p)| matches!(p.tool, Tool::Passive(_)) && !taken.contains(i))
                    .map(|(i, _)| i)
                    .ok_or(code::ALL_HANDLES)?;
                let id = self.allocate(idx, 0, false).ok_or(code::ALL_HANDLES)?;
                wire::text(&format!("{id:02X}"), &mut out.reply);
            }
            "PVWR" => {
                self.setup_only()?;
                if params.len() != 2 + 4 + 128 {
                    return Err(code::PARAMETERS);
                }
                let id = hex_u8(&params[..2])?;
                hex_u16(&params[2..6])?;
                if !params[6..].bytes().all(|b| b.is_ascii_hexdigit()) {
                    return Err(code::PARAMETERS);
                }
                self.handle_mut(id)?.rom_loaded = true;
                wire::okay(&mut out.reply);
            }
            "BX" | "TX" => {
                if self.tracking.is_none() {
                    return Err(code::WRONG_MODE);
                }
                let opt = if params.is_empty() {
                    OPT_TRANSFORMS
                } else {
                    if params.len() != 4 {
                        return Err(code::PARAMETERS);
                    }
                    hex_u16(params)?
                };
                if opt == 0 || opt & !(OPT_TRANSFORMS | OPT_ALL_TRANSFORMS) != 0 {
                    return Err(code::OUT_OF_RANGE);
                }
                let format = if cmd.name == "BX" {
                    ReplyFormat::Bx
                } else {
                    ReplyFormat::Tx
                };
                self.tracking_reply(format, opt & OPT_ALL_TRANSFORMS != 0, now, out);
            }
            _ => return Err(code::INVALID_COMMAND),
        }
        Ok(())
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

    fn period_rate(&self) -> f64 {
        if self.fast {
            self.config.fast_frame_rate_hz
        } else {
            self.config.frame_rate_hz
        }
    }

    /// The frame counter at `now` (paced by the clock).
    fn counter(&self, now: Duration) -> u64 {
        let epoch = self.epoch.unwrap_or(now);
        let elapsed = now.saturating_sub(epoch).as_secs_f64();
        // A small tolerance so that `now` exactly on a frame instant counts that frame.
        self.base + (elapsed * self.period_rate() + 1e-9).floor() as u64
    }

    /// The instant of frame `k`.
    fn instant(&self, k: u64) -> Duration {
        let epoch = self.epoch.unwrap_or_default();
        let frames = k.saturating_sub(self.base) as f64;
        epoch + Duration::from_secs_f64(frames / self.period_rate())
    }

    /// Moves the counter's epoch to the latest frame instant, keeping the count and the frames'
    /// phase (before a rate change). Unpaced: to `now`, counting on from the last reported frame.
    fn rebase(&mut self, now: Duration) {
        let (count, epoch) = match self.config.pacing {
            Pacing::Clock => {
                let count = self.counter(now);
                (count, self.instant(count))
            }
            Pacing::Unpaced => (self.last_reported.map_or(self.base, |k| k + 1), now),
        };
        self.base = count;
        self.epoch = Some(epoch);
    }

    fn start_tracking(&mut self, now: Duration, reset_counter: bool, fast: bool) {
        self.rebase(now);
        if reset_counter {
            // `TSTART 80`: frame 0 is the instant tracking starts.
            self.base = 0;
            self.epoch = Some(now);
            self.last_reported = None;
        }
        self.fast = fast;
        self.cache.clear();
        self.tracking = Some(Tracking {
            next_unpaced: self.base,
        });
        self.plugged_seen = (0..self.config.ports.len())
            .map(|i| self.port_plugged(i, now))
            .collect();
    }

    fn port_plugged(&mut self, idx: usize, now: Duration) -> bool {
        let p = &self.config.ports[idx];
        let port = p.port;
        p.plugged_at(now) && self.source.plugged(port, now)
    }

    /// The lowest free handle number at or above the kind's first handle.
    fn free_handle(&self) -> Option<u8> {
        (self.config.kind.first_handle()..=0xFF).find(|id| self.handles.iter().all(|h| h.id != *id))
    }

    fn allocate(&mut self, port_idx: usize, channel: u8, initialized: bool) -> Option<u8> {
        let id = self.free_handle()?;
        let port = self.config.ports[port_idx].port;
        let pos = self
            .handles
            .iter()
            .position(|h| h.id > id)
            .unwrap_or(self.handles.len());
        self.handles.insert(
            pos,
            Handle {
                id,
                port_idx,
                sensor: SensorId { port, channel },
                occupied: true,
                initialized,
                enabled: false,
                rom_loaded: false,
            },
        );
        Some(id)
    }

    /// PHSR's side effects: handles of unplugged tools become "to be freed", newly plugged tools
    /// get handles (a dual-5DOF port's channel 1 once channel 0 has been initialised).
    fn refresh_ports(&mut self, now: Duration) {
        for idx in 0..self.config.ports.len() {
            let plugged = self.port_plugged(idx, now);
            if !plugged {
                for h in self.handles.iter_mut().filter(|h| h.port_idx == idx) {
                    h.occupied = false;
                }
                continue;
            }
            let tool = &self.config.ports[idx].tool;
            if matches!(tool, Tool::Passive(_)) {
                continue;
            }
            let channels = tool.channels();
            let live = |hs: &[Handle], ch: u8| {
                hs.iter()
                    .find(|h| h.port_idx == idx && h.sensor.channel == ch && h.occupied)
                    .map(|h| h.initialized)
            };
            if channels >= 1 && live(&self.handles, 0).is_none() {
                self.allocate(idx, 0, false);
            } else if channels == 2
                && live(&self.handles, 0) == Some(true)
                && live(&self.handles, 1).is_none()
            {
                self.allocate(idx, 1, true);
            }
        }
    }

    fn base_port_status(&self, h: &Handle) -> u32 {
        (if h.occupied { PS_OCCUPIED } else { 0 })
            | (if h.initialized { PS_INITIALIZED } else { 0 })
            | (if h.enabled { PS_ENABLED } else { 0 })
    }

    fn reading(&mut self, sensor: SensorId, k: u64, instant: Duration) -> Reading {
        if let Some(c) = self
            .cache
            .iter()
            .find(|c| c.sensor == sensor && c.frame == k)
        {
            return c.reading;
        }
        let reading = self.source.sample(sensor, k as u32, instant);
        match self.cache.iter_mut().find(|c| c.sensor == sensor) {
            Some(c) => {
                *c = Cached {
                    sensor,
                    frame: k,
                    reading,
                }
            }
            None => self.cache.push(Cached {
                sensor,
                frame: k,
                reading,
            }),
        }
        reading
    }

    fn tracking_reply(&mut self, format: ReplyFormat, all: bool, now: Duration, out: &mut Output) {
        let k = match (self.config.pacing, self.tracking.as_mut()) {
            (Pacing::Unpaced, Some(t)) => {
                let k = t.next_unpaced;
                t.next_unpaced += 1;
                k
            }
            _ => self.counter(now),
        };
        self.last_reported = Some(k);
        let instant = self.instant(k);
        let frame = k as u32;

        // Plug/unplug transitions (system status bits 6/7); unplugged tools' handles are freed.
        for idx in 0..self.config.ports.len() {
            let plugged = self.port_plugged(idx, instant.max(now.min(instant)));
            let seen = self.plugged_seen.get(idx).copied().unwrap_or(true);
            if plugged != seen {
                self.system_pending |= if plugged {
                    SYS_PORT_OCCUPIED
                } else {
                    SYS_PORT_UNOCCUPIED
                };
                if let Some(s) = self.plugged_seen.get_mut(idx) {
                    *s = plugged;
                }
            }
            if !plugged {
                for h in self.handles.iter_mut().filter(|h| h.port_idx == idx) {
                    h.occupied = false;
                }
            }
        }

        let mut frames: Vec<HandleFrame> = Vec::new();
        let reported: Vec<Handle> = self.handles.iter().filter(|h| h.enabled).cloned().collect();
        for h in &reported {
            let six_dof = self.config.ports[h.port_idx].tool.is_six_dof();
            let data = if !h.occupied {
                wire::Data::Disabled
            } else {
                let status = self.base_port_status(h);
                match self.reading(h.sensor, k, instant) {
                    Reading::Valid {
                        q,
                        t,
                        rms,
                        out_of_volume,
                        partially_out_of_volume,
                    } => {
                        let partial = partially_out_of_volume && six_dof;
                        let status = status
                            | if out_of_volume { PS_OUT_OF_VOLUME } else { 0 }
                            | if partial { PS_PARTIALLY_OUT } else { 0 };
                        if (out_of_volume || partial) && !all {
                            wire::Data::Missing {
                                port_status: status,
                                frame,
                            }
                        } else {
                            let rms = if six_dof { rms } else { 0.0 };
                            wire::Data::Valid {
                                q,
                                t,
                                err: rms,
                                port_status: status,
                                frame,
                            }
                        }
                    }
                    Reading::Missing => wire::Data::Missing {
                        port_status: status,
                        frame,
                    },
                    Reading::Unplugged => {
                        if let Some(hm) = self.handles.iter_mut().find(|x| x.id == h.id) {
                            hm.occupied = false;
                        }
                        self.system_pending |= SYS_PORT_UNOCCUPIED;
                        wire::Data::Disabled
                    }
                }
            };
            frames.push(HandleFrame {
                handle: h.id,
                sensor: h.sensor,
                data,
            });
        }
        let system_status = std::mem::take(&mut self.system_pending);
        wire::tracking(format, &frames, system_status, instant, out);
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
