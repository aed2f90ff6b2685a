//! One device's thread: set it up with emcal-ndi's typed client over the serial port, then poll
//! `BX` and pass on new frames until stopped; closing returns the device to 9600.

use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::Instant;

use anyhow::{Context, bail};
use crossbeam_channel::Sender;
use emcal_ndi::client::requests::Phsr;
use emcal_ndi::client::{Client, DEFAULT_BAUD, Transport};

use super::frame_record;
use super::{DeviceInfo, DeviceSetup, DeviceStats, FrameDedup, RecordEvent, Role, Startup};
use crate::io::serial::DevicePort;

/// Sets up one device; `Err` before tracking is reported through `ready`.
fn setup_device(setup: &DeviceSetup) -> anyhow::Result<(Client<DevicePort>, DeviceInfo)> {
    let name = setup.role.name();
    let path = &setup.path;
    let port = DevicePort::open(path, DEFAULT_BAUD)
        .with_context(|| format!("{name}: opening {}", path.display()))?;
    let mut client = Client::new(port, setup.client.clone());
    client
        .connect()
        .with_context(|| format!("{name}: connecting to {}", path.display()))?;
    let ver = client
        .send(&emcal_ndi::client::requests::Ver(0))
        .with_context(|| format!("{name}: VER 0"))?;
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
    check_handles(&mut client, setup, &handles)?;
    client
        .start_tracking()
        .with_context(|| format!("{name}: TSTART"))?;
    for (command, code) in client.take_warnings() {
        tracing::warn!("{name}: `{command}` answered WARNING{code:02X}");
    }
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

/// Refuses a session without the tools asked for, or without any tool.
fn check_handles<T: Transport>(
    client: &mut Client<T>,
    setup: &DeviceSetup,
    handles: &[u8],
) -> anyhow::Result<()> {
    let name = setup.role.name();
    let missing: Vec<String> = setup
        .tools
        .iter()
        .filter(|h| !handles.contains(h))
        .map(|h| format!("{h:02X}"))
        .collect();
    if !missing.is_empty() {
        let all = client.send(&Phsr(0)).map(|p| {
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
        bail!(
            "{name}: {} has no tool to track{hint}",
            setup.path.display()
        );
    }
    Ok(())
}

/// The thread of one device: set up, report ready, poll until stopped, close.
pub(super) fn device_thread(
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
        .with_context(|| format!("{}: closing {}", role.name(), setup.path.display()))?;
    Ok(stats)
}
