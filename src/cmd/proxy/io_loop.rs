//! The loop of `emcal proxy`: [`IoLoop`] polls the pty master, the device port and the slave
//! watch and runs one method per step of a turn; [`ProxyIo`] is the relay's view of the ports and
//! the log.
//!
//! Per exchange the loop makes the system calls the data needs and no others: it reads only the
//! descriptors `poll` reported ready, once each (a descriptor with more to read is reported again
//! at once), so a command costs `poll`, its read and the write to the device, and a reply `poll`,
//! its read and the write to the client; the log is a copy into the logger's queue (no wake-up of
//! its thread, `emcal_log::BackgroundWriter`). Without traffic the loop sleeps until the next
//! timer or [`POLL_SLICE`].

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use emcal_log::{BackgroundWriter, Event, FrameRecord, FrameTopic, Port, SerialDirection};
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};

use super::{ProxyArgs, REOPEN_INTERVAL, Session, on_version, wall_ns};
use super::{probe_reopened, recheck_device};
use crate::io::pty::{BreakDetector, Packet, Pty};
use crate::io::serial::{DevicePort, DeviceRead};
use crate::io::slave::SlaveWatch;
use emcal_proxy::relay::{Relay, RelayIo};

/// One `poll` waits at most this long (bounds the reaction to a stop request; the relay's and the
/// break detector's timers and the device's reopening wake it earlier).
const POLL_SLICE: Duration = Duration::from_millis(100);
/// A write to the client gives up (drops the rest, as a line would) after this.
const CLIENT_WRITE_TIMEOUT: Duration = Duration::from_secs(2);

/// The I/O loop: `poll` on the pty master, the device port and the slave watch, then one method
/// per step of a turn. Buffers are allocated once.
pub(super) struct IoLoop<'a> {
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
    /// What the last `poll` reported: the pty master, the device port, the slave watch readable.
    ready: Ready,
}

/// The descriptors the last `poll` reported ready (read, hung up or in error).
#[derive(Clone, Copy, Debug, Default)]
struct Ready {
    master: bool,
    device: bool,
    /// The device's fd is no longer valid (`POLLNVAL`).
    device_invalid: bool,
    watch: bool,
}

impl<'a> IoLoop<'a> {
    pub(super) fn new(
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
            ready: Ready::default(),
        }
    }

    /// Turns until `stop`; an error ends the session (the device gone beyond `device_timeout`,
    /// the pty or `poll` failing).
    pub(super) fn run(
        &mut self,
        stop: &AtomicBool,
        device_timeout: Option<Duration>,
    ) -> anyhow::Result<()> {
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
        let reopen = self.dev.is_none().then(|| self.last_try + REOPEN_INTERVAL);
        for d in [self.breaks.deadline(), self.relay.deadline(), reopen]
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
        let result = poll(&mut fds, PollTimeout::from(ms));
        let readable = PollFlags::POLLIN | PollFlags::POLLHUP | PollFlags::POLLERR;
        let revents = |i: usize| fds[i].revents().unwrap_or(PollFlags::empty());
        self.ready = Ready {
            master: revents(0).intersects(readable),
            device: self.dev.is_some() && revents(1).intersects(readable),
            device_invalid: self.dev.is_some() && revents(1).contains(PollFlags::POLLNVAL),
            watch: self.watch.is_some() && revents(2).intersects(readable),
        };
        match result {
            Ok(_) | Err(nix::errno::Errno::EINTR) => Ok(()),
            Err(e) => Err(anyhow::Error::from(e).context("poll")),
        }
    }

    /// Client opens and closes of the pty slave, in order (a close and the next open may come in
    /// one batch).
    fn client_events(&mut self) {
        let Some(w) = self.watch.filter(|_| self.ready.watch) else {
            return;
        };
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
        // A USB re-enumeration leaves the device (and the client) at the last rate; a power cycle
        // at 9600: the port opens at the last rate and `probe_reopened` asks which.
        let last = self.relay.device_baud();
        match DevicePort::open(&self.args.device, last) {
            Ok(mut d) => {
                let gap = self.gone_since.elapsed();
                let (rate, version) = probe_reopened(&mut d, last);
                tracing::info!(
                    "device back after {:.1} s, at {rate} baud",
                    gap.as_secs_f64()
                );
                self.dev = Some(d);
                self.relay.device_reopened(rate);
                recheck_device(self.relay, self.session, version);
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

    /// Client bytes or a line-control packet (breaks) from the pty master, when `poll` reported it
    /// readable: one packet per turn (more are reported readable again at once).
    fn client_bytes(&mut self) -> anyhow::Result<()> {
        if !self.ready.master {
            return Ok(());
        }
        let packet = self
            .pty
            .read_packet(&mut self.client_buf)
            .context("read from the pty master")?;
        match packet {
            Packet::Empty => {}
            Packet::Control(ctrl) => {
                let baud = self.pty.client_line().ok().and_then(|l| l.baud);
                self.breaks.on_control(ctrl, baud, Instant::now());
            }
            Packet::Data(bytes) => {
                self.breaks.on_data();
                let Some(d) = self.dev.as_mut().filter(|_| self.failure.is_none()) else {
                    // No device: the bytes go nowhere, as on an unplugged line.
                    if let Some(l) = self.log {
                        l.try_serial(SerialDirection::FromClient, wall_ns(), bytes);
                    }
                    return Ok(());
                };
                let baud = self.pty.client_line().ok().and_then(|l| l.baud);
                let mut io = ProxyIo::new(d, Some(self.pty), self.log, self.session);
                if let Err(e) = self.relay.on_client_bytes(bytes, baud, &mut io) {
                    self.failure = Some(e);
                }
            }
        }
        Ok(())
    }

    /// The pty, when a client has it open (or opens are not watched). Reply bytes that come while
    /// no client has the port open are dropped, as a closed port on a cable receives nothing: a
    /// client that opens later must not read the rest of the reply its predecessor left.
    fn open_client(&self) -> Option<&'a Pty> {
        (self.watch.is_none() || self.openers > 0).then_some(self.pty)
    }

    /// Device bytes, when `poll` reported the port readable: one read per turn (the rest, if any,
    /// is reported readable again at once).
    fn device_bytes(&mut self) {
        if self.ready.device_invalid && self.failure.is_none() {
            self.failure = Some(std::io::Error::other("the port went away"));
        }
        if !self.ready.device || self.failure.is_some() {
            return;
        }
        let client = self.open_client();
        let Some(d) = self.dev.as_mut() else { return };
        match d.read_ready(&mut self.device_buf) {
            Ok(DeviceRead::Data(n)) => {
                let read_at = Instant::now();
                let bytes = self.device_buf.get(..n).unwrap_or(&[]);
                let mut io = ProxyIo::new(d, client, self.log, self.session);
                if let Err(e) = self.relay.on_device_bytes(bytes, read_at, &mut io) {
                    self.failure = Some(e);
                }
            }
            Ok(DeviceRead::Empty) => {}
            Ok(DeviceRead::Gone) => {
                self.failure = Some(std::io::Error::other("the port went away"));
            }
            Err(e) => self.failure = Some(e),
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
        let mut io = ProxyIo::new(d, Some(self.pty), self.log, self.session);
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

/// The relay's view of the ports and the log.
pub(super) struct ProxyIo<'a> {
    device: &'a mut DevicePort,
    /// `None` with `--igtl-poll`: replies go nowhere.
    client: Option<&'a Pty>,
    log: Option<&'a BackgroundWriter>,
    session: &'a mut Session,
}

impl<'a> ProxyIo<'a> {
    pub(super) fn new(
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
        if let Event::DistortionAlarm {
            state,
            spec,
            deviation_mm,
            deviation_deg,
        } = event
        {
            // Rare (an alarm raised or cleared): one line for whoever watches the proxy.
            eprintln!(
                "emcal proxy: distortion alarm {state} ({spec}): deviation {deviation_mm:.2} mm, \
                 {deviation_deg:.2} deg"
            );
        }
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
