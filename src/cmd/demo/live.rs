//! The live demo: the virtual lab (`emcal sim`), the sessions recorded with `emcal record`'s
//! client, the fit, the proxy with the new calibration, a validation session through it, and the
//! scores (module docs of [`super`]).
//!
//! Calls into `cmd::record` (owned by the recorder; to move out of `cmd/`): `record::progress`,
//! `record::start`, `record::drive`, `record::topic`, `record::session_info` and the types
//! `DeviceSetup`, `DeviceInfo`, `Recording`, `Role`, `RomSpec`, `Route`, `Counts`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use emcal_calib::{FitOutcome, PairingChoice, parse_handle};
use emcal_log::{FrameRecord, FrameTopic, LogOptions, LogReader, LogWriter};
use emcal_sim::{Phase, Scenario, Scene};
use indicatif::ProgressBar;

use super::child::ChildProc;
use super::schedule::{Schedule, wait_until};
use super::score::{TruthTable, client_check, score_log};
use super::tables::{
    ClientCheck, DemoResult, LatencyRow, LiveFrames, OutsideBox, SessionsS, print_result,
};
use super::{DemoArgs, fit_and_save, load_scenario};
use crate::record::{self, DeviceSetup, Recording, Role, RomSpec};
use emcal_ndi::client::wall_ns as now_ns;

/// The contents of the tool definition file the demo hands to the virtual reference (which
/// accepts any; a real Polaris needs the marker geometry file of the tool).
const DEMO_ROM_TEXT: &[u8] =
    b"emcal demo: tool definition placeholder for the virtual reference's marker body";

/// Where the live demo leaves everything.
struct Paths {
    out: PathBuf,
    logs: PathBuf,
    links: PathBuf,
    scenario: PathBuf,
    rom: PathBuf,
    truth_log: PathBuf,
    aurora_link: PathBuf,
    reference_link: PathBuf,
    proxy_link: PathBuf,
    registration_log: PathBuf,
    calibration_log: PathBuf,
    proxy_log: PathBuf,
    validation_log: PathBuf,
    calibration: PathBuf,
    report: PathBuf,
}

impl Paths {
    fn new(out: &Path) -> Paths {
        let logs = out.join("logs");
        let links = out.join("links");
        Paths {
            out: out.to_path_buf(),
            scenario: out.join("scenario.toml"),
            rom: out.join("reference-tool.rom"),
            truth_log: logs.join("truth.mcap"),
            aurora_link: links.join("aurora"),
            reference_link: links.join("reference"),
            proxy_link: links.join("proxy"),
            registration_log: logs.join("registration.mcap"),
            calibration_log: logs.join("calibration.mcap"),
            proxy_log: logs.join("proxy.mcap"),
            validation_log: logs.join("validation.mcap"),
            calibration: out.join("calibration.json"),
            report: out.join("report.html"),
            logs,
            links,
        }
    }

    fn files(&self) -> BTreeMap<&'static str, String> {
        let s = |p: &Path| p.display().to_string();
        BTreeMap::from([
            ("dir", s(&self.out)),
            ("scenario", s(&self.scenario)),
            ("registration_log", s(&self.registration_log)),
            ("calibration_log", s(&self.calibration_log)),
            ("calibration", s(&self.calibration)),
            ("report", s(&self.report)),
            ("proxy_log", s(&self.proxy_log)),
            ("validation_log", s(&self.validation_log)),
            ("truth_log", s(&self.truth_log)),
        ])
    }
}

/// What every step of the live demo shares.
struct Lab<'a> {
    paths: Paths,
    roms: Vec<RomSpec>,
    stop: &'a Arc<AtomicBool>,
    pb: ProgressBar,
}

impl Lab<'_> {
    /// Both devices as the recorder sets them up, the EM tracker at `em_path`.
    fn setups(&self, em_path: &Path) -> Vec<DeviceSetup> {
        vec![
            DeviceSetup::new(Role::Em, em_path),
            DeviceSetup {
                roms: self.roms.clone(),
                ..DeviceSetup::new(Role::Reference, &self.paths.reference_link)
            },
        ]
    }

    /// Starts `emcal ARGS` and waits for its `ready LINK`.
    fn start_child(
        &self,
        name: &'static str,
        args: &[&std::ffi::OsStr],
        links: &[&Path],
    ) -> anyhow::Result<ChildProc> {
        let mut child = ChildProc::spawn(name, args)?;
        for link in links {
            child.wait_ready(link, Duration::from_secs(20), self.stop)?;
        }
        Ok(child)
    }

    fn check_stop(&self) -> anyhow::Result<()> {
        if self.stop.load(Ordering::SeqCst) {
            bail!("interrupted");
        }
        Ok(())
    }
}

/// The live demo.
pub(super) fn run(args: &DemoArgs) -> anyhow::Result<ExitCode> {
    let start = Instant::now();
    let stop = crate::io::pty::stop_on_signals()?;
    match live(args, &stop, start) {
        Ok(code) => Ok(code),
        Err(e) if stop.load(Ordering::SeqCst) => {
            tracing::debug!("stopped by a signal: {e:#}");
            eprintln!("emcal demo: interrupted; children stopped");
            Ok(ExitCode::from(130))
        }
        Err(e) => Err(e),
    }
}

/// The scenario written beside the logs, and the reference's passive bodies' tool definitions:
/// the marker body, and the base body if the scenario has one.
fn prepare(paths: &Paths, scenario: &Scenario) -> anyhow::Result<Vec<RomSpec>> {
    for d in [&paths.out, &paths.logs, &paths.links] {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    std::fs::write(&paths.scenario, scenario.to_toml_string())
        .with_context(|| format!("writing {}", paths.scenario.display()))?;
    std::fs::write(&paths.rom, DEMO_ROM_TEXT)
        .with_context(|| format!("writing {}", paths.rom.display()))?;
    let mut handles = vec![parse_handle(&scenario.reference.handle).map_err(anyhow::Error::msg)?];
    if scenario.reference.base_body {
        handles.push(parse_handle(&scenario.reference.base_handle).map_err(anyhow::Error::msg)?);
    }
    Ok(handles
        .iter()
        .map(|h| RomSpec {
            handle: *h,
            path: paths.rom.clone(),
            data: DEMO_ROM_TEXT.to_vec(),
        })
        .collect())
}

fn live(args: &DemoArgs, stop: &Arc<AtomicBool>, start: Instant) -> anyhow::Result<ExitCode> {
    let scenario = load_scenario(args)?;
    let scene = Scene::new(&scenario, scenario.seed).context("invalid scenario")?;
    let paths = Paths::new(&args.out);
    let roms = prepare(&paths, &scenario)?;
    let lab = Lab {
        paths,
        roms,
        stop,
        pb: record::progress("demo"),
    };
    let p = &lab.paths;

    lab.pb
        .set_message("starting the virtual Aurora and reference");
    let t0 = now_ns();
    let mut sim = lab.start_child(
        "sim",
        &[
            "sim".as_ref(),
            "--link".as_ref(),
            p.aurora_link.as_os_str(),
            "--reference-link".as_ref(),
            p.reference_link.as_os_str(),
            "--scenario".as_ref(),
            p.scenario.as_os_str(),
            "--truth-log".as_ref(),
            p.truth_log.as_os_str(),
        ],
        &[&p.aurora_link, &p.reference_link],
    )?;
    let schedule = Schedule {
        t0,
        registration_s: scene.trajectory(Phase::Registration).duration_s(),
        calibration_s: scene.trajectory(Phase::Calibration).duration_s(),
        validation_s: scene.trajectory(Phase::Validation).duration_s(),
        lag_s: (scenario.latency_ms.max(0.0) + scenario.reference.latency_ms.max(0.0)) / 1000.0
            + 3.0 * scenario.em.jitter_ms.max(scenario.reference.jitter_ms) / 1000.0,
    };
    let (infos, frames_by_phase) = record_sessions(&lab, &schedule)?;

    lab.pb
        .set_message("fitting latency, registration and the error field");
    let outcome = fit_and_save(
        &p.calibration_log,
        &p.registration_log,
        args.model.model,
        recorded_pairing(&infos),
        &p.calibration,
        &p.report,
    )
    .context("fitting the recorded sessions")?;
    lab.check_stop()?;

    // The proxy with the new calibration in front of the virtual Aurora.
    lab.pb.set_message("starting the proxy");
    let igtl_port = args.igtl_port.map(|n| n.to_string());
    let mut proxy_args: Vec<&std::ffi::OsStr> = vec![
        "proxy".as_ref(),
        "--device".as_ref(),
        p.aurora_link.as_os_str(),
        "--link".as_ref(),
        p.proxy_link.as_os_str(),
        "--calib".as_ref(),
        p.calibration.as_os_str(),
        "--log".as_ref(),
        p.proxy_log.as_os_str(),
    ];
    if let Some(port) = &igtl_port {
        proxy_args.push("--igtl-port".as_ref());
        proxy_args.push(port.as_ref());
    }
    let mut proxy = lab.start_child("proxy", &proxy_args, &[&p.proxy_link])?;
    let validation = record_validation(&lab, &schedule)?;
    lab.pb.set_message("stopping the proxy and the sim");
    proxy.stop_ok().context("stopping the proxy")?;
    sim.stop_ok().context("stopping the sim")?;

    let mut result = evaluate(&lab, &outcome, &validation)?;
    result.seed = Some(scenario.seed);
    result.latency.true_ms = serde_json::json!(scenario.latency_ms);
    result.frames = Some(LiveFrames {
        registration_messages: frames_by_phase[0],
        calibration_messages: frames_by_phase[1],
        validation_em_messages: validation.client_frames.len(),
        validation_reference_messages: validation.reference_frames.len(),
    });
    result.sessions_s = Some(SessionsS {
        registration: schedule.registration_s,
        calibration: schedule.calibration_s,
        validation: schedule.validation_s,
        validation_recorded: (validation.window.1 - validation.window.0) as f64 / 1e9,
    });
    result.seconds = start.elapsed().as_secs_f64();
    print_result(
        &result,
        args.json.json,
        "virtual Aurora and reference (record → fit → proxy → client), against the simulator's truth",
    )?;
    Ok(ExitCode::SUCCESS)
}

/// The pairing of the recorded sessions: the lowest EM handle when there are several, the first
/// assigned reference body (and the second as the base) when there are several.
fn recorded_pairing(infos: &[record::DeviceInfo]) -> PairingChoice {
    let em_handles = infos
        .iter()
        .find(|i| i.role == Role::Em)
        .map(|i| i.handles.clone())
        .unwrap_or_default();
    let assigned_ref: Vec<u8> = infos
        .iter()
        .find(|i| i.role == Role::Reference)
        .map(|i| i.roms.iter().map(|r| r.1).collect())
        .unwrap_or_default();
    PairingChoice {
        em_tool: (em_handles.len() > 1)
            .then(|| em_handles.iter().copied().min())
            .flatten(),
        ref_tool: (assigned_ref.len() > 1)
            .then(|| assigned_ref.first().copied())
            .flatten(),
        ref_base: assigned_ref.get(1).copied(),
        ..PairingChoice::default()
    }
}

/// Records the registration and calibration sessions, split by the schedule. Returns the
/// devices and the messages written per session.
fn record_sessions(
    lab: &Lab<'_>,
    schedule: &Schedule,
) -> anyhow::Result<(Vec<record::DeviceInfo>, [u64; 2])> {
    let p = &lab.paths;
    lab.pb.set_message("connecting to both devices");
    let recording = record::start(lab.setups(&p.aurora_link), Arc::clone(lab.stop))
        .context("connecting to the virtual devices")?;
    let infos = recording.infos.clone();
    let mut reg_writer = session_log(&p.registration_log, &recording, "registration")?;
    let mut cal_writer = session_log(&p.calibration_log, &recording, "calibration")?;
    let (reg_window, cal_window) = (schedule.registration(), schedule.calibration());
    let mut frames_by_phase = [0u64; 2];
    let label = "registration and calibration sessions";
    let counts = {
        let mut route = |role: Role, rec: &FrameRecord| -> anyhow::Result<()> {
            let t = rec.log_time;
            if t < reg_window.1 {
                reg_writer.frame(record::topic(role), rec)?;
                frames_by_phase[0] += 1;
            } else if t >= cal_window.0 && t < cal_window.1 {
                cal_writer.frame(record::topic(role), rec)?;
                frames_by_phase[1] += 1;
            }
            Ok(())
        };
        drive(lab, recording, cal_window.1, label, &mut route)?
    };
    reg_writer
        .finish()
        .context("finishing the registration log")?;
    cal_writer
        .finish()
        .context("finishing the calibration log")?;
    tracing::info!("calibration sessions recorded: {}", counts.line());
    Ok((infos, frames_by_phase))
}

/// A validation session recorded through the proxy.
struct Validation {
    window: (u64, u64),
    infos: Vec<record::DeviceInfo>,
    client_frames: Vec<FrameRecord>,
    reference_frames: Vec<FrameRecord>,
}

/// Records the next validation session that leaves enough time, through the proxy (and the
/// reference directly).
fn record_validation(lab: &Lab<'_>, schedule: &Schedule) -> anyhow::Result<Validation> {
    let min_len_s = (0.5 * schedule.validation_s).min(5.0);
    let mut k = 0u32;
    let window = loop {
        let (a, b) = schedule.validation(k);
        let begin = a.max(now_ns() + 500_000_000);
        if b > begin && (b - begin) as f64 / 1e9 >= min_len_s {
            break (begin, b);
        }
        k += 1;
        if k > 100 {
            bail!("no validation session in the schedule");
        }
    };
    wait_until(
        window.0,
        lab.stop,
        &lab.pb,
        "waiting for the validation session",
    )?;
    let recording = record::start(lab.setups(&lab.paths.proxy_link), Arc::clone(lab.stop))
        .context("connecting through the proxy")?;
    let infos = recording.infos.clone();
    let mut client_frames: Vec<FrameRecord> = Vec::new();
    let mut reference_frames: Vec<FrameRecord> = Vec::new();
    {
        let mut route = |role: Role, rec: &FrameRecord| -> anyhow::Result<()> {
            match role {
                Role::Em => client_frames.push(*rec),
                Role::Reference => reference_frames.push(*rec),
            }
            Ok(())
        };
        let label = "validation session through the proxy";
        drive(lab, recording, window.1, label, &mut route)?;
    }
    Ok(Validation {
        window,
        infos,
        client_frames,
        reference_frames,
    })
}

/// Table 2 of the validation session: `eval` on the merged validation log, the scores against
/// the simulator's truth, and the client's frames against the proxy's log.
fn evaluate(
    lab: &Lab<'_>,
    outcome: &FitOutcome,
    validation: &Validation,
) -> anyhow::Result<DemoResult> {
    let p = &lab.paths;
    lab.pb.set_message("evaluating");
    merge_validation(
        &p.proxy_log,
        &validation.reference_frames,
        &p.validation_log,
        &validation.infos,
    )?;
    let calibration = &outcome.calibration;
    let corrector = emcal_calib::calibfile::corrector(calibration, false);
    let pairing = emcal_calib::pairing_for(calibration, &PairingChoice::default())?;
    let log = crate::console::load_log(&p.validation_log)?;
    let ev = emcal_calib::evaluate_log(calibration, &corrector, &log, &pairing)?;
    let (raw, cor) = score_log(&p.validation_log, &p.truth_log, pairing.em_tool)?;
    let (frames, matched, max) = client_check(&validation.client_frames, &p.proxy_log)?;
    lab.pb.finish_and_clear();
    let s = outcome.report.clone();
    Ok(DemoResult {
        mode: "live",
        seed: None,
        table1_registration_residual_mm: s.registration_residual_mm,
        table2_truth: TruthTable::new(&raw, &cor),
        table2_eval: ev,
        outside_box: OutsideBox::from(&ev),
        latency: LatencyRow {
            estimated_ms: s.latency_ms,
            true_ms: serde_json::Value::Null,
        },
        fit: s,
        client: Some(ClientCheck {
            frames,
            matched,
            max_position_difference_mm: max,
        }),
        frames: None,
        sessions_s: None,
        correct: None,
        files: p.files(),
        seconds: 0.0,
    })
}

/// [`record::drive`] until host time `until`; `stop` makes it an error.
fn drive(
    lab: &Lab<'_>,
    recording: Recording,
    until: u64,
    label: &str,
    route: &mut record::Route<'_>,
) -> anyhow::Result<record::Counts> {
    let driven = record::drive(recording, Some(until), lab.stop, &lab.pb, label, route)?;
    lab.check_stop()?;
    Ok(driven.counts)
}

/// A log writer for one recorded session.
fn session_log(
    path: &Path,
    recording: &Recording,
    phase: &str,
) -> anyhow::Result<LogWriter<std::io::BufWriter<std::fs::File>>> {
    let mut w = LogWriter::create(path, LogOptions::default())
        .with_context(|| format!("cannot create {}", path.display()))?;
    let info = record::session_info(
        &recording.infos,
        &[
            ("phase", phase.to_owned()),
            ("source", "emcal demo".to_owned()),
        ],
    );
    w.session(&info)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(w)
}

/// Writes `validation.mcap`: every record of the proxy's log, with the reference frames recorded
/// at the same time merged in `log_time` order, and the session metadata.
fn merge_validation(
    proxy_log: &Path,
    reference: &[FrameRecord],
    out: &Path,
    infos: &[record::DeviceInfo],
) -> anyhow::Result<()> {
    let mut reader =
        LogReader::open(proxy_log).with_context(|| format!("reading {}", proxy_log.display()))?;
    let mut writer = LogWriter::create(out, LogOptions::default())
        .with_context(|| format!("cannot create {}", out.display()))?;
    let mut i = 0usize;
    emcal_log::copy_through(&mut reader, &mut writer, &[], |m, w| {
        while let Some(r) = reference.get(i).filter(|r| r.log_time <= m.log_time) {
            w.frame(FrameTopic::ReferenceFrames, r)?;
            i += 1;
        }
        Ok(())
    })
    .with_context(|| format!("copying {}", proxy_log.display()))?;
    for r in reference.get(i..).unwrap_or_default() {
        writer.frame(FrameTopic::ReferenceFrames, r)?;
    }
    let info = record::session_info(
        infos,
        &[
            ("phase", "validation".to_owned()),
            (
                "source",
                "emcal demo: the proxy's log with the reference recorded beside it".to_owned(),
            ),
        ],
    );
    writer.metadata("emcal.demo.validation", &info.to_map())?;
    writer
        .finish()
        .with_context(|| format!("finishing {}", out.display()))?;
    Ok(())
}
