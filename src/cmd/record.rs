//! `emcal record`: records a calibration session from one EM tracker (an Aurora) and, optionally,
//! one optical reference (a Polaris-type tracker speaking the same protocol) into one MCAP log
//! (`interfaces.md`, "MCAP logs": `/aurora/frames`, `/reference/frames`).
//!
//! The session itself is [`crate::record`] (one thread per device, typed NDI client, frame
//! dedup); this module parses the flags, writes the log and shows a live count on stderr.
//! `--duration` or SIGINT/SIGTERM ends the session, the devices are stopped and returned to 9600,
//! and the log is finalised.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use emcal_log::{FrameRecord, LogOptions, LogWriter};
use emcal_ndi::client::{ClientOptions, wall_ns};

use crate::record::{
    DeviceSetup, Driven, Role, RomSpec, drive, progress, session_info, start, topic,
};
use emcal_calib::parse_handle;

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
        .map(|d| wall_ns().saturating_add((d * 1e9) as u64));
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
}
