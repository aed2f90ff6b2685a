//! `emcal sim`: a virtual Aurora (and optionally a virtual optical reference) on pseudo-terminals.
//!
//! Each device is an [`emcal_ndi::device::VirtualDevice`] fed from a pty master ([`crate::io::pty`]) by
//! its own thread: `poll` on the master with a short timeout, every chunk the client writes goes to
//! the device with the current time and the client's baud (read from the slave's termios), and the
//! reply is written back at once. The client's break is inferred from a full flush followed by
//! silence ([`crate::io::pty::BreakDetector`]). Poses come from an emcal-sim scene
//! ([`emcal_sim::live`]); with `--truth-log` every frame the device sent (the values as encoded)
//! and the true pose go to an MCAP log through a background writer, so device timing never waits on
//! the disk. Links are published (symlinks) only once their device loop runs; then `ready <link>`
//! is printed per device. SIGINT/SIGTERM stop the loops, remove the links and finalise the log.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, bail};
use emcal_ndi::device::{DeviceConfig, Effect, Output, VirtualDevice};
use emcal_ndi::{Baud, CommSettings, StopBits};
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};

use crate::args::ScenarioArgs;
use crate::io::pty::{BreakDetector, LineSettings, Packet, Pty};
use emcal_sim::{Role, SimSource, TruthLog, World};

/// Flags of `emcal sim`.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Where to put the symlink to the virtual Aurora's pty (a stale symlink there is replaced;
    /// any other existing file is refused).
    #[arg(long, value_name = "PATH")]
    pub link: PathBuf,
    /// Also run a virtual optical reference (Polaris-like, same protocol) behind this symlink.
    #[arg(long, value_name = "PATH")]
    pub reference_link: Option<PathBuf>,
    /// The scenario and its seed.
    #[command(flatten)]
    pub lab: ScenarioArgs,
    /// Record, per frame, what each device sent and the true pose to this MCAP file.
    #[arg(long, value_name = "FILE.mcap")]
    pub truth_log: Option<PathBuf>,
    /// Frame pacing: `max` reports a new frame on every BX/TX instead of 40 Hz (60 Hz for the
    /// reference) of wall-clock time (for soak runs).
    #[arg(long, value_name = "RATE", value_parser = ["max"])]
    pub rate: Option<String>,
}

/// How long one `poll` waits at most: bounds the reaction time to a stop request.
const POLL_SLICE: Duration = Duration::from_millis(20);
/// A reply write gives up (drops the rest, as a line would) after the client has not read for this.
const WRITE_TIMEOUT: Duration = Duration::from_secs(2);

/// Runs `emcal sim` until SIGINT/SIGTERM.
pub fn run(args: SimArgs) -> anyhow::Result<ExitCode> {
    let scenario = args.lab.load_or(emcal_sim::Scenario::default)?;
    crate::io::pty::check_link_arg(&args.link)?;
    if let Some(r) = &args.reference_link {
        crate::io::pty::check_link_arg(r)?;
        if r == &args.link {
            bail!(
                "--link and --reference-link are the same path {}",
                r.display()
            );
        }
    }

    let stop = crate::io::pty::stop_on_signals()?;

    let clock = Clock::now();
    let world = World::new(&scenario).context("invalid scenario")?;
    let truth = match &args.truth_log {
        Some(path) => Some(TruthLog::create(path, &world)?),
        None => None,
    };

    let mut threads = Vec::new();
    let mut guards = Vec::new();
    let started = start_devices(
        &args,
        &world,
        truth.as_ref(),
        clock,
        &stop,
        &mut threads,
        &mut guards,
    );
    if let Err(e) = started {
        // Stop what did start, then report.
        stop.store(true, Ordering::SeqCst);
        for (_, handle) in threads {
            let _ = handle.join();
        }
        return Err(e);
    }

    let mut failure = None;
    for (name, handle) in threads {
        match handle.join() {
            Ok(Ok(stats)) => tracing::info!("{name}: {stats}"),
            Ok(Err(e)) => {
                stop.store(true, Ordering::SeqCst);
                failure.get_or_insert(e.context(format!("{name} device")));
            }
            Err(_) => {
                stop.store(true, Ordering::SeqCst);
                failure.get_or_insert(anyhow::anyhow!("{name} device thread panicked"));
            }
        }
    }
    drop(guards);
    if let Some(truth) = truth {
        let stats = truth.finish()?;
        tracing::info!(
            "truth log: {} records written, {} dropped, {} rejected",
            stats.written,
            stats.dropped,
            stats.rejected
        );
    }
    match failure {
        Some(e) => Err(e),
        None => Ok(ExitCode::SUCCESS),
    }
}

/// A started device thread.
type DeviceThread = (&'static str, thread::JoinHandle<anyhow::Result<LoopStats>>);

/// Starts one device thread per link, publishes each link once its loop runs, then prints the
/// `ready` lines.
fn start_devices(
    args: &SimArgs,
    world: &Arc<World>,
    truth: Option<&TruthLog>,
    clock: Clock,
    stop: &Arc<AtomicBool>,
    threads: &mut Vec<DeviceThread>,
    guards: &mut Vec<crate::io::pty::LinkGuard>,
) -> anyhow::Result<()> {
    let unpaced = args.rate.as_deref() == Some("max");
    let mut roles = vec![(Role::Em, args.link.clone())];
    if let Some(r) = &args.reference_link {
        roles.push((Role::Reference, r.clone()));
    }
    let mut ready_links = Vec::new();
    for (role, link) in roles {
        let config = world.device_config(role, unpaced);
        let source = SimSource::new(Arc::clone(world), role, truth.and_then(TruthLog::sink));
        let pty = Arc::new(Pty::open()?);
        tracing::debug!("{}: pty slave {}", role.name(), pty.slave_path().display());
        let (ready_tx, ready_rx) = mpsc::channel();
        let stop = Arc::clone(stop);
        let name = role.name();
        let thread_pty = Arc::clone(&pty);
        let handle = thread::Builder::new()
            .name(format!("device-{name}"))
            .spawn(move || {
                let result = device_loop(&thread_pty, config, source, clock, &stop, ready_tx);
                if result.is_err() {
                    // One device failing stops the other too (and `run` reports the error).
                    stop.store(true, Ordering::SeqCst);
                }
                result
            })
            .context("cannot start a device thread")?;
        // The link appears only once the device loop polls its master.
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .context("the device loop did not start")??;
        threads.push((name, handle));
        let guard = pty.publish(&link)?;
        tracing::info!(
            "{name}: {} -> {}",
            guard.path().display(),
            guard.target().display()
        );
        guards.push(guard);
        ready_links.push(link);
    }
    {
        let mut out = std::io::stdout().lock();
        for link in &ready_links {
            writeln!(out, "ready {}", link.display())?;
        }
        out.flush()?;
    }

    Ok(())
}

/// The process's clock: device time is `Instant` since start; log times are wall-clock ns.
#[derive(Debug, Clone, Copy)]
struct Clock {
    start: Instant,
    /// Wall-clock ns (Unix epoch) at `start`.
    wall_ns_at_start: i64,
}

impl Clock {
    fn now() -> Clock {
        let wall = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        Clock {
            start: Instant::now(),
            wall_ns_at_start: i64::try_from(wall.as_nanos()).unwrap_or(i64::MAX),
        }
    }

    /// Device time (since start).
    fn elapsed(&self) -> Duration {
        self.start.elapsed()
    }

    /// Wall-clock ns of device time `d`.
    fn wall_ns(&self, d: Duration) -> i64 {
        self.wall_ns_at_start
            .saturating_add(i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
    }
}

/// What a device loop did.
#[derive(Debug, Default)]
struct LoopStats {
    commands_bytes: u64,
    reply_bytes: u64,
    frames: u64,
    breaks: u64,
    dropped_reply_bytes: u64,
}

impl std::fmt::Display for LoopStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} command bytes, {} reply bytes ({} dropped), {} tool frames, {} breaks",
            self.commands_bytes,
            self.reply_bytes,
            self.dropped_reply_bytes,
            self.frames,
            self.breaks
        )
    }
}

/// One device: poll the master, feed the device, write its replies, infer breaks.
fn device_loop(
    pty: &Pty,
    config: DeviceConfig,
    source: SimSource,
    clock: Clock,
    stop: &AtomicBool,
    ready: mpsc::Sender<anyhow::Result<()>>,
) -> anyhow::Result<LoopStats> {
    let mut device = match VirtualDevice::new(config, source) {
        Ok(d) => d,
        Err(e) => {
            let msg = format!("{e}");
            let _ = ready.send(Err(anyhow::anyhow!("invalid device configuration: {msg}")));
            bail!("invalid device configuration: {msg}");
        }
    };
    let mut stats = LoopStats::default();
    let mut breaks = BreakDetector::new();
    let mut buf = vec![0u8; 4096];
    let mut out = Output::default();
    let _ = ready.send(Ok(()));
    drop(ready);
    while !stop.load(Ordering::SeqCst) {
        let wait = match breaks.deadline() {
            Some(d) => d.saturating_duration_since(Instant::now()).min(POLL_SLICE),
            None => POLL_SLICE,
        };
        let ms = u16::try_from(wait.as_millis()).unwrap_or(u16::MAX);
        let mut fds = [PollFd::new(pty.master_fd(), PollFlags::POLLIN)];
        match poll(&mut fds, PollTimeout::from(ms)) {
            Ok(_) | Err(nix::errno::Errno::EINTR) => {}
            Err(e) => return Err(anyhow::Error::from(e).context("poll on the pty master")),
        }
        loop {
            let packet = pty
                .read_packet(&mut buf)
                .context("read from the pty master")?;
            match packet {
                Packet::Empty => break,
                Packet::Control(ctrl) => {
                    let baud = pty.client_line().ok().and_then(|l| l.baud);
                    breaks.on_control(ctrl, baud, Instant::now());
                }
                Packet::Data(bytes) => {
                    breaks.on_data();
                    stats.commands_bytes += bytes.len() as u64;
                    let client = pty
                        .client_line()
                        .ok()
                        .map(|l| client_comm(&l, device.comm()));
                    device.set_client_line(client);
                    let now = clock.elapsed();
                    out.clear();
                    device.on_command_bytes_into(bytes, now, &mut out);
                    send(pty, &mut device, &out, &clock, &mut stats)?;
                }
            }
        }
        if breaks.poll(Instant::now(), false) {
            stats.breaks += 1;
            tracing::info!("client break inferred (full flush, then silence): device reset");
            let out = device.on_break(clock.elapsed());
            send(pty, &mut device, &out, &clock, &mut stats)?;
        }
    }
    Ok(stats)
}

/// The client's line as the device's COMM settings. A Linux pty forces 8 data bits without parity
/// whatever the client asks, so those two are taken from the device (assumed to match); the baud,
/// stop bits and handshake are the client's. A baud with no COMM code (e.g. 4800) cannot match the
/// device: it is reported as a code different from the device's.
fn client_comm(line: &LineSettings, device: CommSettings) -> CommSettings {
    let baud = match line.baud {
        Some(bps) => Baud::from_bits_per_second(bps).unwrap_or(if device.baud == Baud::B9600 {
            Baud::B14400
        } else {
            Baud::B9600
        }),
        None => device.baud,
    };
    CommSettings {
        baud,
        data_bits: device.data_bits,
        parity: device.parity,
        stop_bits: if line.stop_bits == 2 {
            StopBits::Two
        } else {
            StopBits::One
        },
        handshake: line.hardware_handshake,
    }
}

/// Writes a device output to the client and records its frames.
fn send(
    pty: &Pty,
    device: &mut VirtualDevice<SimSource>,
    out: &Output,
    clock: &Clock,
    stats: &mut LoopStats,
) -> anyhow::Result<()> {
    if !out.reply.is_empty() {
        let n = pty
            .write_all(&out.reply, WRITE_TIMEOUT)
            .context("write to the pty master")?;
        stats.reply_bytes += n as u64;
        if n < out.reply.len() {
            stats.dropped_reply_bytes += (out.reply.len() - n) as u64;
            tracing::warn!(
                "the client did not read; {} reply bytes dropped",
                out.reply.len() - n
            );
        }
    }
    for effect in &out.effects {
        if let Effect::CommChange { settings, .. } = effect {
            tracing::debug!("device line settings now {settings:?}");
        }
    }
    if !out.sent.is_empty() {
        stats.frames += out.sent.len() as u64;
        let log_time = clock.wall_ns(clock.elapsed());
        device.source_mut().record_sent(&out.sent, log_time);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::pty::Parity;

    #[test]
    fn client_line_to_comm_settings() {
        let line = |baud, stop_bits| LineSettings {
            baud,
            data_bits: 8,
            parity: Parity::None,
            stop_bits,
            hardware_handshake: false,
        };
        let device = CommSettings::default();
        let c = client_comm(&line(Some(115_200), 1), device);
        assert_eq!(c.baud, Baud::B115200);
        assert_eq!(c.stop_bits, StopBits::One);
        assert_eq!(
            client_comm(&line(Some(230_400), 2), device).stop_bits,
            StopBits::Two
        );
        // A rate without a COMM code never matches the device.
        assert_ne!(client_comm(&line(Some(4800), 1), device).baud, device.baud);
        let fast = CommSettings {
            baud: Baud::B921600,
            ..device
        };
        assert_ne!(client_comm(&line(Some(4800), 1), fast).baud, fast.baud);
        // Unknown: assume it matches.
        assert_eq!(client_comm(&line(None, 1), fast).baud, Baud::B921600);
        // Data bits and parity are not visible on a pty: taken from the device.
        let seven = CommSettings {
            data_bits: emcal_ndi::DataBits::Seven,
            ..device
        };
        assert_eq!(client_comm(&line(Some(9600), 1), seven), seven);
    }
}
