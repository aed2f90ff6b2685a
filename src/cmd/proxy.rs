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

use std::ffi::CString;
use std::io::Write as _;
use std::os::fd::{AsFd, AsRawFd, BorrowedFd, FromRawFd, OwnedFd};
use std::os::unix::ffi::OsStrExt;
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

use crate::data::parse_handle;
use crate::io::pty::{BreakDetector, Packet, Pty};
use crate::io::serial::{DevicePort, DeviceRead};
use emcal_ndi::CommSettings;
use emcal_ndi::client::requests::{Ack, Comm, Ver};
use emcal_ndi::client::{Client, ClientOptions, Request};
use emcal_proxy::relay::{DEFAULT_BAUD, Relay, RelayIo, RelayOptions};

mod igtl;
mod poll;

/// Flags of `emcal proxy`.
#[derive(Debug, clap::Args)]
pub struct ProxyArgs {
    /// The device's serial port (e.g. /dev/ttyUSB0, or the link of `emcal sim`).
    #[arg(long, value_name = "PATH")]
    pub device: PathBuf,
    /// Where to put the symlink to the pty that clients open instead of the device (a stale
    /// symlink there is replaced; any other existing file is refused). Not with --igtl-poll.
    #[arg(long, value_name = "PATH", required_unless_present = "igtl_poll")]
    pub link: Option<PathBuf>,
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
    /// OpenIGTLink (`--igtl-*`).
    #[command(flatten)]
    pub igtl: igtl::IgtlArgs,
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
    if let Some(link) = &args.link {
        crate::cmd::sim::check_link_arg(link)?;
    }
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
    let igtl_server = args.igtl.start()?;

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

    let options = RelayOptions::default()
        .with_device_bauds(device_bauds)
        .with_check_client_baud(!args.ignore_client_baud)
        .with_tools(args.tools.clone());
    let mut state = Session {
        calib_serial,
        force_device: args.force_device,
        info,
        version_seen: None,
        client_drops: 0,
        igtl: igtl_server,
        last_frame_number: None,
    };
    let (relay, outcome) = match &args.link {
        // --igtl-poll: the proxy is the device's client; no pty.
        None => poll::run(device, options, corrector, log.as_ref(), &mut state, &stop),
        Some(link) => {
            let pty = Pty::open()?;
            set_slave_access(pty.slave_path(), group)?;
            let watch = SlaveWatch::new(pty.slave_path());
            if watch.is_none() {
                tracing::warn!(
                    "cannot watch the pty for client opens/closes; they will not be logged"
                );
            }
            let guard = pty.publish(link)?;
            tracing::info!(
                "link {} -> {}",
                guard.path().display(),
                guard.target().display()
            );
            {
                let mut out = std::io::stdout().lock();
                writeln!(out, "ready {}", link.display())?;
                out.flush()?;
            }
            let mut relay = Relay::new(options, corrector, DEFAULT_BAUD);
            let outcome = io_loop(
                &args,
                &pty,
                device,
                &mut relay,
                log.as_ref(),
                watch.as_ref(),
                &mut state,
                &stop,
                device_timeout,
            );
            drop(guard);
            (relay, outcome)
        }
    };

    if let Some(bg) = &log {
        bg.try_event(wall_ns(), Event::SessionStopped);
    }
    let log_stats = match log {
        Some(bg) => Some(bg.finish().context("finishing the log")?),
        None => None,
    };
    print_summary(&relay, log_stats, state.client_drops)?;
    igtl::finish(state.igtl.take())?;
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
    /// The OpenIGTLink server (`--igtl-port`), fed every frame the log gets.
    igtl: Option<crate::io::igtl::IgtlServer>,
    /// The device frame number of the last BX/TX reply (its first tool's), for `--igtl-poll`.
    last_frame_number: Option<u32>,
}

#[allow(clippy::too_many_arguments)]
fn io_loop(
    args: &ProxyArgs,
    pty: &Pty,
    device: DevicePort,
    relay: &mut Relay,
    log: Option<&BackgroundWriter>,
    watch: Option<&SlaveWatch>,
    session: &mut Session,
    stop: &AtomicBool,
    device_timeout: Option<Duration>,
) -> anyhow::Result<()> {
    let mut breaks = BreakDetector::new();
    let mut client_buf = vec![0u8; 4096];
    let mut device_buf = vec![0u8; 4096];
    let mut openers: i64 = 0;
    // The device port, or since when it is gone.
    let mut dev: Option<DevicePort> = Some(device);
    let mut gone_since = Instant::now();
    let mut last_try = Instant::now();
    while !stop.load(Ordering::SeqCst) {
        let now = Instant::now();
        let mut wait = POLL_SLICE;
        for d in [breaks.deadline(), relay.deadline()].into_iter().flatten() {
            wait = wait.min(d.saturating_duration_since(now));
        }
        let ms = u16::try_from(wait.as_millis()).unwrap_or(u16::MAX);
        {
            // Fixed slots (no allocation per turn): an absent fd is stood in for by the master.
            let master = pty.master_fd();
            let mut fds = [
                PollFd::new(master, PollFlags::POLLIN),
                PollFd::new(
                    dev.as_ref().map_or(master, DevicePort::fd),
                    PollFlags::POLLIN,
                ),
                PollFd::new(watch.map_or(master, SlaveWatch::fd), PollFlags::POLLIN),
            ];
            match poll(&mut fds, PollTimeout::from(ms)) {
                Ok(_) | Err(nix::errno::Errno::EINTR) => {}
                Err(e) => return Err(anyhow::Error::from(e).context("poll")),
            }
        }

        // Client opens and closes.
        if let Some(w) = watch {
            // In order: a close and the next open may come in one batch.
            w.read_events(|opened| {
                if opened {
                    openers += 1;
                    if openers == 1 {
                        tracing::info!("client connected");
                        relay.client_changed();
                        if let Some(l) = log {
                            l.try_event(wall_ns(), Event::ClientConnected);
                        }
                    }
                } else {
                    openers = (openers - 1).max(0);
                    if openers == 0 {
                        tracing::info!("client disconnected");
                        if let Some(l) = log {
                            l.try_event(wall_ns(), Event::ClientDisconnected);
                        }
                    }
                }
            });
        }

        // Device gone: try to reopen it now and then.
        if dev.is_none() && last_try.elapsed() >= REOPEN_INTERVAL {
            last_try = Instant::now();
            match DevicePort::open(&args.device, DEFAULT_BAUD) {
                Ok(d) => {
                    let gap = gone_since.elapsed();
                    tracing::info!("device back after {:.1} s", gap.as_secs_f64());
                    dev = Some(d);
                    relay.device_reopened(DEFAULT_BAUD);
                    if let Some(l) = log {
                        l.try_event(
                            wall_ns(),
                            Event::DeviceReconnected {
                                port: Port::Aurora,
                                gap_ns: u64::try_from(gap.as_nanos()).unwrap_or(u64::MAX),
                            },
                        );
                    }
                }
                Err(e) => {
                    if device_timeout.is_some_and(|t| gone_since.elapsed() >= t) {
                        return Err(e.context(format!(
                            "the device was gone for more than --device-timeout {} s",
                            args.device_timeout.unwrap_or(0.0)
                        )));
                    }
                }
            }
        }

        let mut failure: Option<std::io::Error> = None;
        // Client bytes.
        loop {
            let packet = pty
                .read_packet(&mut client_buf)
                .context("read from the pty master")?;
            match packet {
                Packet::Empty => break,
                Packet::Control(ctrl) => breaks.on_control(ctrl, Instant::now()),
                Packet::Data(bytes) => {
                    breaks.on_data();
                    let Some(d) = dev.as_mut().filter(|_| failure.is_none()) else {
                        // No device: the bytes go nowhere, as on an unplugged line.
                        if let Some(l) = log {
                            l.try_serial(SerialDirection::FromClient, wall_ns(), bytes);
                        }
                        continue;
                    };
                    let baud = pty.client_line().ok().and_then(|l| l.baud);
                    let mut io = ProxyIo::new(d, Some(pty), log, session);
                    if let Err(e) = relay.on_client_bytes(bytes, baud, &mut io) {
                        failure = Some(e);
                    }
                }
            }
        }

        // Device bytes.
        while failure.is_none() {
            let Some(d) = dev.as_mut() else { break };
            match d.read(&mut device_buf) {
                Ok(DeviceRead::Data(n)) => {
                    let read_at = Instant::now();
                    let bytes = device_buf.get(..n).unwrap_or(&[]);
                    let mut io = ProxyIo::new(d, Some(pty), log, session);
                    if let Err(e) = relay.on_device_bytes(bytes, read_at, &mut io) {
                        failure = Some(e);
                    }
                }
                Ok(DeviceRead::Empty) => break,
                Ok(DeviceRead::Gone) => failure = Some(std::io::Error::other("the port went away")),
                Err(e) => failure = Some(e),
            }
        }
        if let Some(text) = session.version_seen.take() {
            on_version(relay, log, session, text);
        }

        // Timers: an inferred client break, the steps of a device reset.
        match dev.as_mut().filter(|_| failure.is_none()) {
            Some(d) => {
                let now = Instant::now();
                let mut io = ProxyIo::new(d, Some(pty), log, session);
                let r = if breaks.poll(now, relay.device_busy()) {
                    tracing::info!(
                        "client break inferred: answering RESET locally, resetting the device gently"
                    );
                    relay.on_client_break(now, &mut io)
                } else {
                    relay.poll(now, &mut io)
                };
                if let Err(e) = r {
                    failure = Some(e);
                }
            }
            None => {
                // Nothing to reset without a device.
                let _ = breaks.poll(Instant::now(), true);
            }
        }
        if let Some(e) = failure
            && dev.is_some()
        {
            tracing::warn!("device lost: {e}; waiting for it to return");
            if let Some(l) = log {
                l.try_event(wall_ns(), Event::DeviceLost { port: Port::Aurora });
            }
            dev = None;
            gone_since = Instant::now();
            last_try = Instant::now();
        }
    }
    Ok(())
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
    let options = ClientOptions::default().with_close_on_drop(false);
    let mut client = Client::new(device, options);
    let mut found = None;
    for (i, &rate) in rates.iter().enumerate() {
        if rate != DEFAULT_BAUD && !bauds.contains(&rate) {
            continue;
        }
        if client.set_port_baud(rate).is_err() {
            continue;
        }
        let timeout = if i == 0 {
            QUERY_TIMEOUT
        } else {
            QUERY_TIMEOUT / 3
        };
        match ask_line(&mut client, &Ver(0), timeout) {
            Some(ver) => {
                found = Some((rate, ver.0));
                break;
            }
            None => continue,
        }
    }
    let (rate, text) = found?;
    if rate != DEFAULT_BAUD {
        tracing::info!("the device was left at {rate} baud; bringing it back to 9600 (COMM 00000)");
        let ok = ask_line(&mut client, &Comm(CommSettings::default()), QUERY_TIMEOUT)
            .is_some_and(|a| a == Ack::Okay);
        if !ok {
            tracing::warn!("the device did not accept COMM 00000; a client reset will be needed");
        }
    }
    if client.set_port_baud(DEFAULT_BAUD).is_err() {
        tracing::warn!("cannot set the device port back to 9600");
    }
    Some(text)
}

/// Sends `request` and waits at most `timeout` for its reply; `None` (the reason at debug
/// level) when there is none, or an error.
fn ask_line<R: Request>(
    client: &mut Client<&mut DevicePort>,
    request: &R,
    timeout: Duration,
) -> Option<R::Reply> {
    match client.send_timed(request, timeout) {
        Ok(t) => Some(t.reply),
        Err(e) => {
            tracing::debug!("{e}");
            None
        }
    }
}

/// The relay's view of the ports and the log.
struct ProxyIo<'a> {
    device: &'a mut DevicePort,
    /// `None` with `--igtl-poll`: replies go nowhere.
    client: Option<&'a Pty>,
    log: Option<&'a BackgroundWriter>,
    session: &'a mut Session,
}

impl<'a> ProxyIo<'a> {
    fn new(
        device: &'a mut DevicePort,
        client: Option<&'a Pty>,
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
        let Some(client) = self.client else {
            return Ok(());
        };
        let n = client.write_all(bytes, CLIENT_WRITE_TIMEOUT)?;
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
        self.session.last_frame_number = raw.tools().iter().find_map(|t| t.frame);
        if let Some(server) = &self.session.igtl {
            server.frame(raw, corrected);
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

/// A group name or number from /etc/group.
fn group_id(group: &str) -> anyhow::Result<u32> {
    if let Ok(gid) = group.parse::<u32>() {
        return Ok(gid);
    }
    let text = std::fs::read_to_string("/etc/group").context("reading /etc/group")?;
    text.lines()
        .filter_map(|l| {
            let mut f = l.split(':');
            let name = f.next()?;
            let _ = f.next();
            let gid = f.next()?.parse::<u32>().ok()?;
            (name == group).then_some(gid)
        })
        .next()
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
    fd: OwnedFd,
}

impl SlaveWatch {
    fn new(slave: &Path) -> Option<SlaveWatch> {
        use nix::libc;
        // SAFETY: plain syscall; the result is checked before use.
        let raw = unsafe { libc::inotify_init1(libc::IN_NONBLOCK | libc::IN_CLOEXEC) };
        if raw < 0 {
            return None;
        }
        // SAFETY: `raw` is a fresh fd we own from here on.
        let fd = unsafe { OwnedFd::from_raw_fd(raw) };
        let path = CString::new(slave.as_os_str().as_bytes()).ok()?;
        let mask = libc::IN_OPEN | libc::IN_CLOSE_WRITE | libc::IN_CLOSE_NOWRITE;
        // SAFETY: `fd` is an inotify fd and `path` a NUL-terminated string that outlives the call.
        let wd = unsafe { libc::inotify_add_watch(fd.as_raw_fd(), path.as_ptr(), mask) };
        (wd >= 0).then_some(SlaveWatch { fd })
    }

    fn fd(&self) -> BorrowedFd<'_> {
        self.fd.as_fd()
    }

    /// Calls `f(true)` per open and `f(false)` per close since the last call, in order.
    fn read_events(&self, mut f: impl FnMut(bool)) {
        use nix::libc;
        let mut buf = [0u8; 1024];
        loop {
            let n = match nix::unistd::read(&self.fd, &mut buf) {
                Ok(n) if n > 0 => n,
                _ => break,
            };
            let mut at = 0;
            let head = std::mem::size_of::<libc::inotify_event>();
            while at + head <= n {
                let mut ev = [0u8; 16];
                ev.copy_from_slice(&buf[at..at + 16]);
                let mask = u32::from_ne_bytes([ev[4], ev[5], ev[6], ev[7]]);
                let len = u32::from_ne_bytes([ev[12], ev[13], ev[14], ev[15]]) as usize;
                if mask & libc::IN_OPEN != 0 {
                    f(true);
                }
                if mask & (libc::IN_CLOSE_WRITE | libc::IN_CLOSE_NOWRITE) != 0 {
                    f(false);
                }
                at += head + len;
            }
        }
    }
}

// inotify_event: wd i32, mask u32, cookie u32, len u32, then the name.
const _: () = assert!(std::mem::size_of::<nix::libc::inotify_event>() == 16);
