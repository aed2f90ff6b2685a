//! A recording session: one thread per device (an Aurora, optionally a Polaris-type optical
//! reference speaking the same protocol), frames arriving on a channel, into whatever the caller
//! routes them to (`emcal record` writes one MCAP log; `emcal demo` its calibration and validation
//! logs).
//!
//! [`start`] connects every device on its own thread ([`device`]: emcal-ndi's typed client over
//! the serial port: probe, `INIT`, `COMM`, `VER 0`, passive tools with `PHRQ`/`PVWR`, wired tools
//! with `PHSR`/`PINIT`, `PENA`, `TSTART`), then polls `BX` at several times the frame rate and
//! passes on every reply that carries a frame not seen before (the first arrival of each
//! (handle, frame) is kept, [`FrameDedup`]; a fast poller sees each frame more than once).
//! `log_time` is the host time when the reply's last byte arrived. [`drive`] hands the frames to
//! a route until a deadline or a stop; [`Recording::finish`] stops the devices and returns them
//! to 9600.

mod device;
mod frames;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use anyhow::Context;
use crossbeam_channel::{Receiver, RecvTimeoutError};
use emcal_log::{FrameRecord, FrameTopic};
use emcal_ndi::client::ClientOptions;
use emcal_ndi::client::wall_ns as now_ns;
use indicatif::{ProgressBar, ProgressStyle};

pub use emcal_sim::Role;
pub use frames::{Counts, FrameDedup, frame_record, session_info};

/// The log topic of a device's frames.
pub fn topic(role: Role) -> FrameTopic {
    match role {
        Role::Em => FrameTopic::AuroraFrames,
        Role::Reference => FrameTopic::ReferenceFrames,
    }
}

/// A passive tool to load with its tool definition file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RomSpec {
    /// The handle the user expects the device to assign.
    pub handle: u8,
    /// Where the file came from (for messages and metadata).
    pub path: PathBuf,
    /// Its bytes.
    pub data: Vec<u8>,
}

impl RomSpec {
    /// Reads the file.
    pub fn load(handle: u8, path: &Path) -> anyhow::Result<RomSpec> {
        let data = std::fs::read(path)
            .with_context(|| format!("cannot read the tool definition file {}", path.display()))?;
        Ok(RomSpec {
            handle,
            path: path.to_path_buf(),
            data,
        })
    }
}

/// How to set up and poll one device.
#[derive(Debug, Clone)]
pub struct DeviceSetup {
    /// EM tracker or reference.
    pub role: Role,
    /// Its serial port.
    pub path: PathBuf,
    /// Link options.
    pub client: ClientOptions,
    /// Enable only these handles (empty: all).
    pub tools: Vec<u8>,
    /// Passive tools to load first.
    pub roms: Vec<RomSpec>,
    /// Time between two BX polls.
    pub poll_interval: Duration,
}

impl DeviceSetup {
    /// A setup with the default link options, all tools, no ROMs, 5 ms polling.
    pub fn new(role: Role, path: &Path) -> DeviceSetup {
        DeviceSetup {
            role,
            path: path.to_path_buf(),
            client: ClientOptions::default(),
            tools: Vec::new(),
            roms: Vec::new(),
            poll_interval: Duration::from_millis(5),
        }
    }
}

/// What a device said about itself once it was tracking.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceInfo {
    /// EM tracker or reference.
    pub role: Role,
    /// Its serial port.
    pub path: PathBuf,
    /// The `VER 0` text.
    pub ver0: String,
    /// The system serial number (`NDI S/N` of `VER 0`).
    pub serial: Option<String>,
    /// The handles enabled for tracking.
    pub handles: Vec<u8>,
    /// Passive tools: (requested handle, assigned handle, file).
    pub roms: Vec<(u8, u8, PathBuf)>,
    /// The link rate.
    pub baud: u32,
}

/// Counts of one device's polling.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeviceStats {
    /// BX replies read.
    pub replies: u64,
    /// Replies passed on (at least one new frame).
    pub frames: u64,
    /// Replies that only repeated frames already passed on.
    pub repeats: u64,
}

/// What the device threads report.
#[derive(Debug)]
// Frames are the common case and stay on the stack (no allocation per frame).
#[allow(clippy::large_enum_variant)]
pub enum RecordEvent {
    /// A reply with at least one new (handle, frame).
    Frame(Role, FrameRecord),
    /// A device failed (the message names it); its thread has ended.
    Failed(String),
}

/// What [`Recording::finish`] returns.
#[derive(Debug, Default)]
pub struct Finished {
    /// Per device, its counts.
    pub stats: Vec<(Role, DeviceStats)>,
    /// Events still queued when polling stopped, in arrival order.
    pub rest: Vec<RecordEvent>,
}

/// A running session: one thread per device, frames arriving on a channel.
#[derive(Debug)]
pub struct Recording {
    rx: Receiver<RecordEvent>,
    stop: Arc<AtomicBool>,
    threads: Vec<(Role, JoinHandle<anyhow::Result<DeviceStats>>)>,
    /// The devices, in the order of the setups.
    pub infos: Vec<DeviceInfo>,
}

pub(crate) enum Startup {
    Ready(DeviceInfo),
    Failed(anyhow::Error),
}

/// Connects every device (each on its own thread), sets it up and starts tracking; returns once
/// all are tracking, or the first error (after stopping the others). `stop` ends the polling.
pub fn start(setups: Vec<DeviceSetup>, stop: Arc<AtomicBool>) -> anyhow::Result<Recording> {
    let (tx, rx) = crossbeam_channel::bounded::<RecordEvent>(4096);
    let (ready_tx, ready_rx) = crossbeam_channel::unbounded::<(usize, Startup)>();
    let own_stop = Arc::new(AtomicBool::new(false));
    let mut threads = Vec::new();
    let n = setups.len();
    for (i, setup) in setups.into_iter().enumerate() {
        let tx = tx.clone();
        let ready_tx = ready_tx.clone();
        let stop = Arc::clone(&stop);
        let own_stop = Arc::clone(&own_stop);
        let role = setup.role;
        let handle = thread::Builder::new()
            .name(format!("record-{}", role.name()))
            .spawn(move || device::device_thread(i, setup, &tx, &ready_tx, &stop, &own_stop))
            .context("cannot start a device thread")?;
        threads.push((role, handle));
    }
    drop(ready_tx);
    let mut infos: Vec<Option<DeviceInfo>> = vec![None; n];
    let mut failure = None;
    for _ in 0..n {
        match ready_rx.recv() {
            Ok((i, Startup::Ready(info))) => {
                if let Some(slot) = infos.get_mut(i) {
                    *slot = Some(info);
                }
            }
            Ok((_, Startup::Failed(e))) => {
                failure = Some(e);
                break;
            }
            Err(_) => {
                failure = Some(anyhow::anyhow!("a device thread ended before it was ready"));
                break;
            }
        }
    }
    let recording = Recording {
        rx,
        stop: own_stop,
        threads,
        infos: infos.into_iter().flatten().collect(),
    };
    if let Some(e) = failure {
        let _ = recording.finish();
        return Err(e);
    }
    Ok(recording)
}

impl Recording {
    /// The next event, waiting at most `timeout`; `None` on timeout (or when every device thread
    /// has ended).
    pub fn next(&self, timeout: Duration) -> Option<RecordEvent> {
        match self.rx.recv_timeout(timeout) {
            Ok(e) => Some(e),
            Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => None,
        }
    }

    /// Stops polling, stops tracking, returns the devices to 9600 and joins the threads. Frames
    /// still queued are returned (in arrival order), so that nothing polled is lost.
    pub fn finish(self) -> anyhow::Result<Finished> {
        self.stop.store(true, Ordering::SeqCst);
        let mut rest = Vec::new();
        let mut stats = Vec::new();
        let mut failure = None;
        for (role, handle) in self.threads {
            // Drain while joining so a thread blocked on a full channel can end.
            while !handle.is_finished() {
                if let Ok(e) = self.rx.recv_timeout(Duration::from_millis(20)) {
                    rest.push(e);
                }
            }
            match handle.join() {
                Ok(Ok(s)) => stats.push((role, s)),
                Ok(Err(e)) => {
                    failure.get_or_insert(e.context(format!("{} device", role.name())));
                }
                Err(_) => {
                    failure.get_or_insert(anyhow::anyhow!("the {} thread panicked", role.name()));
                }
            }
        }
        rest.extend(self.rx.try_iter());
        match failure {
            Some(e) => Err(e),
            None => Ok(Finished { stats, rest }),
        }
    }
}

/// A progress line on stderr (hidden when stderr is not a terminal).
pub fn progress(prefix: &str) -> ProgressBar {
    let pb = ProgressBar::new_spinner();
    pb.set_style(
        ProgressStyle::with_template("{spinner} {prefix} {msg} [{elapsed}]")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    pb.set_prefix(prefix.to_owned());
    pb.enable_steady_tick(Duration::from_millis(200));
    pb
}

/// Where [`drive`] hands each recorded frame.
pub type Route<'a> = dyn FnMut(Role, &FrameRecord) -> anyhow::Result<()> + 'a;

/// What [`drive`] did.
#[derive(Debug, Default)]
pub struct Driven {
    /// Frames and tools seen.
    pub counts: Counts,
    /// Per device, its polling counts.
    pub stats: Vec<(Role, DeviceStats)>,
}

/// Drives a recording until host time `until` (ns since the Unix epoch; `None`: no limit) or
/// `stop`, handing every frame to `route` and showing the counts on `pb`; then finishes the
/// recording (devices stopped and back at 9600) and hands on every frame still queued: a frame
/// that was polled is recorded, even when its reply arrived just after `until` (a caller that
/// needs a hard window filters in `route`). A device failure or an error of `route` ends it with
/// that error (after finishing).
pub fn drive(
    recording: Recording,
    until: Option<u64>,
    stop: &AtomicBool,
    pb: &ProgressBar,
    label: &str,
    route: &mut Route<'_>,
) -> anyhow::Result<Driven> {
    let mut counts = Counts::default();
    let mut failure = None;
    let mut last = Instant::now();
    let before_end = |t: u64| until.is_none_or(|u| t < u);
    while before_end(now_ns()) && !stop.load(Ordering::SeqCst) {
        match recording.next(Duration::from_millis(50)) {
            Some(RecordEvent::Frame(role, rec)) => {
                counts.add(role, &rec);
                if let Err(e) = route(role, &rec) {
                    failure = Some(e);
                    break;
                }
            }
            Some(RecordEvent::Failed(msg)) => {
                failure = Some(anyhow::anyhow!("{msg}"));
                break;
            }
            None => {}
        }
        if last.elapsed() >= Duration::from_millis(200) {
            let left = until
                .map(|u| {
                    let s = u.saturating_sub(now_ns()) as f64 / 1e9;
                    format!(" ({s:.1} s left)")
                })
                .unwrap_or_default();
            pb.set_message(format!("{label}: {}{left}", counts.line()));
            last = Instant::now();
        }
    }
    let finished = recording.finish();
    if let Some(e) = failure {
        return Err(e);
    }
    let Finished { stats, rest } = finished?;
    for event in rest {
        if let RecordEvent::Frame(role, rec) = event {
            counts.add(role, &rec);
            route(role, &rec)?;
        }
    }
    Ok(Driven { counts, stats })
}
