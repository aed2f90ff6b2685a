//! `emcal proxy --igtl-poll`: the proxy as the device's only client, like a tracking server.
//!
//! [`start`] sets the device up with emcal-ndi's typed client (`INIT`, `COMM` to a fast rate,
//! `PHSR`/`PINIT`/`PENA` of every wired tool, `TSTART`). [`Poller`] then asks `BX` itself, through
//! the same [`Relay`] a serial client's commands go through, so the records of the log and of the
//! OpenIGTLink server are made by the one decode and correction of the relay; the reply bytes the
//! relay would send a client go nowhere. No pty is offered in this mode.
//!
//! Pacing: the device makes frames at its own rate (Aurora: 40 Hz) and answers `BX` with the
//! latest. After a reply with a new frame number the next `BX` waits 0.9 of the measured frame
//! period; after a repeat it is asked again [`RETRY`] later, so each frame is seen about
//! [`RETRY`] after the device made it and with about 1.5 `BX` per frame.

use std::io::Write as _;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use emcal_log::BackgroundWriter;
use emcal_math::correction::Corrector;
use emcal_ndi::client::requests::Bx;
use emcal_ndi::client::{Client, ClientOptions, DEFAULT_BAUD, Request as _};
use emcal_proxy::relay::{Relay, RelayOptions};
use nix::poll::{PollFd, PollFlags, PollTimeout, poll};

use super::Session;
use super::io_loop::ProxyIo;
use crate::io::serial::{DevicePort, DeviceRead};

/// How long a `BX` reply may take before the session ends.
const REPLY_TIMEOUT: Duration = Duration::from_secs(2);
/// The wait before asking again after a repeated frame.
const RETRY: Duration = Duration::from_millis(5);
/// The frame period assumed until it is measured (Aurora: 40 Hz).
const FIRST_PERIOD: Duration = Duration::from_millis(25);
/// The rates tried for the session, fastest first (the first the port supports is used).
const FAST_BAUDS: [u32; 3] = [921_600, 230_400, 115_200];
/// The BX reply option: transforms, also out of volume (what the log's records expect).
const BX_OPTION: u16 = 0x0801;

/// The session of `--igtl-poll` on `device` (found, at 9600): set up, poll until `stop`, close.
/// Returns the relay (for the summary) and how the session ended.
pub(super) fn run(
    device: DevicePort,
    options: RelayOptions,
    corrector: Option<Corrector>,
    log: Option<&BackgroundWriter>,
    session: &mut Session,
    stop: &AtomicBool,
) -> (Relay, anyhow::Result<()>) {
    let client = match start(device, fast_baud(&options.device_bauds)) {
        Ok(c) => c,
        Err(e) => return (Relay::new(options, corrector, DEFAULT_BAUD), Err(e)),
    };
    let mut relay = Relay::new(
        options.with_check_client_baud(false),
        corrector,
        client.baud(),
    );
    if let Some(server) = &session.igtl {
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "ready igtl {}", server.local_addr());
        let _ = out.flush();
    }
    let outcome = Poller::new(client, &mut relay, log, session).run(stop);
    (relay, outcome)
}

/// The rate `--igtl-poll` switches the device to.
pub(super) fn fast_baud(bauds: &[u32]) -> u32 {
    FAST_BAUDS
        .into_iter()
        .find(|b| bauds.contains(b))
        .unwrap_or(DEFAULT_BAUD)
}

/// Sets the device up for tracking: `INIT`, `COMM`, every wired tool enabled, `TSTART`.
pub(super) fn start(device: DevicePort, baud: u32) -> anyhow::Result<Client<DevicePort>> {
    let mut client = Client::new(device, ClientOptions::default().with_baud(baud));
    client
        .connect()
        .context("--igtl-poll: connecting to the device")?;
    client
        .init_wired_tools()
        .context("--igtl-poll: initialising the tools")?;
    let handles = client
        .enable_tools(|_| true)
        .context("--igtl-poll: enabling the tools")?;
    if handles.is_empty() {
        bail!("--igtl-poll: the device has no tool to track");
    }
    client.start_tracking().context("--igtl-poll: TSTART")?;
    let list: Vec<String> = handles.iter().map(|h| format!("{h:02X}")).collect();
    tracing::info!(
        "--igtl-poll: tracking {} at {} baud",
        list.join(","),
        client.baud()
    );
    Ok(client)
}

/// The `BX` loop of `--igtl-poll`.
pub(super) struct Poller<'a> {
    client: Client<DevicePort>,
    relay: &'a mut Relay,
    log: Option<&'a BackgroundWriter>,
    session: &'a mut Session,
    bx: Vec<u8>,
    buf: Vec<u8>,
    period: Duration,
    /// When the last new frame came, and its number.
    last_new: Option<(Instant, u32)>,
}

impl<'a> Poller<'a> {
    /// A poller over a device [`start`] set up; `relay` runs at the client's rate.
    pub(super) fn new(
        client: Client<DevicePort>,
        relay: &'a mut Relay,
        log: Option<&'a BackgroundWriter>,
        session: &'a mut Session,
    ) -> Self {
        let mut bx = Vec::new();
        Bx(BX_OPTION).encode(&mut bx);
        Poller {
            client,
            relay,
            log,
            session,
            bx,
            buf: vec![0; 4096],
            period: FIRST_PERIOD,
            last_new: None,
        }
    }

    /// Polls until `stop`, then stops tracking and returns the device to 9600.
    pub(super) fn run(mut self, stop: &AtomicBool) -> anyhow::Result<()> {
        let mut next = Instant::now();
        let mut outcome = Ok(());
        while !stop.load(Ordering::SeqCst) {
            let now = Instant::now();
            if now < next {
                std::thread::sleep((next - now).min(Duration::from_millis(20)));
                continue;
            }
            if let Err(e) = self.ask() {
                outcome = Err(e);
                break;
            }
            next = self.schedule(Instant::now());
        }
        if let Err(e) = self.client.close() {
            tracing::warn!("--igtl-poll: closing the session: {e}");
        }
        outcome
    }

    /// One `BX` through the relay, and its reply.
    fn ask(&mut self) -> anyhow::Result<()> {
        let replies = self.relay.stats().replies;
        {
            let port = self.client.transport_mut();
            let mut io = ProxyIo::new(port, None, self.log, self.session);
            self.relay
                .on_client_bytes(&self.bx, None, &mut io)
                .context("--igtl-poll: writing BX")?;
        }
        let deadline = Instant::now() + REPLY_TIMEOUT;
        while self.relay.stats().replies == replies {
            if Instant::now() >= deadline {
                bail!("--igtl-poll: the device did not answer BX within {REPLY_TIMEOUT:?}");
            }
            let port = self.client.transport_mut();
            {
                let mut fds = [PollFd::new(port.fd(), PollFlags::POLLIN)];
                match poll(&mut fds, PollTimeout::from(20u16)) {
                    Ok(_) | Err(nix::errno::Errno::EINTR) => {}
                    Err(e) => return Err(anyhow::Error::from(e).context("poll")),
                }
            }
            match port.read(&mut self.buf).context("--igtl-poll: reading")? {
                DeviceRead::Data(n) => {
                    let read_at = Instant::now();
                    let bytes = self.buf.get(..n).unwrap_or(&[]);
                    let mut io = ProxyIo::new(port, None, self.log, self.session);
                    self.relay
                        .on_device_bytes(bytes, read_at, &mut io)
                        .context("--igtl-poll: relaying the reply")?;
                }
                DeviceRead::Empty => {}
                DeviceRead::Gone => bail!("--igtl-poll: the device went away"),
            }
        }
        Ok(())
    }

    /// When to ask next, from the frame number of the reply just read.
    fn schedule(&mut self, now: Instant) -> Instant {
        let Some(frame) = self.session.last_frame_number else {
            return now + RETRY;
        };
        match self.last_new {
            Some((_, prev)) if prev == frame => return now + RETRY,
            Some((at, prev)) if frame > prev => {
                let per = now.saturating_duration_since(at) / (frame - prev);
                let per = per.clamp(Duration::from_millis(2), Duration::from_millis(200));
                // A slow average: one late reply does not move it much.
                self.period = (self.period * 7 + per) / 8;
            }
            _ => {}
        }
        self.last_new = Some((now, frame));
        now + self.period * 9 / 10
    }
}
