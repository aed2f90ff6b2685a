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
//! - Device → client: with a calibration, a BX/TX reply goes through the [`PoseRewriter`], which
//!   holds it whole (a fixed buffer) until its CRC is known: with a right CRC the corrected reply
//!   goes out, with a wrong one the device's bytes go out byte-exact (counted, only in the serial
//!   log). Every other byte goes out as it arrives. The rewriter's callback is the only place a pose is corrected ([`correct_tool`]); it leaves
//!   each ok tool's outcome and corrected pose in a fixed per-reply buffer ([`Fixes`]). A
//!   [`ReplyFramer`] fed the same bytes marks the end of each reply. A BX reply is decoded once,
//!   by the rewriter as it holds it (or, without a calibration, observes it as it passes): its
//!   handles fill the raw record as they are parsed; a TX frame with a right CRC is decoded by
//!   emcal_ndi's allocation-free `tx::visit` into it. The corrected record is the raw one with
//!   the callback's results ([`crate::records`]).
//!   `COMM`'s `OKAY` switches the device port, a `RESETBE6F` (or the reply to `RESET`) puts it
//!   back to 9600.
//! - A client break (inferred by the loop) is answered locally with `RESETBE6F`; the device is brought
//!   back to 9600 gently: `RESET 0`, else `COMM 00000` at its current rate, and a real break only if
//!   neither is answered. Client bytes that arrive meanwhile wait and are forwarded afterwards
//!   (the `restore` submodule).

use std::io;
use std::time::{Duration, Instant};

use emcal_log::{Event, FrameRecord, Port, SerialDirection};
use emcal_math::correction::Corrector;
use emcal_math::field::ExpectedErrorModel;
use emcal_ndi::codec::bx::BxHandle;
use emcal_ndi::codec::okay::{ErrorReply, OKAY_BYTES};
use emcal_ndi::codec::tx;
use emcal_ndi::rewrite::MAX_HELD;
use emcal_ndi::{
    CommandHead, PoseRewriter, ReplyEvent, ReplyExpectation, ReplyFramer, ReplyKind, RewriteFormat,
    ToolVisitor,
};

pub use crate::latency::LatencyHistogram;
use crate::monitor::{Monitor, MonitorOptions};
use crate::policy::{CorrectStats, Selection, correct_tool};
use crate::records::{Fixes, RecordBuilder, bx_tool, tx_tool};
use restore::Restore;

mod restore;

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
/// Port status bit 7, "partially out of volume": set on corrected tools while the distortion alarm
/// lasts, with `--flag-distortion`.
pub const PARTIALLY_OUT_OF_VOLUME: u32 = 0x80;
/// The default 9600 baud after any reset.
pub const DEFAULT_BAUD: u32 = 9600;
/// Device silence after which the bytes the rewriter still holds (a reply cut short: a byte lost
/// on the line) go to the client unchanged, as a cable would have delivered them. Longer than any
/// pause inside a reply of a working device; a new command flushes them at once.
pub const HELD_FLUSH_QUIET: Duration = Duration::from_millis(100);
/// A reply outstanding without a byte for this long no longer holds back a client's break.
pub const STALLED_REPLY: Duration = Duration::from_secs(1);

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

/// A [`RelayIo`] that discards everything but counts it (benchmarks, allocation tests); its wall
/// clock stands at 0.
#[derive(Debug, Clone, Copy, Default)]
pub struct NullIo {
    /// Bytes written to the client.
    pub client_bytes: u64,
    /// Bytes written to the device.
    pub device_bytes: u64,
    /// Frames logged (raw).
    pub frames: u64,
    /// Frames logged with a correction.
    pub corrected_frames: u64,
}

impl RelayIo for NullIo {
    fn to_device(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.device_bytes += bytes.len() as u64;
        Ok(())
    }
    fn to_client(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.client_bytes += bytes.len() as u64;
        Ok(())
    }
    fn set_device_baud(&mut self, _bps: u32) -> io::Result<()> {
        Ok(())
    }
    fn device_break(&mut self) -> io::Result<()> {
        Ok(())
    }
    fn frame(&mut self, _raw: &FrameRecord, corrected: Option<&FrameRecord>) {
        self.frames += 1;
        self.corrected_frames += u64::from(corrected.is_some());
    }
    fn serial(&mut self, _direction: SerialDirection, _log_time: u64, _bytes: &[u8]) {}
    fn event(&mut self, _log_time: u64, _event: Event) {}
    fn device_version(&mut self, _text: &str) {}
    fn wall_ns(&self) -> u64 {
        0
    }
}

/// Options of the relay.
#[derive(Debug, Clone)]
pub struct RelayOptions {
    /// Baud rates the device port can do; a `COMM` to any other is refused with `ERROR06`.
    pub device_bauds: Vec<u32>,
    /// Drop client bytes while the client's pty baud differs from the device port's (as a wire).
    pub check_client_baud: bool,
    /// Which tools to correct, and which are 5DOF sensors (the one [`Selection`] of
    /// [`correct_tool`]).
    pub selection: Selection,
    /// The distortion monitor (`--monitor`), fed every corrected frame.
    pub monitor: Option<MonitorOptions>,
    /// While its alarm lasts, set the partially-out-of-volume bit on corrected tools.
    pub flag_distortion: bool,
    /// The calibration's expected error, set on every corrected tool of the corrected record.
    pub expected: Option<ExpectedErrorModel>,
}

impl Default for RelayOptions {
    fn default() -> Self {
        RelayOptions {
            device_bauds: vec![
                9600, 14_400, 19_200, 38_400, 57_600, 115_200, 230_400, 921_600,
            ],
            check_client_baud: true,
            selection: Selection::default(),
            monitor: None,
            flag_distortion: false,
            expected: None,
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
    /// Sets [`RelayOptions::selection`].
    pub fn with_selection(mut self, selection: Selection) -> Self {
        self.selection = selection;
        self
    }
    /// Sets [`RelayOptions::monitor`] and [`RelayOptions::flag_distortion`].
    pub fn with_monitor(mut self, monitor: Option<MonitorOptions>, flag_distortion: bool) -> Self {
        self.monitor = monitor;
        self.flag_distortion = flag_distortion;
        self
    }
    /// Sets [`RelayOptions::expected`].
    pub fn with_expected(mut self, expected: Option<ExpectedErrorModel>) -> Self {
        self.expected = expected;
        self
    }
}

/// The outstanding command, as far as the relay cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pending {
    None,
    Bx,
    Tx,
    /// BX or TX asking for a layout other than transforms alone (reply options beyond
    /// 0x0001/0x0800, e.g. Polaris tool info or marker positions): passed through byte-exact.
    OtherLayout,
    Comm(u32),
    Ver0,
    Reset,
    Other,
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
    /// Tools of logged replies beyond the record's capacity (the first 16 of a reply are logged;
    /// the wire carries all of them).
    pub dropped_tools: u64,
    /// BX/TX replies whose command asked for another layout than transforms alone (reply options
    /// other than 0x0001 and 0x0801): forwarded byte-exact, uncorrected, only in the serial log.
    pub other_layout_replies: u64,
    /// BX/TX replies with a right CRC that do not decode as transforms: forwarded as they came
    /// (the rewriter stops at the first field it cannot parse), only in the serial log.
    pub undecoded_replies: u64,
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
    /// The correction callback's results for the reply in flight.
    fixes: Fixes,
    /// The raw and corrected records of the reply in flight, reused (never a whole record
    /// written or copied per reply): a BX reply's raw tools come from the rewriter's parse.
    raw_record: RecordBuilder,
    corrected_record: FrameRecord,
    out: Vec<u8>,
    device_baud: u32,
    restore: Option<Restore>,
    held_client: Vec<u8>,
    stats: RelayStats,
    latency: LatencyHistogram,
    /// When a command last went to the device or device bytes last came.
    last_activity: Option<Instant>,
    /// The distortion monitor, with `--monitor`.
    monitor: Option<Monitor>,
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
            selection: options.selection.clone(),
            monitor: options.monitor.map(Monitor::new),
            options,
            corrector,
            cmd: [0; MAX_COMMAND],
            cmd_len: 0,
            pending: Pending::None,
            framer: ReplyFramer::new(),
            rewriter: PoseRewriter::new(),
            fixes: Fixes::default(),
            raw_record: RecordBuilder::new(0),
            corrected_record: FrameRecord::new(0),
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

    /// The distortion monitor, with `--monitor`.
    pub fn monitor(&self) -> Option<&Monitor> {
        self.monitor.as_ref()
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
        self.restore
            .map(|r| r.deadline)
            .or_else(|| self.held_deadline())
    }

    /// When the bytes the rewriter holds go out if the device stays quiet.
    fn held_deadline(&self) -> Option<Instant> {
        if self.rewriter.held() == 0 {
            return None;
        }
        self.last_activity.map(|t| t + HELD_FLUSH_QUIET)
    }

    /// Writes the bytes the rewriter still holds to the client, unchanged (the reply was cut
    /// short, or its rest comes late); the rest of that reply passes through unchanged.
    fn flush_held<I: RelayIo>(&mut self, io: &mut I) -> io::Result<()> {
        if self.rewriter.held() == 0 {
            return Ok(());
        }
        let n = self
            .rewriter
            .flush(&mut self.out)
            .map_err(|e| io::Error::other(format!("pose rewriter: {e}")))?;
        let bytes = self.out.get(..n).unwrap_or(&[]);
        if !bytes.is_empty() {
            io.to_client(bytes)?;
            io.serial(SerialDirection::ToClient, io.wall_ns(), bytes);
        }
        Ok(())
    }

    /// The rate the device port is at now (the last COMM the device accepted, or 9600).
    pub fn device_baud(&self) -> u32 {
        self.device_baud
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
            // Held bytes were meant for the client that left (a closed port reads nothing).
            self.rewriter.discard();
        }
    }

    fn reset_framing(&mut self) {
        self.pending = Pending::None;
        self.framer.cancel();
        while !matches!(self.framer.next_event(), ReplyEvent::NeedMore) {}
        // Bytes held from a reply cut short (the device vanished inside it) are kept: they go to
        // the client before its next command, unchanged.
        self.rewriter.start(RewriteFormat::Passthrough);
        self.fixes.clear();
        self.raw_record.reset(0);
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
            let reply = ErrorReply(0x06).to_array();
            io.to_client(&reply)?;
            io.serial(SerialDirection::ToClient, io.wall_ns(), &reply);
            return Ok(());
        }
        // What a reply cut short left held goes out before the next command (never glued to the
        // next reply).
        self.flush_held(io)?;
        io.to_device(cmd)?;
        io.serial(SerialDirection::ToDevice, io.wall_ns(), cmd);
        self.last_activity = Some(Instant::now());
        self.stats.commands += 1;
        self.pending = pending;
        self.framer.expect(expectation);
        // Without a calibration nothing is rewritten, so nothing is held: a BX reply is only
        // parsed as it passes, for the log.
        if self.corrector.is_some() {
            self.rewriter.start(format);
        } else {
            self.rewriter.observe(format);
        }
        let alarm = self.monitor.as_ref().is_some_and(Monitor::alarm);
        let flags = if alarm && self.options.flag_distortion {
            PARTIALLY_OUT_OF_VOLUME
        } else {
            0
        };
        self.rewriter.set_status_flags(flags);
        self.fixes.clear();
        self.raw_record.reset(0);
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
                    selection,
                    fixes,
                    raw_record,
                    ..
                } = self;
                let mut visit = Visit {
                    corrector: corrector.as_ref(),
                    selection,
                    fixes,
                    raw: raw_record,
                };
                rewriter
                    .push(chunk, out, &mut visit)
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
        match pending {
            Pending::Bx | Pending::Tx | Pending::OtherLayout if !crc_ok => {
                self.stats.bad_crc_replies += 1;
            }
            Pending::OtherLayout => self.stats.other_layout_replies += 1,
            Pending::Bx | Pending::Tx => self.log_frame(pending, kind, log_time, io),
            Pending::Comm(bps) if self.framer.frame() == OKAY_BYTES => {
                // The device switches right after its OKAY: so do we.
                self.switch_baud(bps, io)?;
            }
            Pending::Ver0 if crc_ok => {
                let frame = self.framer.frame();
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

    /// A BX/TX reply with a right CRC, into the log: its raw record (a BX reply's filled by the
    /// rewriter's parse, a TX reply decoded here); the corrected one takes the rewriter callback's
    /// results. A reply that does not decode is not logged as a frame.
    fn log_frame<I: RelayIo>(
        &mut self,
        pending: Pending,
        kind: ReplyKind,
        log_time: u64,
        io: &mut I,
    ) {
        let frame = self.framer.frame();
        let raw = &mut self.raw_record;
        let decoded = match (pending, kind) {
            // The rewriter parsed it as it came (its tools are in the record); the framer checked
            // its CRC (`crc_ok`).
            (Pending::Bx, ReplyKind::Binary) => {
                raw.set_log_time(log_time);
                self.rewriter.bx_decoded()
            }
            (Pending::Tx, ReplyKind::Ascii) => {
                raw.reset(log_time);
                tx::visit(frame, |h| raw.push(tx_tool(&h))).is_ok()
            }
            _ => false,
        };
        if !decoded {
            if kind != ReplyKind::Ascii || !self.framer.frame().starts_with(b"ERROR") {
                self.stats.undecoded_replies += 1;
            }
            return;
        }
        let raw = self.raw_record.record();
        self.stats.frames += 1;
        self.stats.dropped_tools += self.raw_record.dropped() as u64;
        if self.corrector.is_some() {
            let corrected = &mut self.corrected_record;
            self.fixes
                .corrected_into(raw, corrected, &mut self.stats.correction);
            if let Some(m) = &self.options.expected {
                crate::expected::annotate(raw, corrected, m);
            }
            io.frame(raw, Some(corrected));
            watch(&mut self.monitor, corrected, log_time, io);
        } else {
            io.frame(raw, None);
            watch(&mut self.monitor, raw, log_time, io);
        }
    }
}

/// The rewriter's callbacks for one chunk of device bytes: the one place a pose is corrected
/// (for the wire, and via `fixes` the log) and where a BX reply's raw tools are logged from.
struct Visit<'a> {
    corrector: Option<&'a Corrector>,
    selection: &'a Selection,
    fixes: &'a mut Fixes,
    raw: &'a mut RecordBuilder,
}

impl ToolVisitor for Visit<'_> {
    #[inline]
    fn correct(&mut self, handle: u8, indicator: f64, q: &mut [f64; 4], t: &mut [f64; 3]) -> bool {
        let Some(c) = self.corrector else {
            return false;
        };
        let outcome = correct_tool(c, self.selection, handle, indicator, q, t);
        self.fixes.push(handle, outcome, *q, *t);
        outcome.moves_pose()
    }

    #[inline]
    fn bx_handle(&mut self, handle: &BxHandle) {
        self.raw.push(bx_tool(handle));
    }
}

/// Feeds the monitor one frame; an alarm raised or cleared is an event.
fn watch<I: RelayIo>(
    monitor: &mut Option<Monitor>,
    frame: &FrameRecord,
    log_time: u64,
    io: &mut I,
) {
    if let Some(m) = monitor.as_mut()
        && let Some(change) = m.feed(frame)
    {
        io.event(log_time, change.event(m.options().spec));
    }
}

/// What a command is, by its name (the leading `[A-Za-z0-9]` run, any case). Whitespace and LF in
/// front of the name are skipped: a client that ends its commands with CR LF puts the LF in front
/// of its next command (the bytes are forwarded as sent; only the classification skips it).
fn classify(cmd: &[u8]) -> (Pending, ReplyExpectation, RewriteFormat) {
    let start = cmd
        .iter()
        .position(|b| !matches!(b, b'\n' | b' ' | b'\t'))
        .unwrap_or(cmd.len());
    let cmd = cmd.get(start..).unwrap_or_default();
    let head = CommandHead::of(cmd);
    let pose = head.is("BX") || head.is("TX");
    if pose && !transforms_only(cmd, head.name.len()) {
        return (
            Pending::OtherLayout,
            head.reply_expectation(),
            RewriteFormat::Passthrough,
        );
    }
    let pending = if head.is("BX") {
        Pending::Bx
    } else if head.is("TX") {
        Pending::Tx
    } else if head.is("COMM") {
        // The first parameter character is the baud code (COMM:50000 or COMM 50000).
        head.comm_baud()
            .map_or(Pending::Other, |b| Pending::Comm(b.bits_per_second()))
    } else if head.is("VER") && head.params.first() == Some(&b'0') {
        Pending::Ver0
    } else if head.is("RESET") {
        Pending::Reset
    } else {
        Pending::Other
    };
    (pending, head.reply_expectation(), head.rewrite_format())
}

/// The reply option of a BX/TX command (`name_len` bytes of name first), or `None` when its
/// parameters cannot be read. `BX:<opt><crc>`, `BX <opt>`; `BX:<crc>` and `BX ` ask for the
/// default 0x0001.
fn reply_option(cmd: &[u8], name_len: usize) -> Option<u16> {
    let rest = cmd.get(name_len + 1..).unwrap_or_default();
    let digits = rest.iter().take_while(|b| b.is_ascii_hexdigit()).count();
    let ends = |n: usize| matches!(rest.get(n), None | Some(b'\r'));
    let option = match (cmd.get(name_len), digits) {
        (None | Some(b'\r'), _) => return Some(0x0001),
        (Some(b':'), 4) | (Some(b' '), 0) if ends(digits) => return Some(0x0001),
        (Some(b':'), 8) | (Some(b' '), 4) if ends(digits) => rest.get(..4)?,
        _ => return None,
    };
    u16::from_str_radix(std::str::from_utf8(option).ok()?, 16).ok()
}

/// Whether a BX/TX command asks for transforms alone (reply option 0x0001, optionally with
/// 0x0800 "report all"), the one layout the rewriter and the decoders read.
fn transforms_only(cmd: &[u8], name_len: usize) -> bool {
    reply_option(cmd, name_len).is_some_and(|o| o & 0x0001 != 0 && o & !0x0801 == 0)
}

#[cfg(test)]
mod tests;
