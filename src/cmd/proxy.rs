//! `emcal proxy`: the transparent correcting proxy between an NDI Aurora and navigation software
//! (`interfaces.md`, "emcal proxy"; ndi-protocol.md §8).
//!
//! One thread runs the I/O loop (`io_loop`): `poll` on the client's pty master, the device port
//! and an inotify watch of the pty slave (`crate::io::slave`: client opens and closes), with a
//! short timeout for the timers.
//! What the ports give goes to the sans-IO [`Relay`], which forwards, corrects and frames; logging
//! goes through a [`BackgroundWriter`] (bounded queue, never blocks, drops counted). The device may
//! vanish (unplugged, virtual device restarted): that is a gap, logged, and the port is reopened when
//! its path returns (`--device-timeout` ends the wait). SIGINT/SIGTERM finalise the log and print a
//! summary on stdout.

use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::Ordering;

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail};
use emcal_log::{
    BackgroundOptions, BackgroundWriter, CALIBRATION_ATTACHMENT, CALIBRATION_MEDIA_TYPE, Event,
    LogOptions, LogWriter, SESSION_METADATA, SessionInfo,
};

use crate::io::pty::Pty;
use crate::io::serial::DevicePort;
use crate::io::slave::{SlaveWatch, group_id, set_slave_access};
use emcal_calib::parse_handle;
use emcal_ndi::CommSettings;
use emcal_ndi::client::requests::{Ack, Comm, Ver};
use emcal_ndi::client::{Client, ClientOptions, Request};
use emcal_proxy::monitor::{MonitorOptions, Threshold};
use emcal_proxy::relay::{DEFAULT_BAUD, Relay, RelayOptions};
use io_loop::IoLoop;

mod igtl;
mod io_loop;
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
    /// Default: wait for ever. At most a year ([`MAX_DEVICE_TIMEOUT_S`]).
    #[arg(long, value_name = "S", value_parser = parse_device_timeout)]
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
    /// The live distortion alarm: watch the corrected pose of a sensor fixed in the field
    /// (`fixed:0B`) or the relative pose of two sensors on one rigid tool (`pair:0A:0B`); an alarm
    /// is an /emcal/events record, a line on stderr and a count in the summary.
    #[arg(long, value_name = "SPEC")]
    pub monitor: Option<emcal_log::MonitorSpec>,
    /// The alarm threshold, mm and degrees (default: twice the calibration's cross-validated error,
    /// at least 0.5 mm and 0.25°).
    #[arg(long, value_name = "MM,DEG", requires = "monitor", value_parser = emcal_calib::check::parse_limits)]
    pub monitor_threshold: Option<emcal_calib::check::Limits>,
    /// While the alarm lasts, set the "partially out of volume" bit (0x80 in BX port status, its TX
    /// digit) on every corrected tool, CRC fixed; without this flag no byte changes.
    #[arg(long, requires = "monitor")]
    pub flag_distortion: bool,
}

/// The longest `--device-timeout` (s): a year. Longer is "for ever" (leave the flag out), and
/// anything near `u64::MAX` seconds would overflow a [`Duration`].
pub const MAX_DEVICE_TIMEOUT_S: f64 = 365.0 * 24.0 * 3600.0;

/// Parses `--device-timeout`: a finite number of seconds in `[0, MAX_DEVICE_TIMEOUT_S]`, refused by
/// clap with a message otherwise (never a panic in `Duration::from_secs_f64`).
fn parse_device_timeout(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && (0.0..=MAX_DEVICE_TIMEOUT_S).contains(&v) => Ok(v),
        _ => Err(format!(
            "`{s}` is not a number of seconds in [0, {MAX_DEVICE_TIMEOUT_S}] (leave the flag out to \
             wait for ever)"
        )),
    }
}

/// Refuses a `--log` path that is a symlink: creating the log truncates what the path names, and
/// a link planted there would make the proxy truncate its target.
fn check_log_arg(path: &std::path::Path) -> anyhow::Result<()> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => bail!(
            "--log {} is a symbolic link; give the log file's own path",
            path.display()
        ),
        _ => Ok(()),
    }
}

/// How often a vanished device's path is tried.
const REOPEN_INTERVAL: Duration = Duration::from_millis(200);
/// How long the start-up `VER 0` query waits for the device.
const QUERY_TIMEOUT: Duration = Duration::from_millis(1000);

/// Runs `emcal proxy` until SIGINT/SIGTERM.
pub fn run(args: ProxyArgs) -> anyhow::Result<ExitCode> {
    // In range by `parse_device_timeout`; `try_` keeps a struct built by hand from panicking.
    let device_timeout = match args.device_timeout.map(Duration::try_from_secs_f64) {
        Some(Ok(t)) => Some(t),
        Some(Err(_)) => bail!("--device-timeout must be a number of seconds ≥ 0"),
        None => None,
    };
    if let Some(path) = &args.log {
        check_log_arg(path)?;
    }
    if let Some(link) = &args.link {
        crate::io::pty::check_link_arg(link)?;
    }
    let group = match &args.link_group {
        Some(g) => Some(group_id(g)?),
        None => None,
    };

    let calibration = match &args.calib {
        // One read: the text logged is the text in use.
        Some(path) => {
            let (c, text) = emcal_calib::calibfile::load_with_text(path)?;
            Some((c, text.into_bytes()))
        }
        None => None,
    };
    let corrector = calibration
        .as_ref()
        .map(|(c, _)| emcal_calib::calibfile::corrector(c, false));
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
            info.device_serial = emcal_calib::serial::serial_from_text(&text);
            info.device_version = Some(text);
            if calibration.is_some() {
                check_device(
                    calib_serial.as_deref(),
                    info.device_serial.as_deref(),
                    args.force_device,
                )?;
            }
        }
        None if calibration.is_some() => {
            check_device(calib_serial.as_deref(), None, args.force_device)?;
            tracing::warn!(
                "the device did not answer VER 0 at any rate; its serial number is checked \
                 against the calibration when a client asks for VER 0"
            );
        }
        None => tracing::warn!("the device did not answer VER 0 at any rate"),
    }
    tracing::info!("device bauds: {device_bauds:?}");

    let log = match &args.log {
        Some(path) => {
            let writer = LogWriter::create(path, LogOptions::default())
                .with_context(|| format!("cannot create the log {}", path.display()))?;
            let options = BackgroundOptions::default().with_on_failure(|e| {
                tracing::error!(
                    "the log writer stopped: {e}; forwarding goes on, records from now on are \
                     lost (counted in the summary)"
                );
            });
            let bg =
                BackgroundWriter::spawn(writer, options).context("cannot start the log writer")?;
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

    let monitor = monitor_options(&args, calibration.as_ref().map(|(c, _)| c));
    let options = RelayOptions::default()
        .with_device_bauds(device_bauds)
        .with_check_client_baud(!args.ignore_client_baud)
        .with_selection(emcal_calib::calibfile::selection(
            calibration.as_ref().map(|(c, _)| c),
            args.tools.clone(),
        ))
        .with_monitor(monitor, args.flag_distortion)
        .with_expected(
            calibration
                .as_ref()
                .and_then(|(c, _)| c.expected_error.clone()),
        );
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
            (relay, outcome)
        }
    };

    if let Some(bg) = &log {
        bg.try_event(wall_ns(), Event::SessionStopped);
    }
    // A failed log writer is reported after the summary, which is printed in any case.
    let (log_stats, log_error) = match log {
        Some(bg) => {
            let before = bg.stats();
            match bg.finish() {
                Ok(stats) => (Some(stats), None),
                Err(e) => (Some(before), Some(e)),
            }
        }
        None => (None, None),
    };
    print_summary(&relay, log_stats, state.client_drops)?;
    igtl::finish(state.igtl.take())?;
    outcome?;
    if let Some(e) = log_error {
        return Err(anyhow::Error::new(e).context("the log is incomplete: its writer failed"));
    }
    Ok(ExitCode::SUCCESS)
}

/// The monitor's options from `--monitor`, `--monitor-threshold` and the calibration.
fn monitor_options(
    args: &ProxyArgs,
    calibration: Option<&emcal_math::Calibration>,
) -> Option<MonitorOptions> {
    let spec = args.monitor?;
    let threshold = match (args.monitor_threshold, calibration) {
        (Some(l), _) => Threshold {
            position_mm: l.position_mm,
            orientation_deg: l.orientation_deg,
        },
        (None, Some(c)) => Threshold::from_cross_validation(&c.cross_validation),
        (None, None) => Threshold {
            position_mm: 0.5,
            orientation_deg: 0.25,
        },
    };
    tracing::info!(
        "monitor {spec}: alarm over {} mm or {} deg",
        threshold.position_mm,
        threshold.orientation_deg
    );
    Some(MonitorOptions::new(spec, threshold))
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

/// A `VER 0` reply seen in the session: metadata, and the calibration's device check.
fn on_version(
    relay: &mut Relay,
    log: Option<&BackgroundWriter>,
    session: &mut Session,
    text: String,
) {
    let serial = emcal_calib::serial::serial_from_text(&text);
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

/// After a reopen: the device may be another one (a different Aurora plugged into the same
/// port). `version` is its `VER 0` text from [`probe_reopened`] (`None`: it did not answer). A
/// calibration is kept only for the same serial number (or with `--force-device`).
fn recheck_device(relay: &mut Relay, session: &mut Session, version: Option<String>) {
    match version {
        Some(text) => session.version_seen = Some(text),
        None if relay.corrects() => {
            if let Err(e) =
                check_device(session.calib_serial.as_deref(), None, session.force_device)
            {
                tracing::error!("{e:#} after the device came back; passing every frame raw");
                relay.disable_correction();
            }
        }
        None => {}
    }
}

/// A reopened device: asks `VER 0` at the last rate, then at 9600 (a device that was power
/// cycled). Returns the rate that answered (the port is left there) and the `VER 0` text; `(last,
/// None)` when neither answered.
fn probe_reopened(device: &mut DevicePort, last: u32) -> (u32, Option<String>) {
    let options = ClientOptions::default().with_close_on_drop(false);
    let mut client = Client::new(device, options);
    let mut rates = vec![last];
    if last != DEFAULT_BAUD {
        rates.push(DEFAULT_BAUD);
    }
    for rate in rates {
        if client.set_port_baud(rate).is_err() {
            continue;
        }
        if let Some(ver) = ask_line(&mut client, &Ver(0), QUERY_TIMEOUT) {
            return (rate, Some(ver.0));
        }
    }
    if client.set_port_baud(last).is_err() {
        tracing::warn!("cannot set the device port back to {last} baud");
    }
    (last, None)
}

/// Refuses a calibration made for another device, or one whose device cannot be checked (the
/// file names no serial number, or the device gave none), unless forced.
fn check_device(calib: Option<&str>, device: Option<&str>, force: bool) -> anyhow::Result<()> {
    match (calib, device) {
        (None, _) | (_, None) => {
            let what = if calib.is_none() {
                "the calibration names no device serial number"
            } else {
                "the device gave no serial number in VER 0"
            };
            if force {
                tracing::warn!("{what}; used anyway (--force-device)");
                Ok(())
            } else {
                bail!("{what}, so it cannot be checked (use --force-device to apply it anyway)")
            }
        }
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
         client did not read: {client_drops}; tools beyond the 16 a log record holds: {}",
        s.replies,
        s.bad_crc_replies,
        s.commands,
        s.refused_comm,
        s.local_resets,
        s.device_breaks,
        s.dropped_tools
    )?;
    writeln!(
        out,
        "BX/TX replies not logged as frames (in the serial log only, passed on as they were): {} \
         with a bad CRC, {} with other reply options than transforms, {} that do not decode",
        s.bad_crc_replies, s.other_layout_replies, s.undecoded_replies
    )?;
    match log {
        Some(l) => writeln!(
            out,
            "log records: {} written, {} dropped",
            l.written, l.dropped
        )?,
        None => writeln!(out, "log records: no log")?,
    }
    if let Some(m) = relay.monitor() {
        writeln!(
            out,
            "distortion alarms ({}): {} raised{}",
            m.options().spec,
            m.raised(),
            if m.alarm() { ", one still up" } else { "" }
        )?;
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
