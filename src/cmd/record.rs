//! `emcal record`: records a calibration session from one EM tracker (an Aurora) and, optionally,
//! one optical reference (a Polaris-type tracker speaking the same protocol) into one MCAP log
//! (`interfaces.md`, "MCAP logs": `/aurora/frames`, `/reference/frames`).
//!
//! One thread per device ([`start`]): it connects with [`NdiClient`] (probe, `INIT`, `COMM`,
//! `VER 0`, passive tools with `PHRQ`/`PVWR`, wired tools with `PHSR`/`PINIT`, `PENA`, `TSTART`),
//! then polls `BX` at several times the frame rate and passes on every reply that carries a frame
//! not seen before (the first arrival of each (handle, frame) is kept; a fast poller sees each frame
//! more than once). `log_time` is the host time when the reply's last byte arrived. The main thread
//! writes the log and shows a live count on stderr; `--duration` or SIGINT/SIGTERM ends the session,
//! the devices are stopped and returned to 9600, and the log is finalised.
//!
//! `emcal demo` drives the same [`start`] / [`Recording`] to record its calibration and validation
//! sessions.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};
use emcal_log::{FrameRecord, FrameTopic, LogOptions, LogWriter, SessionInfo};
use emcal_ndi::codec::bx::BxReply;
use indicatif::{ProgressBar, ProgressStyle};

use crate::data::parse_handle;
use crate::ndiclient::{ClientOptions, NdiClient};

/// Flags of `emcal record`.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// The EM tracker's serial port (e.g. /dev/ttyUSB0, or the link of `emcal sim`).
    #[arg(long, value_name = "PATH")]
    pub device: PathBuf,
    /// The optical reference tracker's serial port (Polaris-type, same protocol).
    #[arg(long, value_name = "PATH")]
    pub reference: Option<PathBuf>,
    /// The MCAP log to write (replaced if it exists).
    #[arg(long, value_name = "FILE.mcap")]
    pub out: PathBuf,
    /// Stop after this many seconds of tracking (default: until SIGINT/SIGTERM).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Enable only these EM port handles (comma-separated hex, e.g. 0A,0B; default: every tool).
    #[arg(long, value_name = "HANDLES", value_delimiter = ',', value_parser = parse_handle)]
    pub tools: Vec<u8>,
    /// A passive tool of the reference and its tool definition (ROM) file, e.g. `01=body.rom`
    /// (repeatable; loaded in order with PHRQ + PVWR; HANDLE is the handle the device is expected
    /// to assign).
    #[arg(long = "reference-rom", value_name = "HANDLE=FILE", value_parser = parse_rom_arg)]
    pub reference_rom: Vec<(u8, PathBuf)>,
    /// The baud rate to switch both links to after INIT (a COMM rate; 9600 stays).
    #[arg(long, value_name = "B", default_value_t = 115_200)]
    pub baud: u32,
    /// Poll each device this often (ms); several times its frame rate by default (5 ms: 5× the
    /// Aurora's 40 Hz, 3× a Polaris's 60 Hz).
    #[arg(long, value_name = "MS", default_value_t = 5.0)]
    pub poll_ms: f64,
}

/// Parses `HANDLE=FILE`.
pub fn parse_rom_arg(s: &str) -> Result<(u8, PathBuf), String> {
    let (h, f) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}` is not HANDLE=FILE (e.g. 01=body.rom)"))?;
    if f.is_empty() {
        return Err(format!("`{s}` names no file"));
    }
    Ok((parse_handle(h)?, PathBuf::from(f)))
}

pub use crate::simsource::Role;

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

enum Startup {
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
            .spawn(move || device_thread(i, setup, &tx, &ready_tx, &stop, &own_stop))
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

/// Sets up one device; `Err` before tracking is reported through `ready`.
fn setup_device(setup: &DeviceSetup) -> anyhow::Result<(NdiClient, DeviceInfo)> {
    let name = setup.role.name();
    let path = &setup.path;
    let mut client = NdiClient::open(path, setup.client.clone())
        .with_context(|| format!("{name}: opening {}", path.display()))?;
    client
        .connect()
        .with_context(|| format!("{name}: connecting to {}", path.display()))?;
    let ver = client.ver(0).with_context(|| format!("{name}: VER 0"))?;
    let serial = ver.serial_number().map(str::to_owned);
    // Stale handles go; before passive tools are loaded, every handle (a previous session's PHRQ
    // handles are still allocated, and PHRQ would run out).
    let option = if setup.roms.is_empty() { 1 } else { 0 };
    client
        .free_handles(option)
        .with_context(|| format!("{name}: freeing old port handles"))?;
    let mut roms = Vec::new();
    for rom in &setup.roms {
        let h = client.load_passive_tool(&rom.data).with_context(|| {
            format!(
                "{name}: loading the passive tool {} ({:02X})",
                rom.path.display(),
                rom.handle
            )
        })?;
        if h != rom.handle {
            tracing::warn!(
                "{name}: {} was given handle {h:02X}, not {:02X}; it is logged as {h:02X}",
                rom.path.display(),
                rom.handle
            );
        }
        roms.push((rom.handle, h, rom.path.clone()));
    }
    client
        .init_wired_tools()
        .with_context(|| format!("{name}: initialising the tools"))?;
    let passive: Vec<u8> = roms.iter().map(|r| r.1).collect();
    let wanted = &setup.tools;
    let handles = client
        .enable_tools(|h| wanted.is_empty() || wanted.contains(&h) || passive.contains(&h))
        .with_context(|| format!("{name}: enabling the tools"))?;
    let missing: Vec<String> = wanted
        .iter()
        .filter(|h| !handles.contains(h))
        .map(|h| format!("{h:02X}"))
        .collect();
    if !missing.is_empty() {
        let all = client.phsr(0).map(|p| {
            p.0.iter()
                .map(|e| format!("{:02X}", e.handle))
                .collect::<Vec<_>>()
                .join(",")
        });
        bail!(
            "{name}: no tool on handle(s) {} (the device has: {})",
            missing.join(","),
            all.unwrap_or_else(|e| format!("unknown: {e:#}"))
        );
    }
    if handles.is_empty() {
        let hint = if setup.role == Role::Reference && setup.roms.is_empty() {
            " (passive tools need their tool definition files: --reference-rom HANDLE=FILE)"
        } else {
            ""
        };
        bail!("{name}: {} has no tool to track{hint}", path.display());
    }
    client
        .start_tracking()
        .with_context(|| format!("{name}: TSTART"))?;
    let info = DeviceInfo {
        role: setup.role,
        path: path.clone(),
        ver0: ver.0.clone(),
        serial,
        handles,
        roms,
        baud: client.baud(),
    };
    Ok((client, info))
}

fn device_thread(
    index: usize,
    setup: DeviceSetup,
    tx: &Sender<RecordEvent>,
    ready: &Sender<(usize, Startup)>,
    stop: &AtomicBool,
    own_stop: &AtomicBool,
) -> anyhow::Result<DeviceStats> {
    let role = setup.role;
    let (mut client, info) = match setup_device(&setup) {
        Ok(x) => x,
        Err(e) => {
            let msg = format!("{e:#}");
            let _ = ready.send((index, Startup::Failed(e)));
            bail!("{msg}");
        }
    };
    let _ = ready.send((index, Startup::Ready(info)));
    let mut stats = DeviceStats::default();
    let mut dedup = FrameDedup::default();
    let stopped = || stop.load(Ordering::SeqCst) || own_stop.load(Ordering::SeqCst);
    while !stopped() {
        let started = Instant::now();
        let frame = match client.bx() {
            Ok(f) => f,
            Err(e) => {
                let msg = format!("{}: {e:#}", role.name());
                let _ = tx.send(RecordEvent::Failed(msg.clone()));
                bail!("{msg}");
            }
        };
        stats.replies += 1;
        let record = frame_record(frame.log_time, &frame.reply);
        if dedup.is_new(&record) {
            stats.frames += 1;
            if tx.send(RecordEvent::Frame(role, record)).is_err() {
                break;
            }
        } else {
            stats.repeats += 1;
        }
        let next = started + setup.poll_interval;
        let now = Instant::now();
        if next > now {
            thread::sleep(next - now);
        }
    }
    client
        .close()
        .with_context(|| format!("{}: closing", role.name()))?;
    Ok(stats)
}

/// The log record of one BX reply (at most [`emcal_log::MAX_TOOLS`] tools; more are dropped with
/// a warning).
pub fn frame_record(log_time: u64, reply: &BxReply) -> FrameRecord {
    let (record, dropped) = emcal_proxy::records::bx_record(log_time, &reply.handles);
    if dropped > 0 {
        tracing::warn!(
            "a reply with {} tools: only the first {} are logged",
            reply.handles.len(),
            emcal_log::MAX_TOOLS
        );
    }
    record
}

/// Keeps the first arrival of each (handle, frame): a reply is new when one of its tools carries a
/// frame number other than the last one passed on for its handle.
#[derive(Debug, Clone)]
pub struct FrameDedup {
    last: [Option<u32>; 256],
}

impl Default for FrameDedup {
    fn default() -> Self {
        FrameDedup { last: [None; 256] }
    }
}

impl FrameDedup {
    /// Whether `record` carries a new frame; remembers its frames.
    pub fn is_new(&mut self, record: &FrameRecord) -> bool {
        let mut new = false;
        for tool in record.tools() {
            let Some(frame) = tool.frame else { continue };
            let slot = &mut self.last[usize::from(tool.handle)];
            if *slot != Some(frame) {
                *slot = Some(frame);
                new = true;
            }
        }
        new
    }
}

/// The `emcal.session` metadata of a recording.
pub fn session_info(infos: &[DeviceInfo], extra: &[(&str, String)]) -> SessionInfo {
    let hex = |v: &[u8]| {
        v.iter()
            .map(|h| format!("{h:02X}"))
            .collect::<Vec<_>>()
            .join(",")
    };
    let mut map = BTreeMap::new();
    map.insert("source".to_owned(), "emcal record".to_owned());
    let mut info = SessionInfo {
        emcal_version: Some(env!("CARGO_PKG_VERSION").to_owned()),
        ..SessionInfo::default()
    };
    for d in infos {
        let key = d.role.name();
        map.insert(format!("{key}_port"), d.path.display().to_string());
        map.insert(format!("{key}_handles"), hex(&d.handles));
        map.insert(format!("{key}_baud"), d.baud.to_string());
        match d.role {
            Role::Em => {
                info.device_version = Some(d.ver0.clone());
                info.device_serial = d.serial.clone();
            }
            Role::Reference => {
                map.insert("reference_version".to_owned(), d.ver0.clone());
                if let Some(s) = &d.serial {
                    map.insert("reference_serial".to_owned(), s.clone());
                }
                let roms: Vec<String> = d
                    .roms
                    .iter()
                    .map(|(_, h, p)| format!("{h:02X}={}", p.display()))
                    .collect();
                if !roms.is_empty() {
                    map.insert("reference_roms".to_owned(), roms.join(";"));
                }
            }
        }
    }
    for (k, v) in extra {
        map.insert((*k).to_owned(), v.clone());
    }
    info.extra = map;
    info
}

/// Live counts for the progress line and the summary.
#[derive(Debug, Default, Clone)]
pub struct Counts {
    /// Per role (in order of first arrival): messages, handles seen `ok`.
    pub roles: Vec<(Role, u64, std::collections::BTreeSet<u8>)>,
}

impl Counts {
    /// Counts one message.
    pub fn add(&mut self, role: Role, record: &FrameRecord) {
        let i = match self.roles.iter().position(|r| r.0 == role) {
            Some(i) => i,
            None => {
                self.roles.push((role, 0, Default::default()));
                self.roles.len() - 1
            }
        };
        if let Some(entry) = self.roles.get_mut(i) {
            entry.1 += 1;
            for t in record.tools() {
                if t.status == emcal_log::ToolStatus::Ok {
                    entry.2.insert(t.handle);
                }
            }
        }
    }

    /// `aurora 1234 frames (tools 0A) · reference 2000 frames (tools 01)`.
    pub fn line(&self) -> String {
        self.roles
            .iter()
            .map(|(role, n, seen)| {
                let tools = seen
                    .iter()
                    .map(|h| format!("{h:02X}"))
                    .collect::<Vec<_>>()
                    .join(" ");
                format!("{} {n} frames (tools {tools})", role.name())
            })
            .collect::<Vec<_>>()
            .join(" · ")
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
    while before_end(crate::ndiclient::now_ns()) && !stop.load(Ordering::SeqCst) {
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
                    let s = u.saturating_sub(crate::ndiclient::now_ns()) as f64 / 1e9;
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

/// Runs `emcal record`.
pub fn run(args: RecordArgs) -> anyhow::Result<ExitCode> {
    if let Some(d) = args.duration
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration must be a positive number of seconds, not {d}");
    }
    if !(args.poll_ms.is_finite() && args.poll_ms >= 0.0 && args.poll_ms <= 1000.0) {
        bail!("--poll-ms must be in [0, 1000], not {}", args.poll_ms);
    }
    if emcal_ndi::Baud::from_bits_per_second(args.baud).is_none() {
        bail!(
            "--baud {} is not a COMM rate (9600, 14400, 19200, 38400, 57600, 115200, 230400, 921600)",
            args.baud
        );
    }
    if !args.reference_rom.is_empty() && args.reference.is_none() {
        bail!("--reference-rom needs --reference");
    }
    let roms = args
        .reference_rom
        .iter()
        .map(|(h, p)| RomSpec::load(*h, p))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let stop = crate::io::pty::stop_on_signals()?;
    let client = ClientOptions::default().with_baud(args.baud);
    let poll_interval = Duration::from_secs_f64(args.poll_ms / 1000.0);
    let mut setups = vec![DeviceSetup {
        client: client.clone(),
        tools: args.tools.clone(),
        poll_interval,
        ..DeviceSetup::new(Role::Em, &args.device)
    }];
    if let Some(r) = &args.reference {
        setups.push(DeviceSetup {
            client,
            roms,
            poll_interval,
            ..DeviceSetup::new(Role::Reference, r)
        });
    }
    let mut writer = LogWriter::create(&args.out, LogOptions::default())
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let recording = start(setups, Arc::clone(&stop))?;
    writer
        .session(&session_info(&recording.infos, &[]))
        .context("writing the session metadata")?;
    for d in &recording.infos {
        tracing::info!(
            "{}: {} at {} baud, tools {:02X?}, S/N {}",
            d.role.name(),
            d.path.display(),
            d.baud,
            d.handles,
            d.serial.as_deref().unwrap_or("unknown")
        );
    }
    let pb = progress("recording");
    let started = Instant::now();
    let until = args
        .duration
        .map(|d| crate::ndiclient::now_ns().saturating_add((d * 1e9) as u64));
    let mut bad_records = 0u64;
    let driven = {
        let mut route = |role: Role, record: &FrameRecord| -> anyhow::Result<()> {
            match writer.frame(topic(role), record) {
                Ok(()) => {}
                Err(emcal_log::Error::InvalidRecord { .. }) => bad_records += 1,
                Err(e) => return Err(anyhow::Error::from(e).context("writing the log")),
            }
            writer
                .maybe_flush(Instant::now())
                .context("writing the log")?;
            Ok(())
        };
        drive(recording, until, &stop, &pb, "recording", &mut route)
    };
    let interrupted = stop.load(Ordering::SeqCst);
    pb.finish_and_clear();
    writer
        .finish()
        .with_context(|| format!("finishing {}", args.out.display()))?;
    let Driven { counts, stats } = driven.map_err(|e| {
        e.context(format!(
            "recording stopped; {} holds what was recorded",
            args.out.display()
        ))
    })?;
    let seconds = started.elapsed().as_secs_f64();
    let repeats: u64 = stats.iter().map(|(_, s)| s.repeats).sum();
    println!(
        "recorded {} in {seconds:.1} s to {} ({repeats} repeated replies ignored{})",
        counts.line(),
        args.out.display(),
        if bad_records > 0 {
            format!(", {bad_records} invalid replies not logged")
        } else {
            String::new()
        }
    );
    if interrupted && args.duration.is_some() {
        return Ok(ExitCode::from(130));
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use emcal_ndi::codec::bx::{BxHandle, HandleData};

    #[test]
    fn rom_arguments() {
        assert_eq!(
            parse_rom_arg("01=body.rom"),
            Ok((1, PathBuf::from("body.rom")))
        );
        assert_eq!(
            parse_rom_arg("0a=x/y.rom"),
            Ok((0x0A, PathBuf::from("x/y.rom")))
        );
        assert!(parse_rom_arg("body.rom").is_err());
        assert!(parse_rom_arg("01=").is_err());
        assert!(parse_rom_arg("XYZ=a").is_err());
    }

    fn reply(frame: u32, status_b: u8) -> BxReply {
        let valid = HandleData::Valid {
            q: [1.0, 0.0, 0.0, 0.0],
            t: [1.5, -2.0, -250.25],
            rms: 0.1,
            port_status: 0x31,
            frame,
        };
        let b = match status_b {
            1 => valid,
            2 => HandleData::Missing {
                port_status: 0x71,
                frame,
            },
            _ => HandleData::Disabled,
        };
        BxReply {
            handles: vec![
                BxHandle {
                    handle: 0x0A,
                    data: valid,
                },
                BxHandle {
                    handle: 0x0B,
                    data: b,
                },
            ],
            system_status: 0,
        }
    }

    #[test]
    fn replies_become_records_and_repeats_are_dropped() {
        let r = frame_record(42, &reply(7, 2));
        assert_eq!(r.log_time, 42);
        let tools = r.tools();
        assert_eq!(tools.len(), 2);
        assert_eq!(tools[0].t, [1.5, -2.0, -250.25]);
        assert_eq!(tools[0].frame, Some(7));
        assert_eq!(tools[1].status, emcal_log::ToolStatus::Missing);
        assert!(tools[1].out_of_volume, "port status 0x40 sets the flag");
        let mut d = FrameDedup::default();
        assert!(d.is_new(&r));
        assert!(
            !d.is_new(&frame_record(43, &reply(7, 2))),
            "same frame again"
        );
        assert!(d.is_new(&frame_record(44, &reply(8, 2))));
        // Disabled tools carry no frame and never make a reply new on their own.
        let mut d2 = FrameDedup::default();
        let only_disabled = BxReply {
            handles: vec![BxHandle {
                handle: 0x0C,
                data: HandleData::Disabled,
            }],
            system_status: 0,
        };
        assert!(!d2.is_new(&frame_record(1, &only_disabled)));
    }

    #[test]
    fn counts_line_lists_tools_seen_ok() {
        let mut c = Counts::default();
        c.add(Role::Em, &frame_record(1, &reply(1, 2)));
        c.add(Role::Em, &frame_record(2, &reply(2, 1)));
        c.add(Role::Reference, &frame_record(2, &reply(2, 3)));
        assert_eq!(
            c.line(),
            "aurora 2 frames (tools 0A 0B) · reference 1 frames (tools 0A)"
        );
    }
}
