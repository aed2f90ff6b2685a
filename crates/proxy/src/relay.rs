//! The proxy's pump: a sans-IO state machine between a navigation client and an NDI device.
//!
//! The I/O loop (`emcal proxy`) reads the two ports and feeds what it read to [`Relay`]; the relay
//! answers through a [`RelayIo`] (the two ports, the log, the clock), so the same code runs against
//! a real Aurora, a virtual one on a pty, or the mocks of the unit tests.
//!
//! - Client → device: commands are framed at their CR (to know the outstanding command) and
//!   forwarded whole. `COMM` to a rate the device port cannot do is answered `ERROR06` locally.
//!   While the client's pty is set to a baud other than the device port's, its bytes would arrive
//!   garbled on a real line; they are not forwarded (as on a wire: the client's own recovery, a break,
//!   then follows).
//! - Device → client: every byte goes out as it arrives, through the [`PoseRewriter`], which holds
//!   only the pose fields of each valid tool until complete (and the body CRC until the body ends).
//!   A [`ReplyFramer`] fed the same bytes marks the end of each reply: BX/TX frames are decoded
//!   (allocation-free) for the log, `COMM`'s `OKAY` switches the device port, a `RESETBE6F` (or the
//!   reply to `RESET`) puts it back to 9600.
//! - A client break (inferred by the loop) is answered locally with `RESETBE6F`; the device is brought
//!   back to 9600 gently: `RESET 0`, else `COMM 00000` at its current rate, and a real break only if
//!   neither is answered. Client bytes that arrive meanwhile wait and are forwarded afterwards.

use std::io;
use std::time::{Duration, Instant};

use emcal_log::{Event, FrameRecord, Port, SerialDirection, ToolSample};
use emcal_math::correction::Corrector;
use emcal_ndi::codec::tx::{POSE_TEXT_LEN, Q_SCALE, Q_WIDTH, T_WIDTH, parse_pose_text};
use emcal_ndi::rewrite::MAX_HELD;
use emcal_ndi::{
    PoseRewriter, RESET_REPLY, ReplyEvent, ReplyExpectation, ReplyFramer, ReplyKind, RewriteFormat,
    crc16,
};

use crate::policy::{CorrectStats, Selection, correct_pose, correct_record};

/// Longest command the relay frames (CR included); longer runs are forwarded unframed.
pub const MAX_COMMAND: usize = 1024;
/// Largest piece of device bytes pushed through the rewriter at once.
const CHUNK: usize = 4096;
/// How long the device gets to answer each step of the gentle reset (`RESET 0`, `COMM 00000`).
pub const RESTORE_STEP_TIMEOUT: Duration = Duration::from_millis(1500);
/// How long the device gets to announce `RESETBE6F` after a real break (GUIDE4: up to 12 s).
pub const BREAK_RESET_TIMEOUT: Duration = Duration::from_secs(12);
/// Client bytes kept while the device is being reset (more are dropped).
const HELD_CLIENT_MAX: usize = 4096;
/// The default 9600 baud after any reset.
pub const DEFAULT_BAUD: u32 = 9600;
/// A reply outstanding without a byte for this long no longer holds back a client's break.
pub const STALLED_REPLY: Duration = Duration::from_secs(1);
/// `OKAY` with its CRC.
const OKAY: &[u8] = b"OKAYA896\r";

/// Everything the relay does to the outside world.
pub trait RelayIo {
    /// Writes command bytes to the device.
    fn to_device(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// Writes reply bytes to the client.
    fn to_client(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// Switches the device port's baud once everything written so far has gone out.
    fn set_device_baud(&mut self, bps: u32) -> io::Result<()>;
    /// Sends a real serial break to the device.
    fn device_break(&mut self) -> io::Result<()>;
    /// One BX/TX reply: the raw frame and, with a calibration, its correction.
    fn frame(&mut self, raw: &FrameRecord, corrected: Option<&FrameRecord>);
    /// Raw serial bytes for the log.
    fn serial(&mut self, direction: SerialDirection, log_time: u64, bytes: &[u8]);
    /// A session event for the log.
    fn event(&mut self, log_time: u64, event: Event);
    /// The text of a `VER 0` reply (without CRC and CR) the device sent.
    fn device_version(&mut self, text: &str);
    /// Wall-clock ns (Unix epoch) now.
    fn wall_ns(&self) -> u64;
}

/// Options of the relay.
#[derive(Debug, Clone)]
pub struct RelayOptions {
    /// Baud rates the device port can do; a `COMM` to any other is refused with `ERROR06`.
    pub device_bauds: Vec<u32>,
    /// Drop client bytes while the client's pty baud differs from the device port's (as a wire).
    pub check_client_baud: bool,
    /// Which tools to correct (hex handles; empty: every ok tool).
    pub tools: Vec<u8>,
}

impl Default for RelayOptions {
    fn default() -> Self {
        RelayOptions {
            device_bauds: vec![
                9600, 14_400, 19_200, 38_400, 57_600, 115_200, 230_400, 921_600,
            ],
            check_client_baud: true,
            tools: Vec::new(),
        }
    }
}

impl RelayOptions {
    /// Sets [`RelayOptions::device_bauds`].
    pub fn with_device_bauds(mut self, bauds: Vec<u32>) -> Self {
        self.device_bauds = bauds;
        self
    }
    /// Sets [`RelayOptions::check_client_baud`].
    pub fn with_check_client_baud(mut self, check: bool) -> Self {
        self.check_client_baud = check;
        self
    }
    /// Sets [`RelayOptions::tools`].
    pub fn with_tools(mut self, tools: Vec<u8>) -> Self {
        self.tools = tools;
        self
    }
}

/// The outstanding command, as far as the relay cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pending {
    None,
    Bx,
    Tx,
    Comm(u32),
    Ver0,
    Reset,
    Other,
}

/// Steps of the gentle device reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RestoreStep {
    /// `COMM 00000` at the device's current rate (its OKAY comes at that rate).
    CommDown,
    /// `RESET 0` (its OKAY comes at 9600).
    SoftReset,
    /// A real break; `RESETBE6F` comes at 9600.
    Break,
}

#[derive(Debug, Clone, Copy)]
struct Restore {
    step: RestoreStep,
    deadline: Instant,
}

/// Counters of a relay.
#[derive(Debug, Clone, Copy, Default)]
pub struct RelayStats {
    /// BX/TX replies decoded (frames seen).
    pub frames: u64,
    /// Tool samples corrected and passed raw by reason (with a calibration).
    pub correction: CorrectStats,
    /// Replies of any kind completed.
    pub replies: u64,
    /// BX/TX replies with a wrong CRC (forwarded exactly as wrong, not logged as frames).
    pub bad_crc_replies: u64,
    /// Commands forwarded.
    pub commands: u64,
    /// `COMM` commands refused with `ERROR06`.
    pub refused_comm: u64,
    /// Client commands not forwarded because the client's baud did not match the device's.
    pub baud_mismatch_drops: u64,
    /// Client resets answered locally.
    pub local_resets: u64,
    /// Real breaks sent to the device.
    pub device_breaks: u64,
}

/// Added latency per reply: a histogram with 1 µs bins up to 100 ms (preallocated) plus the maximum.
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    bins: Vec<u32>,
    overflow: u64,
    count: u64,
    max_ns: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        LatencyHistogram {
            bins: vec![0; 100_000],
            overflow: 0,
            count: 0,
            max_ns: 0,
        }
    }
}

impl LatencyHistogram {
    /// Adds one sample.
    pub fn add(&mut self, d: Duration) {
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
        match self
            .bins
            .get_mut(usize::try_from(ns / 1000).unwrap_or(usize::MAX))
        {
            Some(b) => *b = b.saturating_add(1),
            None => self.overflow += 1,
        }
    }

    /// Samples so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The largest sample.
    pub fn max(&self) -> Duration {
        Duration::from_nanos(self.max_ns)
    }

    /// The `p`-quantile (0..=1) to the bin's upper edge (1 µs, at most the maximum), `None`
    /// without samples.
    pub fn quantile(&self, p: f64) -> Option<Duration> {
        if self.count == 0 {
            return None;
        }
        let rank = ((p.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (i, &b) in self.bins.iter().enumerate() {
            seen += u64::from(b);
            if seen >= rank {
                return Some(Duration::from_micros(i as u64 + 1).min(self.max()));
            }
        }
        Some(self.max())
    }
}

/// The relay state machine. See the module docs.
pub struct Relay {
    options: RelayOptions,
    selection: Selection,
    corrector: Option<Corrector>,
    cmd: [u8; MAX_COMMAND],
    cmd_len: usize,
    pending: Pending,
    framer: ReplyFramer,
    rewriter: PoseRewriter,
    out: Vec<u8>,
    device_baud: u32,
    restore: Option<Restore>,
    held_client: Vec<u8>,
    stats: RelayStats,
    latency: LatencyHistogram,
    /// When a command last went to the device or device bytes last came.
    last_activity: Option<Instant>,
}

impl std::fmt::Debug for Relay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Relay")
            .field("pending", &self.pending)
            .field("device_baud", &self.device_baud)
            .field("restore", &self.restore)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl Relay {
    /// A relay for a device whose port is at `device_baud`; `corrector` `None` = transparent logger.
    pub fn new(options: RelayOptions, corrector: Option<Corrector>, device_baud: u32) -> Relay {
        Relay {
            selection: Selection::new(options.tools.clone()),
            options,
            corrector,
            cmd: [0; MAX_COMMAND],
            cmd_len: 0,
            pending: Pending::None,
            framer: ReplyFramer::new(),
            rewriter: PoseRewriter::new(),
            out: vec![0; CHUNK + MAX_HELD],
            device_baud,
            restore: None,
            held_client: Vec::with_capacity(HELD_CLIENT_MAX),
            stats: RelayStats::default(),
            latency: LatencyHistogram::default(),
            last_activity: None,
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> &RelayStats {
        &self.stats
    }

    /// Added latency per reply so far.
    pub fn latency(&self) -> &LatencyHistogram {
        &self.latency
    }

    /// Whether a calibration is applied.
    pub fn corrects(&self) -> bool {
        self.corrector.is_some()
    }

    /// Stops correcting (e.g. the device turned out not to be the calibration's).
    pub fn disable_correction(&mut self) {
        self.corrector = None;
    }

    /// Whether the device is in the middle of a reply or a reset (a break decision should wait).
    /// A reply that has not moved for [`STALLED_REPLY`] does not count: the device may never
    /// answer a command it got garbled, and the client's break must still be heard.
    pub fn device_busy(&self) -> bool {
        let moving = self
            .last_activity
            .is_some_and(|t| t.elapsed() < STALLED_REPLY);
        self.restore.is_some() || (self.framer.is_waiting() && moving)
    }

    /// When [`Relay::poll`] must run next, if a timer is armed.
    pub fn deadline(&self) -> Option<Instant> {
        self.restore.map(|r| r.deadline)
    }

    /// The device port was (re)opened at `baud` (after a gap): nothing is outstanding any more.
    pub fn device_reopened(&mut self, baud: u32) {
        self.device_baud = baud;
        self.reset_framing();
        self.restore = None;
        self.held_client.clear();
    }

    /// A new client: forget the old one's partial command and outstanding reply.
    pub fn client_changed(&mut self) {
        self.cmd_len = 0;
        if self.restore.is_none() {
            self.reset_framing();
        }
    }

    fn reset_framing(&mut self) {
        self.pending = Pending::None;
        self.framer.cancel();
        while !matches!(self.framer.next_event(), ReplyEvent::NeedMore) {}
        self.rewriter = PoseRewriter::new();
    }

    /// Bytes the client wrote. `client_baud`: the baud the client set on its pty, if known.
    pub fn on_client_bytes<I: RelayIo>(
        &mut self,
        bytes: &[u8],
        client_baud: Option<u32>,
        io: &mut I,
    ) -> io::Result<()> {
        let t = io.wall_ns();
        io.serial(SerialDirection::FromClient, t, bytes);
        if self.restore.is_some() {
            let room = HELD_CLIENT_MAX.saturating_sub(self.held_client.len());
            let keep = bytes.get(..room.min(bytes.len())).unwrap_or(&[]);
            self.held_client.extend_from_slice(keep);
            return Ok(());
        }
        self.client_commands(bytes, client_baud, io)
    }

    fn client_commands<I: RelayIo>(
        &mut self,
        bytes: &[u8],
        client_baud: Option<u32>,
        io: &mut I,
    ) -> io::Result<()> {
        for &b in bytes {
            if let Some(slot) = self.cmd.get_mut(self.cmd_len) {
                *slot = b;
                self.cmd_len += 1;
            }
            if b == b'\r' || self.cmd_len == MAX_COMMAND {
                let len = self.cmd_len;
                self.cmd_len = 0;
                let cmd = self.cmd;
                self.command(&cmd[..len], client_baud, io)?;
            }
        }
        Ok(())
    }

    /// One complete command (CR included, or an overlong run without CR).
    fn command<I: RelayIo>(
        &mut self,
        cmd: &[u8],
        client_baud: Option<u32>,
        io: &mut I,
    ) -> io::Result<()> {
        if self.options.check_client_baud
            && let Some(b) = client_baud
            && b != self.device_baud
        {
            self.stats.baud_mismatch_drops += 1;
            tracing::debug!(
                "client at {b} baud, device at {}: command not forwarded (garbled on a real line)",
                self.device_baud
            );
            return Ok(());
        }
        let (pending, expectation, format) = classify(cmd);
        if let Pending::Comm(bps) = pending
            && !self.options.device_bauds.contains(&bps)
        {
            self.stats.refused_comm += 1;
            tracing::warn!("COMM to {bps} baud refused: the device port cannot do it");
            let reply = error_reply(0x06);
            io.to_client(&reply)?;
            io.serial(SerialDirection::ToClient, io.wall_ns(), &reply);
            return Ok(());
        }
        io.to_device(cmd)?;
        io.serial(SerialDirection::ToDevice, io.wall_ns(), cmd);
        self.last_activity = Some(Instant::now());
        self.stats.commands += 1;
        self.pending = pending;
        self.framer.expect(expectation);
        self.rewriter.start(format);
        if pending == Pending::Reset {
            // The reply to RESET comes at 9600, whatever the rate was.
            self.switch_baud(DEFAULT_BAUD, io)?;
        }
        Ok(())
    }

    fn switch_baud<I: RelayIo>(&mut self, bps: u32, io: &mut I) -> io::Result<()> {
        if bps != self.device_baud {
            io.set_device_baud(bps)?;
            self.device_baud = bps;
            io.event(
                io.wall_ns(),
                Event::BaudChanged {
                    port: Port::Aurora,
                    baud: bps,
                },
            );
        }
        Ok(())
    }

    /// Bytes read from the device; `read_at`: when the read returned (for the added latency).
    pub fn on_device_bytes<I: RelayIo>(
        &mut self,
        bytes: &[u8],
        read_at: Instant,
        io: &mut I,
    ) -> io::Result<()> {
        let t = io.wall_ns();
        io.serial(SerialDirection::FromDevice, t, bytes);
        self.last_activity = Some(read_at);
        if self.restore.is_some() {
            self.framer.push(bytes);
            return self.restore_events(read_at, io);
        }
        for chunk in bytes.chunks(CHUNK) {
            let n = {
                let Relay {
                    rewriter,
                    out,
                    corrector,
                    options,
                    ..
                } = self;
                let mut fix = |handle: u8, q: &mut [f64; 4], t: &mut [f64; 3]| -> bool {
                    correct_pose(corrector.as_ref(), &options.tools, handle, q, t)
                };
                rewriter
                    .push(chunk, out, &mut fix)
                    .map_err(|e| io::Error::other(format!("pose rewriter: {e}")))?
            };
            let written = self.out.get(..n).unwrap_or(&[]);
            if !written.is_empty() {
                io.to_client(written)?;
                io.serial(SerialDirection::ToClient, io.wall_ns(), written);
            }
            self.framer.push(chunk);
            self.reply_events(read_at, io)?;
        }
        Ok(())
    }

    fn reply_events<I: RelayIo>(&mut self, read_at: Instant, io: &mut I) -> io::Result<()> {
        loop {
            match self.framer.next_event() {
                ReplyEvent::NeedMore => return Ok(()),
                ReplyEvent::Complete { kind, crc_ok, .. } => {
                    self.stats.replies += 1;
                    self.latency.add(read_at.elapsed());
                    let pending = std::mem::replace(&mut self.pending, Pending::None);
                    self.reply(kind, crc_ok, pending, io)?;
                }
                ReplyEvent::Unframed(_) | ReplyEvent::Invalid(_) => {}
            }
        }
    }

    fn reply<I: RelayIo>(
        &mut self,
        kind: ReplyKind,
        crc_ok: bool,
        pending: Pending,
        io: &mut I,
    ) -> io::Result<()> {
        let log_time = io.wall_ns();
        if kind == ReplyKind::Reset {
            io.event(log_time, Event::DeviceReset { port: Port::Aurora });
            return self.switch_baud(DEFAULT_BAUD, io);
        }
        let frame = self.framer.frame();
        match pending {
            Pending::Bx | Pending::Tx => {
                if !crc_ok {
                    self.stats.bad_crc_replies += 1;
                    return Ok(());
                }
                let raw = match (pending, kind) {
                    (Pending::Bx, ReplyKind::Binary) => parse_bx(frame, log_time),
                    (Pending::Tx, ReplyKind::Ascii) => parse_tx(frame, log_time),
                    _ => None,
                };
                if let Some(raw) = raw {
                    self.stats.frames += 1;
                    match &self.corrector {
                        Some(c) => {
                            let corrected = correct_record(
                                &raw,
                                c,
                                &self.selection,
                                &mut self.stats.correction,
                            );
                            io.frame(&raw, Some(&corrected));
                        }
                        None => io.frame(&raw, None),
                    }
                }
            }
            Pending::Comm(bps) if frame == OKAY => {
                // The device switches right after its OKAY: so do we.
                self.switch_baud(bps, io)?;
            }
            Pending::Ver0 if crc_ok => {
                let text = frame.get(..frame.len().saturating_sub(5)).unwrap_or(&[]);
                if let Ok(text) = std::str::from_utf8(text) {
                    io.device_version(text);
                }
            }
            Pending::Reset => io.event(log_time, Event::DeviceReset { port: Port::Aurora }),
            _ => {}
        }
        Ok(())
    }

    /// The loop inferred a client break: answer `RESETBE6F` locally and reset the device gently.
    pub fn on_client_break<I: RelayIo>(&mut self, now: Instant, io: &mut I) -> io::Result<()> {
        self.stats.local_resets += 1;
        self.cmd_len = 0;
        self.held_client.clear();
        self.reset_framing();
        io.to_client(RESET_REPLY)?;
        let t = io.wall_ns();
        io.serial(SerialDirection::ToClient, t, RESET_REPLY);
        io.event(t, Event::DeviceReset { port: Port::Client });
        if self.device_baud == DEFAULT_BAUD {
            self.restore_step(RestoreStep::SoftReset, now, io)
        } else {
            self.restore_step(RestoreStep::CommDown, now, io)
        }
    }

    /// Starts one step of the gentle device reset.
    fn restore_step<I: RelayIo>(
        &mut self,
        step: RestoreStep,
        now: Instant,
        io: &mut I,
    ) -> io::Result<()> {
        let timeout = match step {
            RestoreStep::Break => BREAK_RESET_TIMEOUT,
            _ => RESTORE_STEP_TIMEOUT,
        };
        self.restore = Some(Restore {
            step,
            deadline: now + timeout,
        });
        match step {
            RestoreStep::CommDown => self.send_restore_command(b"COMM:00000", io),
            RestoreStep::SoftReset => {
                self.send_restore_command(b"RESET:0", io)?;
                // RESET 0 answers at 9600 (a no-op when the COMM step got there already).
                self.switch_baud(DEFAULT_BAUD, io)
            }
            RestoreStep::Break => {
                self.stats.device_breaks += 1;
                self.framer.cancel();
                io.device_break()?;
                self.switch_baud(DEFAULT_BAUD, io)
            }
        }
    }

    fn send_restore_command<I: RelayIo>(&mut self, body: &[u8], io: &mut I) -> io::Result<()> {
        let mut cmd = [0u8; 16];
        let n = body.len().min(10);
        cmd[..n].copy_from_slice(&body[..n]);
        let crc = crc16(&cmd[..n]);
        let hex = format_hex4(crc);
        cmd[n..n + 4].copy_from_slice(&hex);
        cmd[n + 4] = b'\r';
        let cmd = &cmd[..n + 5];
        self.framer.expect(ReplyExpectation::Ascii);
        io.to_device(cmd)?;
        io.serial(SerialDirection::ToDevice, io.wall_ns(), cmd);
        Ok(())
    }

    fn restore_events<I: RelayIo>(&mut self, now: Instant, io: &mut I) -> io::Result<()> {
        loop {
            let Some(restore) = self.restore else {
                return Ok(());
            };
            match self.framer.next_event() {
                ReplyEvent::NeedMore => return Ok(()),
                ReplyEvent::Complete { kind, .. } => {
                    let okay = self.framer.frame() == OKAY;
                    let reset = kind == ReplyKind::Reset;
                    match restore.step {
                        RestoreStep::CommDown if okay => {
                            // At 9600 now; the soft reset gives the client the fresh device
                            // it expects after its reset.
                            self.switch_baud(DEFAULT_BAUD, io)?;
                            self.restore_step(RestoreStep::SoftReset, now, io)?;
                        }
                        RestoreStep::SoftReset if okay => return self.restore_done(io),
                        _ if reset => return self.restore_done(io),
                        _ => self.next_restore_step(now, io)?,
                    }
                }
                ReplyEvent::Unframed(_) | ReplyEvent::Invalid(_) => {}
            }
        }
    }

    /// Timers: the steps of the gentle device reset.
    pub fn poll<I: RelayIo>(&mut self, now: Instant, io: &mut I) -> io::Result<()> {
        match self.restore {
            Some(r) if now >= r.deadline => self.next_restore_step(now, io),
            _ => Ok(()),
        }
    }

    fn next_restore_step<I: RelayIo>(&mut self, now: Instant, io: &mut I) -> io::Result<()> {
        let Some(r) = self.restore else {
            return Ok(());
        };
        match r.step {
            RestoreStep::CommDown => {
                tracing::info!("device did not answer COMM 00000; trying RESET 0");
                self.restore_step(RestoreStep::SoftReset, now, io)
            }
            RestoreStep::SoftReset => {
                tracing::warn!("device did not answer COMM 00000 nor RESET 0: sending a break");
                self.restore_step(RestoreStep::Break, now, io)
            }
            RestoreStep::Break => {
                tracing::warn!("device did not announce a reset after the break; going on");
                self.restore_done(io)
            }
        }
    }

    fn restore_done<I: RelayIo>(&mut self, io: &mut I) -> io::Result<()> {
        self.restore = None;
        // The device is at 9600 now (RESET 0, COMM 00000 and a break all end there).
        self.switch_baud(DEFAULT_BAUD, io)?;
        self.reset_framing();
        io.event(io.wall_ns(), Event::DeviceReset { port: Port::Aurora });
        let held = std::mem::take(&mut self.held_client);
        // The client's line after its reset is 9600 too; what it sent meanwhile goes on.
        let result = self.client_commands(&held, None, io);
        self.held_client = held;
        self.held_client.clear();
        result
    }
}

/// What a command is, by its name (the leading `[A-Za-z0-9]` run, any case).
fn classify(cmd: &[u8]) -> (Pending, ReplyExpectation, RewriteFormat) {
    let name_len = cmd.iter().take_while(|b| b.is_ascii_alphanumeric()).count();
    let name = cmd.get(..name_len).unwrap_or(&[]);
    let params = cmd.get(name_len + 1..).unwrap_or(&[]);
    let is = |n: &[u8]| name.eq_ignore_ascii_case(n);
    if is(b"BX") {
        (Pending::Bx, ReplyExpectation::Binary, RewriteFormat::Bx)
    } else if is(b"BX2") || is(b"GETLOG") || is(b"VGET") {
        (
            Pending::Other,
            ReplyExpectation::Binary,
            RewriteFormat::Passthrough,
        )
    } else if is(b"TX") {
        (Pending::Tx, ReplyExpectation::Ascii, RewriteFormat::Tx)
    } else if is(b"COMM") {
        // The first parameter character is the baud code (COMM:50000 or COMM 50000).
        let pending = params
            .first()
            .and_then(|&c| emcal_ndi::Baud::from_code(c.to_ascii_uppercase()))
            .map_or(Pending::Other, |b| Pending::Comm(b.bits_per_second()));
        (pending, ReplyExpectation::Ascii, RewriteFormat::Passthrough)
    } else if is(b"VER") && params.first() == Some(&b'0') {
        (
            Pending::Ver0,
            ReplyExpectation::Ascii,
            RewriteFormat::Passthrough,
        )
    } else if is(b"RESET") {
        (
            Pending::Reset,
            ReplyExpectation::Ascii,
            RewriteFormat::Passthrough,
        )
    } else {
        (
            Pending::Other,
            ReplyExpectation::Ascii,
            RewriteFormat::Passthrough,
        )
    }
}

fn format_hex4(v: u16) -> [u8; 4] {
    const HEX: &[u8; 16] = b"0123456789ABCDEF";
    let mut out = [0u8; 4];
    for (i, o) in out.iter_mut().enumerate() {
        *o = HEX[usize::from((v >> (12 - 4 * i)) & 0xF)];
    }
    out
}

/// `ERRORxx` + CRC + CR, as the device writes it.
pub fn error_reply(code: u8) -> [u8; 12] {
    let mut out = *b"ERROR000000\r";
    let code = format_hex4(u16::from(code));
    out[5] = code[2];
    out[6] = code[3];
    let crc = format_hex4(crc16(&out[..7]));
    out[7..11].copy_from_slice(&crc);
    out
}

/// Decodes a complete BX reply (header, body, CRC) into a frame record, without allocating.
pub fn parse_bx(reply: &[u8], log_time: u64) -> Option<FrameRecord> {
    let body = reply.get(6..reply.len().checked_sub(2)?)?;
    let mut r = Reader { b: body, pos: 0 };
    let n = r.u8()?;
    let mut rec = FrameRecord::new(log_time);
    for _ in 0..n {
        let handle = r.u8()?;
        let tool = match r.u8()? {
            0x01 => {
                let mut f = [0f64; 8];
                for v in &mut f {
                    *v = f64::from(f32::from_le_bytes(r.array()?));
                }
                let port_status = u32::from_le_bytes(r.array()?);
                let frame = u32::from_le_bytes(r.array()?);
                ToolSample::ok(
                    handle,
                    [f[0], f[1], f[2], f[3]],
                    [f[4], f[5], f[6]],
                    f[7],
                    port_status,
                    frame,
                )
            }
            0x02 => {
                let port_status = u32::from_le_bytes(r.array()?);
                let frame = u32::from_le_bytes(r.array()?);
                ToolSample::missing(handle, port_status, frame)
            }
            0x04 => ToolSample::disabled(handle),
            _ => return None,
        };
        rec.push(tool).ok()?;
    }
    let _system_status: [u8; 2] = r.array()?;
    (r.pos == body.len()).then_some(rec)
}

/// Decodes a complete TX reply (text, CRC, CR) into a frame record, without allocating.
pub fn parse_tx(reply: &[u8], log_time: u64) -> Option<FrameRecord> {
    // Text without the 4 CRC digits and the CR.
    let text = reply.get(..reply.len().checked_sub(5)?)?;
    let mut r = Reader { b: text, pos: 0 };
    let n = r.hex(2)?;
    let mut rec = FrameRecord::new(log_time);
    for _ in 0..n {
        let handle = u8::try_from(r.hex(2)?).ok()?;
        let tool = if r.eat(b"MISSING") {
            let port_status = r.hex(8)?;
            let frame = r.hex(8)?;
            ToolSample::missing(handle, port_status, frame)
        } else if r.eat(b"DISABLED") {
            ToolSample::disabled(handle)
        } else if r.eat(b"UNOCCUPIED") {
            ToolSample::unoccupied(handle)
        } else {
            let pose: [u8; POSE_TEXT_LEN] = r.array()?;
            let (q, t) = parse_pose_text(&pose)?;
            let err: [u8; Q_WIDTH] = r.array()?;
            let rms = emcal_ndi::codec::tx::parse_fixed(&err, Q_SCALE)?;
            let port_status = r.hex(8)?;
            let frame = r.hex(8)?;
            ToolSample::ok(handle, q, t, rms, port_status, frame)
        };
        if !r.eat(b"\n") {
            return None;
        }
        rec.push(tool).ok()?;
    }
    let _system_status = r.hex(4)?;
    (r.pos == text.len()).then_some(rec)
}

// The TX pose text layout this parser relies on.
const _: () = assert!(POSE_TEXT_LEN == 4 * Q_WIDTH + 3 * T_WIDTH);

struct Reader<'a> {
    b: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn array<const N: usize>(&mut self) -> Option<[u8; N]> {
        let s = self.b.get(self.pos..self.pos.checked_add(N)?)?;
        self.pos += N;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Some(a)
    }
    fn u8(&mut self) -> Option<u8> {
        Some(self.array::<1>()?[0])
    }
    fn hex(&mut self, n: usize) -> Option<u32> {
        let s = self.b.get(self.pos..self.pos.checked_add(n)?)?;
        let mut v = 0u32;
        for &c in s {
            v = v.checked_mul(16)? + char::from(c).to_digit(16)?;
        }
        self.pos += n;
        Some(v)
    }
    fn eat(&mut self, s: &[u8]) -> bool {
        let end = self.pos + s.len();
        if self.b.get(self.pos..end) == Some(s) {
            self.pos = end;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests;
