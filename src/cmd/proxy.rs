//! `emcal proxy`: the transparent correcting proxy between an NDI Aurora and navigation software
//! (`interfaces.md`, "emcal proxy"; ndi-protocol.md §8).
//!
//! One thread runs the I/O loop: `poll` on the client's pty master, the device port and an
//! inotify watch of the pty slave (client opens and closes), with a short timeout for the timers.
//! What the ports give goes to the sans-IO [`Relay`], which forwards, corrects and frames; logging
//! goes through a [`BackgroundWriter`] (bounded queue, never blocks, drops counted). The device may
//! vanish (unplugged, virtual device restarted): that is a gap, logged, and the port is reopened when
//! its path returns (`--device-timeout` ends the wait). SIGINT/SIGTERM finalise the log and print a
//! summary on stdout.

use std::io::Write as _;
use std::os::fd::{AsFd, BorrowedFd};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail};
use emcal_log::{
    BackgroundOptions, BackgroundWriter, CALIBRATION_ATTACHMENT, CALIBRATION_MEDIA_TYPE, Event,
    FrameRecord, FrameTopic, LogOptions, LogWriter, Port, SESSION_METADATA, SerialDirection,
    SessionInfo,
};
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
use nix::sys::inotify::{AddWatchFlags, InitFlags, Inotify};

use crate::data::parse_handle;
use crate::io::pty::{BreakDetector, Packet, Pty};
use crate::io::serial::{DevicePort, DeviceRead};
use emcal_proxy::relay::{DEFAULT_BAUD, Relay, RelayIo, RelayOptions};

/// Flags of `emcal proxy`.
#[derive(Debug, clap::Args)]
pub struct ProxyArgs {
    /// The device's serial port (e.g. /dev/ttyUSB0, or the link of `emcal sim`).
    #[arg(long, value_name = "PATH")]
    pub device: PathBuf,
    /// Where to put the symlink to the pty that clients open instead of the device (a stale
    /// symlink there is replaced; any other existing file is refused).
    #[arg(long, value_name = "PATH")]
    pub link: PathBuf,
    /// Calibration file made by `emcal fit`; without it the proxy is a transparent logger.
    #[arg(long, value_name = "FILE")]
    pub calib: Option<PathBuf>,
    /// Record raw and corrected frames, serial bytes and events to this MCAP file.
    #[arg(long, value_name = "FILE.mcap")]
    pub log: Option<PathBuf>,
    /// Baud rates the device port supports (comma-separated bit/s); a COMM to another rate is
    /// refused with ERROR06. Default: the COMM rates the port accepts.
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub device_bauds: Vec<u32>,
    /// Exit after this many seconds without the device (at start or after it vanished).
    /// Default: wait for ever.
    #[arg(long, value_name = "S")]
    pub device_timeout: Option<f64>,
    /// Give this group read/write access to the client pty (mode 0660); default: mode 0600.
    #[arg(long, value_name = "GROUP")]
    pub link_group: Option<String>,
    /// Use the calibration even if it was made for another device (serial number of VER 0).
    #[arg(long)]
    pub force_device: bool,
    /// Correct only these tools (comma-separated hex handles, e.g. 0A,0B); others pass raw.
    #[arg(long, value_name = "HANDLES", value_delimiter = ',', value_parser = parse_handle)]
    pub tools: Vec<u8>,
    /// Forward client commands even while the client's pty baud differs from the device's (a
    /// real line would garble them; by default they are not forwarded).
    #[arg(long)]
    pub ignore_client_baud: bool,
}

/// One `poll` waits at most this long (bounds the reaction to a stop request).
const POLL_SLICE: Duration = Duration::from_millis(20);
/// A write to the client gives up (drops the rest, as a line would) after this.
const CLIENT_WRITE_TIMEOUT: Duration = Duration::from_secs(2);
/// How often a vanished device's path is tried.
const REOPEN_INTERVAL: Duration = Duration::from_millis(200);
/// How long the start-up `VER 0` query waits for the device.
const QUERY_TIMEOUT: Duration = Duration::from_millis(1000);

/// Runs `emcal proxy` until SIGINT/SIGTERM.
pub fn run(args: ProxyArgs) -> anyhow::Result<ExitCode> {
    if let Some(s) = args.device_timeout
        && !(s.is_finite() && s >= 0.0)
    {
        bail!("--device-timeout must be a number of seconds ≥ 0, not {s}");
    }
    let device_timeout = args.device_timeout.map(Duration::from_secs_f64);
    crate::io::pty::check_link_arg(&args.link)?;
    let group = match &args.link_group {
        Some(g) => Some(group_id(g)?),
        None => None,
    };

    let calibration = match &args.calib {
        Some(path) => {
            let c = crate::calibfile::load(path)?;
            let text = std::fs::read(path)
                .with_context(|| format!("reading the calibration file {}", path.display()))?;
            Some((c, text))
        }
        None => None,
    };
    let corrector = match &calibration {
        Some((c, _)) => Some(crate::calibfile::corrector(c, false)?),
        None => None,
    };
    let calib_serial = calibration
        .as_ref()
        .and_then(|(c, _)| c.device.serial.clone());

    let stop = crate::io::pty::stop_on_signals()?;

    // The device, before any client: wait for it, check who it is.
    let started = Instant::now();
    let mut device = loop {
        match DevicePort::open(&args.device, DEFAULT_BAUD) {
            Ok(d) => break d,
            Err(e) => {
                if device_timeout.is_some_and(|t| started.elapsed() >= t) {
                    return Err(e.context("the device did not appear within --device-timeout"));
                }
                if stop.load(Ordering::SeqCst) {
                    return Ok(ExitCode::from(130));
                }
                tracing::debug!("waiting for the device: {e:#}");
                std::thread::sleep(REOPEN_INTERVAL);
            }
        }
    };
    let mut info = SessionInfo {
        emcal_version: Some(env!("CARGO_PKG_VERSION").to_owned()),
        calibration_sha256: calibration.as_ref().map(|(c, _)| c.sha256.clone()),
        ..SessionInfo::default()
    };
    let device_bauds = if args.device_bauds.is_empty() {
        device.supported_bauds()
    } else {
        args.device_bauds.clone()
    };
    match find_device(&mut device, &device_bauds) {
        Some(text) => {
            info.device_serial = crate::data::serial_from_text(&text);
            info.device_version = Some(text);
            if calibration.is_some() {
                check_device(
                    calib_serial.as_deref(),
                    info.device_serial.as_deref(),
                    args.force_device,
                )?;
            }
        }
        None => tracing::warn!(
            "the device did not answer VER 0 at any rate; its serial number is checked against \
             the calibration when a client asks for VER 0"
        ),
    }
    tracing::info!("device bauds: {device_bauds:?}");

    let log = match &args.log {
        Some(path) => {
            let writer = LogWriter::create(path, LogOptions::default())
                .with_context(|| format!("cannot create the log {}", path.display()))?;
            let bg = BackgroundWriter::spawn(writer, BackgroundOptions::default())
                .context("cannot start the log writer")?;
            bg.try_metadata(SESSION_METADATA, info.to_map());
            if let Some((_, text)) = &calibration {
                bg.try_attachment(
                    wall_ns(),
                    CALIBRATION_ATTACHMENT,
                    CALIBRATION_MEDIA_TYPE,
                    text.clone(),
                );
            }
            bg.try_event(wall_ns(), Event::SessionStarted);
            Some(bg)
        }
        None => None,
    };

    let pty = Pty::open()?;
    set_slave_access(pty.slave_path(), group)?;
    let watch = SlaveWatch::new(pty.slave_path());
    if watch.is_none() {
        tracing::warn!("cannot watch the pty for client opens/closes; they will not be logged");
    }
    let guard = pty.publish(&args.link)?;
    tracing::info!(
        "link {} -> {}",
        guard.path().display(),
        guard.target().display()
    );
    {
        let mut out = std::io::stdout().lock();
        writeln!(out, "ready {}", args.link.display())?;
        out.flush()?;
    }

    let options = RelayOptions::default()
        .with_device_bauds(device_bauds)
        .with_check_client_baud(!args.ignore_client_baud)
        .with_tools(args.tools.clone());
    let mut relay = Relay::new(options, corrector, DEFAULT_BAUD);
    let mut state = Session {
        calib_serial,
        force_device: args.force_device,
        info,
        version_seen: None,
        client_drops: 0,
    };
    let outcome = IoLoop::new(
        &args,
        &pty,
        device,
        &mut relay,
        log.as_ref(),
        watch.as_ref(),
        &mut state,
    )
    .run(&stop, device_timeout);
    drop(guard);

    if let Some(bg) = &log {
        bg.try_event(wall_ns(), Event::SessionStopped);
    }
    let log_stats = match log {
        Some(bg) => Some(bg.finish().context("finishing the log")?),
        None => None,
    };
    print_summary(&relay, log_stats, state.client_drops)?;
    outcome?;
    Ok(ExitCode::SUCCESS)
}

/// What the loop learns about the session.
struct Session {
    calib_serial: Option<String>,
    force_device: bool,
    info: SessionInfo,
    version_seen: Option<String>,
    client_drops: u64,
}

/// The I/O loop: `poll` on the pty master, the device port and the slave watch, then one method
/// per step of a turn. Buffers are allocated once.
struct IoLoop<'a> {
    args: &'a ProxyArgs,
    pty: &'a Pty,
    relay: &'a mut Relay,
    log: Option<&'a BackgroundWriter>,
    watch: Option<&'a SlaveWatch>,
    session: &'a mut Session,
    breaks: BreakDetector,
    client_buf: Vec<u8>,
    device_buf: Vec<u8>,
    /// Clients that have the pty slave open.
    openers: i64,
    /// The device port, or `None` since `gone_since`.
    dev: Option<DevicePort>,
    gone_since: Instant,
    last_try: Instant,
    /// The device port failed during this turn.
    failure: Option<std::io::Error>,
}

impl<'a> IoLoop<'a> {
    fn new(
        args: &'a ProxyArgs,
        pty: &'a Pty,
        device: DevicePort,
        relay: &'a mut Relay,
        log: Option<&'a BackgroundWriter>,
        watch: Option<&'a SlaveWatch>,
        session: &'a mut Session,
    ) -> Self {
        IoLoop {
            args,
            pty,
            relay,
            log,
            watch,
            session,
            breaks: BreakDetector::new(),
            client_buf: vec![0u8; 4096],
            device_buf: vec![0u8; 4096],
            openers: 0,
            dev: Some(device),
            gone_since: Instant::now(),
            last_try: Instant::now(),
            failure: None,
        }
    }

    /// Turns until `stop`; an error ends the session (the device gone beyond `device_timeout`,
    /// the pty or `poll` failing).
    fn run(&mut self, stop: &AtomicBool, device_timeout: Option<Duration>) -> anyhow::Result<()> {
        while !stop.load(Ordering::SeqCst) {
            self.wait()?;
            self.client_events();
            self.reopen_device(device_timeout)?;
            self.failure = None;
            self.client_bytes()?;
            self.device_bytes();
            if let Some(text) = self.session.version_seen.take() {
                on_version(self.relay, self.log, self.session, text);
            }
            self.timers();
            self.device_failure();
        }
        Ok(())
    }

    /// Waits for any of the three fds, at most until the next timer.
    fn wait(&mut self) -> anyhow::Result<()> {
        let now = Instant::now();
        let mut wait = POLL_SLICE;
        for d in [self.breaks.deadline(), self.relay.deadline()]
            .into_iter()
            .flatten()
        {
            wait = wait.min(d.saturating_duration_since(now));
        }
        let ms = u16::try_from(wait.as_millis()).unwrap_or(u16::MAX);
        // Fixed slots (no allocation per turn): an absent fd is stood in for by the master.
        let master = self.pty.master_fd();
        let mut fds = [
            PollFd::new(master, PollFlags::POLLIN),
            PollFd::new(
                self.dev.as_ref().map_or(master, DevicePort::fd),
                PollFlags::POLLIN,
            ),
            PollFd::new(self.watch.map_or(master, SlaveWatch::fd), PollFlags::POLLIN),
        ];
        match poll(&mut fds, PollTimeout::from(ms)) {
            Ok(_) | Err(nix::errno::Errno::EINTR) => Ok(()),
            Err(e) => Err(anyhow::Error::from(e).context("poll")),
        }
    }

    /// Client opens and closes of the pty slave, in order (a close and the next open may come in
    /// one batch).
    fn client_events(&mut self) {
        let Some(w) = self.watch else { return };
        let (relay, log, openers) = (&mut *self.relay, self.log, &mut self.openers);
        w.read_events(|opened| {
            if opened {
                *openers += 1;
                if *openers == 1 {
                    tracing::info!("client connected");
                    relay.client_changed();
                    if let Some(l) = log {
                        l.try_event(wall_ns(), Event::ClientConnected);
                    }
                }
            } else {
                *openers = (*openers - 1).max(0);
                if *openers == 0 {
                    tracing::info!("client disconnected");
                    if let Some(l) = log {
                        l.try_event(wall_ns(), Event::ClientDisconnected);
                    }
                }
            }
        });
    }

    /// Device gone: tries to reopen it now and then; gone beyond `device_timeout` is an error.
    fn reopen_device(&mut self, device_timeout: Option<Duration>) -> anyhow::Result<()> {
        if self.dev.is_some() || self.last_try.elapsed() < REOPEN_INTERVAL {
            return Ok(());
        }
        self.last_try = Instant::now();
        match DevicePort::open(&self.args.device, DEFAULT_BAUD) {
            Ok(d) => {
                let gap = self.gone_since.elapsed();
                tracing::info!("device back after {:.1} s", gap.as_secs_f64());
                self.dev = Some(d);
                self.relay.device_reopened(DEFAULT_BAUD);
                if let Some(l) = self.log {
                    l.try_event(
                        wall_ns(),
                        Event::DeviceReconnected {
                            port: Port::Aurora,
                            gap_ns: u64::try_from(gap.as_nanos()).unwrap_or(u64::MAX),
                        },
                    );
                }
                Ok(())
            }
            Err(e) if device_timeout.is_some_and(|t| self.gone_since.elapsed() >= t) => Err(e
                .context(format!(
                    "the device was gone for more than --device-timeout {} s",
                    self.args.device_timeout.unwrap_or(0.0)
                ))),
            Err(_) => Ok(()),
        }
    }

    /// Client bytes and line-control packets (breaks) from the pty master.
    fn client_bytes(&mut self) -> anyhow::Result<()> {
        loop {
            let packet = self
                .pty
                .read_packet(&mut self.client_buf)
                .context("read from the pty master")?;
            match packet {
                Packet::Empty => return Ok(()),
                Packet::Control(ctrl) => self.breaks.on_control(ctrl, Instant::now()),
                Packet::Data(bytes) => {
                    self.breaks.on_data();
                    let Some(d) = self.dev.as_mut().filter(|_| self.failure.is_none()) else {
                        // No device: the bytes go nowhere, as on an unplugged line.
                        if let Some(l) = self.log {
                            l.try_serial(SerialDirection::FromClient, wall_ns(), bytes);
                        }
                        continue;
                    };
                    let baud = self.pty.client_line().ok().and_then(|l| l.baud);
                    let mut io = ProxyIo::new(d, self.pty, self.log, self.session);
                    if let Err(e) = self.relay.on_client_bytes(bytes, baud, &mut io) {
                        self.failure = Some(e);
                    }
                }
            }
        }
    }

    /// Device bytes, until the port has nothing more or fails.
    fn device_bytes(&mut self) {
        while self.failure.is_none() {
            let Some(d) = self.dev.as_mut() else { return };
            match d.read(&mut self.device_buf) {
                Ok(DeviceRead::Data(n)) => {
                    let read_at = Instant::now();
                    let bytes = self.device_buf.get(..n).unwrap_or(&[]);
                    let mut io = ProxyIo::new(d, self.pty, self.log, self.session);
                    if let Err(e) = self.relay.on_device_bytes(bytes, read_at, &mut io) {
                        self.failure = Some(e);
                    }
                }
                Ok(DeviceRead::Empty) => return,
                Ok(DeviceRead::Gone) => {
                    self.failure = Some(std::io::Error::other("the port went away"));
                }
                Err(e) => self.failure = Some(e),
            }
        }
    }

    /// Timers: an inferred client break, the steps of a device reset.
    fn timers(&mut self) {
        let Some(d) = self.dev.as_mut().filter(|_| self.failure.is_none()) else {
            // Nothing to reset without a device.
            let _ = self.breaks.poll(Instant::now(), true);
            return;
        };
        let now = Instant::now();
        let mut io = ProxyIo::new(d, self.pty, self.log, self.session);
        let r = if self.breaks.poll(now, self.relay.device_busy()) {
            tracing::info!(
                "client break inferred: answering RESET locally, resetting the device gently"
            );
            self.relay.on_client_break(now, &mut io)
        } else {
            self.relay.poll(now, &mut io)
        };
        if let Err(e) = r {
            self.failure = Some(e);
        }
    }

    /// A port failure this turn: the device is gone until its path returns.
    fn device_failure(&mut self) {
        let Some(e) = self.failure.take() else { return };
        if self.dev.is_none() {
            return;
        }
        tracing::warn!("device lost: {e}; waiting for it to return");
        if let Some(l) = self.log {
            l.try_event(wall_ns(), Event::DeviceLost { port: Port::Aurora });
        }
        self.dev = None;
        self.gone_since = Instant::now();
        self.last_try = Instant::now();
    }
}

/// A `VER 0` reply seen in the session: metadata, and the calibration's device check.
fn on_version(
    relay: &mut Relay,
    log: Option<&BackgroundWriter>,
    session: &mut Session,
    text: String,
) {
    let serial = crate::data::serial_from_text(&text);
    if session.info.device_version.as_deref() != Some(text.as_str()) {
        session.info.device_serial = serial.clone();
        session.info.device_version = Some(text);
        if let Some(l) = log {
            l.try_metadata(SESSION_METADATA, session.info.to_map());
        }
    }
    if relay.corrects()
        && let Err(e) = check_device(
            session.calib_serial.as_deref(),
            serial.as_deref(),
            session.force_device,
        )
    {
        tracing::error!("{e:#}; passing every frame raw from now on");
        relay.disable_correction();
    }
}

/// Refuses a calibration made for another device (unless forced).
fn check_device(calib: Option<&str>, device: Option<&str>, force: bool) -> anyhow::Result<()> {
    match (calib, device) {
        (Some(c), Some(d)) if c != d => {
            if force {
                tracing::warn!(
                    "the calibration was made for device {c}, this is {d}; used anyway (--force-device)"
                );
                Ok(())
            } else {
                bail!(
                    "the calibration was made for device {c}, but this device is {d} \
                     (use --force-device to apply it anyway)"
                )
            }
        }
        _ => Ok(()),
    }
}

/// Before any client: finds the rate the device talks at (9600, else each rate of `bauds`),
/// asking `VER 0`, and brings it back to 9600 with `COMM 00000` if it was left elsewhere (a client
/// starts at 9600). Returns the `VER 0` text (without CRC); the port is at 9600 afterwards.
fn find_device(device: &mut DevicePort, bauds: &[u32]) -> Option<String> {
    let mut rates = vec![DEFAULT_BAUD, 115_200];
    for &b in bauds {
        if !rates.contains(&b) {
            rates.push(b);
        }
    }
    let mut found = None;
    for (i, &rate) in rates.iter().enumerate() {
        if rate != DEFAULT_BAUD && !bauds.contains(&rate) {
            continue;
        }
        if device.set_baud(rate).is_err() {
            continue;
        }
        let timeout = if i == 0 {
            QUERY_TIMEOUT
        } else {
            QUERY_TIMEOUT / 3
        };
        if let Some(line) = ask_line(device, b"VER:065EE\r", timeout)
            && emcal_ndi::ascii_crc_ok(&line)
            && !line.starts_with(b"ERROR")
        {
            let text = line.get(..line.len().saturating_sub(5)).unwrap_or(&[]);
            found = Some((rate, String::from_utf8_lossy(text).into_owned()));
            break;
        }
    }
    let (rate, text) = found?;
    if rate != DEFAULT_BAUD {
        tracing::info!("the device was left at {rate} baud; bringing it back to 9600 (COMM 00000)");
        let ok = ask_line(device, b"COMM:000000084\r", QUERY_TIMEOUT)
            .is_some_and(|l| l == b"OKAYA896\r");
        if !ok {
            tracing::warn!("the device did not accept COMM 00000; a client reset will be needed");
        }
    }
    if device.set_baud(DEFAULT_BAUD).is_err() {
        tracing::warn!("cannot set the device port back to 9600");
    }
    Some(text)
}

/// Writes `cmd` and reads one CR-terminated line for at most `timeout`.
fn ask_line(device: &mut DevicePort, cmd: &[u8], timeout: Duration) -> Option<Vec<u8>> {
    device.write_all(cmd).ok()?;
    let deadline = Instant::now() + timeout;
    let mut got = Vec::new();
    let mut buf = [0u8; 512];
    while Instant::now() < deadline {
        {
            let mut fds = [PollFd::new(device.fd(), PollFlags::POLLIN)];
            let _ = poll(&mut fds, PollTimeout::from(20u16));
        }
        match device.read(&mut buf) {
            Ok(DeviceRead::Data(n)) => got.extend_from_slice(buf.get(..n).unwrap_or(&[])),
            Ok(DeviceRead::Empty) => {}
            _ => return None,
        }
        if let Some(end) = got.iter().position(|&b| b == b'\r') {
            return got.get(..=end).map(<[u8]>::to_vec);
        }
    }
    None
}

/// The relay's view of the ports and the log.
struct ProxyIo<'a> {
    device: &'a mut DevicePort,
    client: &'a Pty,
    log: Option<&'a BackgroundWriter>,
    session: &'a mut Session,
}

impl<'a> ProxyIo<'a> {
    fn new(
        device: &'a mut DevicePort,
        client: &'a Pty,
        log: Option<&'a BackgroundWriter>,
        session: &'a mut Session,
    ) -> Self {
        ProxyIo {
            device,
            client,
            log,
            session,
        }
    }
}

impl RelayIo for ProxyIo<'_> {
    fn to_device(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.device.write_all(bytes)
    }

    fn to_client(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        let n = self.client.write_all(bytes, CLIENT_WRITE_TIMEOUT)?;
        if n < bytes.len() {
            self.session.client_drops += (bytes.len() - n) as u64;
            tracing::warn!(
                "the client did not read; {} reply bytes dropped",
                bytes.len() - n
            );
        }
        Ok(())
    }

    fn set_device_baud(&mut self, bps: u32) -> std::io::Result<()> {
        tracing::debug!("device port to {bps} baud");
        self.device.set_baud(bps)
    }

    fn device_break(&mut self) -> std::io::Result<()> {
        self.device.send_break()
    }

    fn frame(&mut self, raw: &FrameRecord, corrected: Option<&FrameRecord>) {
        if let Some(l) = self.log {
            l.try_frame(FrameTopic::AuroraFrames, *raw);
            if let Some(c) = corrected {
                l.try_frame(FrameTopic::AuroraCorrected, *c);
            }
        }
    }

    fn serial(&mut self, direction: SerialDirection, log_time: u64, bytes: &[u8]) {
        if let Some(l) = self.log {
            l.try_serial(direction, log_time, bytes);
        }
    }

    fn event(&mut self, log_time: u64, event: Event) {
        if let Some(l) = self.log {
            l.try_event(log_time, event);
        }
    }

    fn device_version(&mut self, text: &str) {
        // Rare (VER 0): the loop acts on it after this read.
        self.session.version_seen = Some(text.to_owned());
    }

    fn wall_ns(&self) -> u64 {
        wall_ns()
    }
}

/// Wall-clock ns since the Unix epoch.
fn wall_ns() -> u64 {
    let d = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default();
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// The summary printed at the end.
fn print_summary(
    relay: &Relay,
    log: Option<emcal_log::WriterStats>,
    client_drops: u64,
) -> anyhow::Result<()> {
    let s = relay.stats();
    let c = &s.correction;
    let lat = relay.latency();
    let us = |d: Option<Duration>| d.map_or("-".to_owned(), |d| format!("{}", d.as_micros()));
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "frames seen: {}; tool samples corrected: {}; passed raw: {} outside_box, {} \
         bound_exceeded, {} not_ok, {} not_selected{}",
        s.frames,
        c.corrected,
        c.outside_box,
        c.bound_exceeded,
        c.not_ok,
        c.not_selected,
        if relay.corrects() {
            ""
        } else {
            " (no calibration in use)"
        }
    )?;
    writeln!(
        out,
        "replies: {} ({} BX/TX with a bad CRC, passed on as they were); commands: {}; COMM \
         refused: {}; client resets answered: {}; breaks sent to the device: {}; reply bytes the \
         client did not read: {client_drops}",
        s.replies, s.bad_crc_replies, s.commands, s.refused_comm, s.local_resets, s.device_breaks
    )?;
    match log {
        Some(l) => writeln!(
            out,
            "log records: {} written, {} dropped",
            l.written, l.dropped
        )?,
        None => writeln!(out, "log records: no log")?,
    }
    writeln!(
        out,
        "added latency per reply (µs): p50 {} p99 {} max {} over {} replies",
        us(lat.quantile(0.5)),
        us(lat.quantile(0.99)),
        us((lat.count() > 0).then(|| lat.max())),
        lat.count()
    )?;
    out.flush()?;
    Ok(())
}

/// A group name or number (`--link-group`).
fn group_id(group: &str) -> anyhow::Result<u32> {
    if let Ok(gid) = group.parse::<u32>() {
        return Ok(gid);
    }
    let found = nix::unistd::Group::from_name(group)
        .with_context(|| format!("looking up the group {group}"))?;
    found
        .map(|g| g.gid.as_raw())
        .with_context(|| format!("no group named {group} (--link-group)"))
}

/// Mode 0600 on the pty slave, or 0660 with the group.
fn set_slave_access(slave: &Path, group: Option<u32>) -> anyhow::Result<()> {
    let mode = match group {
        Some(gid) => {
            std::os::unix::fs::chown(slave, None, Some(gid))
                .with_context(|| format!("cannot give {} to group {gid}", slave.display()))?;
            0o660
        }
        None => 0o600,
    };
    std::fs::set_permissions(slave, std::fs::Permissions::from_mode(mode))
        .with_context(|| format!("cannot set the mode of {}", slave.display()))
}

/// An inotify watch of the pty slave: its opens and closes by clients.
struct SlaveWatch {
    inotify: Inotify,
}

impl SlaveWatch {
    fn new(slave: &Path) -> Option<SlaveWatch> {
        let inotify = Inotify::init(InitFlags::IN_NONBLOCK | InitFlags::IN_CLOEXEC).ok()?;
        let mask = AddWatchFlags::IN_OPEN
            | AddWatchFlags::IN_CLOSE_WRITE
            | AddWatchFlags::IN_CLOSE_NOWRITE;
        inotify.add_watch(slave, mask).ok()?;
        Some(SlaveWatch { inotify })
    }

    fn fd(&self) -> BorrowedFd<'_> {
        self.inotify.as_fd()
    }

    /// Calls `f(true)` per open and `f(false)` per close since the last call, in order.
    fn read_events(&self, mut f: impl FnMut(bool)) {
        let closed = AddWatchFlags::IN_CLOSE_WRITE | AddWatchFlags::IN_CLOSE_NOWRITE;
        // Non-blocking: an error (EAGAIN) means nothing more to read.
        while let Ok(events) = self.inotify.read_events() {
            if events.is_empty() {
                break;
            }
            for e in events {
                if e.mask.contains(AddWatchFlags::IN_OPEN) {
                    f(true);
                }
                if e.mask.intersects(closed) {
                    f(false);
                }
            }
        }
    }
}
