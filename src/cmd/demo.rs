//! `emcal demo`: the whole pipeline on a virtual lab, no hardware (`interfaces.md`, "Command
//! line"; issue 4, "emcal demo").
//!
//! The live demo (the default):
//! 1. starts `emcal sim` (a child of this executable) with a virtual Aurora and a virtual
//!    Polaris-like reference on ptys and a truth log; its scenario plays a registration session
//!    (static poses with rotation), a calibration session (by default a robot grid over the cube)
//!    and a validation session (a sweep over the same cube) in real time, then repeats;
//! 2. records the registration and calibration sessions with the same client as `emcal record`
//!    (both devices, passive reference tool loaded with PHRQ/PVWR), split by the scenario's schedule;
//! 3. fits (latency, registration, model by cross-validation: `fit::fit`) and writes the
//!    calibration and the HTML report;
//! 4. starts `emcal proxy` with the new calibration in front of the virtual Aurora and connects a
//!    client through it (and to the reference directly) during a validation session;
//! 5. stops the proxy and the sim, merges the proxy's log with the reference frames into the
//!    validation log, and prints Table 1 (registration residual) and Table 2 (error before and after
//!    correction: against the simulator's truth, frame by frame from its truth log, and through
//!    `eval` on the validation log), and where it left everything.
//!
//! `--offline` runs the same fit/correct/eval steps on logs from `emcal simulate-log` instead.
//! Children are stopped (SIGTERM, then SIGKILL) on every exit path; SIGINT/SIGTERM end the demo.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read as _};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use crossbeam_channel::Receiver;
use emcal_log::{
    AURORA_CORRECTED, AURORA_FRAMES, FrameRecord, FrameTopic, LogOptions, LogReader, LogWriter,
    TRUTH_AURORA, ToolStatus,
};
use emcal_math::pose::pose_from_ndi;
use emcal_math::score::score_with_alignment;
use emcal_math::{Pose, Session, TruthScore, score_against_truth};
use emcal_sim::{Phase, Scenario, Scene};
use serde_json::json;

use crate::cmd::correct::{self, Selection};
use crate::cmd::eval;
use crate::cmd::fit::{self, FitConfig, ModelChoice};
use crate::data::{self, Handle, PairingArgs};
use crate::record::{self, DeviceSetup, Recording, Role, RomSpec};
use emcal_ndi::client::wall_ns as now_ns;

/// Flags of `emcal demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Print the results as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Where to leave the logs, calibration, report and scenario.
    #[arg(long, value_name = "DIR", default_value = "emcal-demo")]
    pub out: PathBuf,
    /// The scenario to simulate (TOML, `docs/scenario.md`); default: the built-in demo lab (about
    /// 50 s of sessions in real time).
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Seed of the simulation (overrides the scenario's).
    #[arg(long, value_name = "N")]
    pub seed: Option<u64>,
    /// The error model to fit: `bernstein:N`, `kdtree`, or `auto` (chosen by cross-validation).
    #[arg(long, value_name = "M", default_value = "auto", value_parser = parse_model)]
    pub model: ModelChoice,
    /// Run the offline pipeline on `emcal simulate-log` logs instead (no ptys, no proxy).
    #[arg(long)]
    pub offline: bool,
}

/// `--model` (the syntax of `emcal fit --model`).
fn parse_model(s: &str) -> Result<ModelChoice, String> {
    if s == "auto" {
        return Ok(ModelChoice::Auto);
    }
    s.parse::<emcal_math::field::ModelSpec>()
        .map(ModelChoice::Spec)
        .map_err(|e| format!("{e} (or auto)"))
}

/// `fit::fit` on one calibration log and one registration log; writes the calibration file and
/// the HTML report.
fn fit_and_save(
    calibration_log: &Path,
    registration_log: &Path,
    model: ModelChoice,
    pairing: PairingArgs,
    calib_path: &Path,
    report_path: &Path,
) -> anyhow::Result<fit::FitOutcome> {
    let outcome = fit::fit(&FitConfig {
        logs: vec![calibration_log.to_path_buf()],
        registration: vec![registration_log.to_path_buf()],
        model,
        latency_ms: None,
        pairing,
        report: true,
        refine_rounds: fit::REFINE_ROUNDS,
        refine_on: fit::RefineOn::All,
    })?;
    crate::calibfile::save(calib_path, &outcome.calibration)?;
    if let Some(r) = &outcome.report {
        std::fs::write(report_path, crate::report::render(r))
            .with_context(|| format!("writing {}", report_path.display()))?;
    }
    Ok(outcome)
}

/// The built-in demo lab: the default field, rig, noise and clocks, with sessions short enough to
/// play in real time in under a minute (the paper's sessions are minutes long): ten static poses
/// with rotation for the registration, a robot grid of 4³ points over the whole cube for the
/// calibration (a 20-30 s hand-held sweep covers the cube too unevenly: its slowest axis may not
/// reach both faces, so validation frames fall outside the calibrated box or in extrapolated
/// corners), and a sweep over the same cube for the validation.
pub const DEMO_SCENARIO: &str = r#"# emcal demo: sessions played in real time by `emcal sim`.
seed = 1

[registration]
kind = "static"
poses = 10
hold_s = 0.4
move_s = 0.4

[calibration]
kind = "grid"
grid_points = 4
hold_s = 0.25
move_s = 0.25

[validation]
kind = "sweep"
duration_s = 12.0
"#;

/// The contents of the tool definition file the demo hands to the virtual reference (which
/// accepts any; a real Polaris needs the marker geometry file of the tool).
const DEMO_ROM_TEXT: &[u8] =
    b"emcal demo: tool definition placeholder for the virtual reference's marker body";

/// Keep this far (s) from a phase boundary when splitting sessions by time.
const MARGIN_S: f64 = 0.4;

/// Scores the raw (`/aurora/frames`) and corrected (`/aurora/corrected`) frames of `handle` in
/// `log` against `/truth/aurora` of `truth_log`, frame by frame: a tool is matched with the truth
/// of the same (handle, frame number) logged within a second of it (the same log, or the
/// simulator's truth log of the same run). The corrected poses get their best rigid alignment
/// (`method.md`, "Scoring against a simulator's truth"); the raw poses of the same frames are
/// scored under that same alignment, so that both sit in the same coordinates.
pub fn score_log(
    log: &Path,
    truth_log: &Path,
    handle: u8,
) -> anyhow::Result<(TruthScore, TruthScore)> {
    let read = |path: &Path, topic: &str| -> anyhow::Result<HashMap<u32, (u64, Pose)>> {
        let frames = emcal_log::read_frames(path, topic)
            .with_context(|| format!("reading {topic} of {}", path.display()))?;
        Ok(frames
            .frames
            .iter()
            .filter_map(|(t, f)| {
                let tool = f
                    .tools
                    .iter()
                    .find(|x| x.handle == handle && x.status == ToolStatus::Ok)?;
                Some((tool.frame?, (*t, pose_from_ndi(tool.q?, tool.t?).ok()?)))
            })
            .collect())
    };
    let truth = read(truth_log, TRUTH_AURORA)?;
    let raw = read(log, AURORA_FRAMES)?;
    let corrected = read(log, AURORA_CORRECTED)?;
    let mut keys: Vec<u32> = corrected
        .iter()
        .filter(|(f, (t, _))| {
            raw.contains_key(f)
                && truth
                    .get(f)
                    .is_some_and(|(tt, _)| t.abs_diff(*tt) < 1_000_000_000)
        })
        .map(|(f, _)| *f)
        .collect();
    keys.sort_unstable();
    let pick = |m: &HashMap<u32, (u64, Pose)>| -> Vec<Pose> {
        keys.iter().filter_map(|k| m.get(k).map(|v| v.1)).collect()
    };
    let (tru, est_raw, est_cor) = (pick(&truth), pick(&raw), pick(&corrected));
    let what = || {
        format!(
            "scoring {} of {} against {TRUTH_AURORA} of {}",
            Handle(handle),
            log.display(),
            truth_log.display()
        )
    };
    let cor = score_against_truth(&est_cor, &tru).with_context(what)?;
    let raw = score_with_alignment(&est_raw, &tru, &cor.alignment, &cor.rotation_alignment)
        .with_context(what)?;
    Ok((raw, cor))
}

fn score_json(s: &TruthScore) -> serde_json::Value {
    let (q, t) = emcal_math::pose::pose_to_ndi(&s.alignment);
    json!({
        "position_error_mm": s.mean_position_error_mm,
        "orientation_error_deg": s.mean_orientation_error_deg,
        "frames": s.n,
        "alignment": {"q": q, "t": t},
    })
}

fn improvement(before: f64, after: f64) -> f64 {
    if before > 0.0 {
        100.0 * (1.0 - after / before)
    } else {
        0.0
    }
}

fn truth_table(raw: &TruthScore, cor: &TruthScore) -> serde_json::Value {
    json!({
        "position_error_mm": {
            "original": raw.mean_position_error_mm,
            "corrected": cor.mean_position_error_mm,
            "improvement_pct": improvement(raw.mean_position_error_mm, cor.mean_position_error_mm),
        },
        "orientation_error_deg": {
            "original": raw.mean_orientation_error_deg,
            "corrected": cor.mean_orientation_error_deg,
            "improvement_pct": improvement(raw.mean_orientation_error_deg, cor.mean_orientation_error_deg),
        },
        "raw_score": score_json(raw),
        "corrected_score": score_json(cor),
    })
}

/// The validation frames outside the calibrated box (left raw, counted at their raw error): count
/// and fraction of all validation frames.
fn outside_box(ev: &eval::Evaluation) -> serde_json::Value {
    let frames = ev.position_before.len();
    json!({
        "frames": ev.frames_outside,
        "of": frames,
        "fraction": if frames > 0 { ev.frames_outside as f64 / frames as f64 } else { 0.0 },
    })
}

/// The first `emcal: error:` line of a child's stderr, else its last line.
fn child_error(stderr: &str, what: &str) -> String {
    stderr
        .lines()
        .find(|l| l.starts_with("emcal: error:"))
        .or_else(|| stderr.lines().rev().find(|l| !l.trim().is_empty()))
        .map(|l| l.trim_start_matches("emcal: error: ").to_owned())
        .unwrap_or_else(|| format!("{what} failed"))
}

/// This executable, to run `emcal sim` / `emcal proxy` / `emcal simulate-log` as children. When
/// the binary was replaced while running (a rebuild), the kernel's name ends in " (deleted)"; the
/// path itself then holds the new build.
fn emcal_exe() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the emcal executable")?;
    if exe.exists() {
        return Ok(exe);
    }
    let name = exe.to_string_lossy();
    match name.strip_suffix(" (deleted)") {
        Some(p) if Path::new(p).exists() => Ok(PathBuf::from(p)),
        _ => bail!("the emcal executable {} is gone", exe.display()),
    }
}

/// Simulates the lab into `dir` with `emcal simulate-log` (run as a child of this same executable,
/// so that its progress lines stay off the demo's stdout).
fn simulate(dir: &Path, scenario: Option<&Path>, seed: Option<u64>) -> anyhow::Result<()> {
    let mut cmd = Command::new(emcal_exe()?);
    cmd.arg("simulate-log").arg("--out").arg(dir);
    if let Some(s) = scenario {
        cmd.arg("--scenario").arg(s);
    }
    if let Some(seed) = seed {
        cmd.arg("--seed").arg(seed.to_string());
    }
    let out = cmd.output().context("running emcal simulate-log")?;
    if !out.status.success() {
        bail!(
            "{}",
            child_error(&String::from_utf8_lossy(&out.stderr), "emcal simulate-log")
        );
    }
    Ok(())
}

/// Runs `emcal demo`.
pub fn run(args: DemoArgs) -> anyhow::Result<ExitCode> {
    if args.offline {
        run_offline(&args)
    } else {
        run_live(&args)
    }
}

/// Prints Table 1 and Table 2 (and what else the result holds) for a human.
fn print_tables(result: &serde_json::Value, title: &str) {
    let num = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let s = &result["fit"];
    println!("emcal demo: {title}\n");
    let true_latency = result["latency"]["true_ms"].as_f64();
    println!(
        "latency: {:.2} ms estimated{}; model: {} (cross-validated {:.3} mm, {:.3}°)\n",
        num(&s["latency_ms"]),
        true_latency
            .map(|t| format!(" (simulated: {t:.2} ms)"))
            .unwrap_or_default(),
        s["model"].as_str().unwrap_or("?"),
        num(&s["cv_position_error_mm"]),
        num(&s["cv_orientation_error_deg"])
    );
    let r = &result["table1_registration_residual_mm"];
    println!(
        "Table 1: registration residual, mean |E_R| per axis (mm), static registration poses ({} frames)",
        s["frames_used"]["registration"]
    );
    println!("  {:>8} {:>8} {:>8}", "x", "y", "z");
    println!(
        "  {:>8.3} {:>8.3} {:>8.3}\n",
        num(&r[0]),
        num(&r[1]),
        num(&r[2])
    );
    let t = &result["table2_truth"];
    let e = &result["table2_eval"];
    println!(
        "Table 2: validation error, mean magnitude ({} frames vs truth, {} frames vs reference)",
        t["corrected_score"]["frames"], e["frames"]
    );
    println!(
        "  {:<38} {:>9} {:>9} {:>12}",
        "", "original", "corrected", "improvement"
    );
    let row = |name: &str, v: &serde_json::Value| {
        let (a, b) = (num(&v["original"]), num(&v["corrected"]));
        println!(
            "  {name:<38} {a:>9.3} {b:>9.3} {:>11.1}%",
            improvement(a, b)
        );
    };
    row("position vs truth (mm)", &t["position_error_mm"]);
    row("orientation vs truth (deg)", &t["orientation_error_deg"]);
    row("position vs reference, eval (mm)", &e["position_error_mm"]);
    row(
        "orientation vs reference, eval (deg)",
        &e["orientation_error_deg"],
    );
    let (outside, frames) = (num(&e["frames_outside"]), num(&e["frames"]));
    println!(
        "  outside the calibrated box: {outside} of {frames} validation frames ({:.1} %), left raw and counted at their raw error",
        if frames > 0.0 {
            100.0 * outside / frames
        } else {
            0.0
        }
    );
    println!(
        "  (truth: raw and corrected under the corrected frames' best rigid alignment; eval through the calibration's own \
         registration and latency)\n"
    );
    if let Some(c) = result.get("client") {
        println!(
            "client through the proxy: {} frames, {} equal to the proxy's /aurora/corrected (max {:.2e} mm apart)\n",
            c["frames"],
            c["matched"],
            num(&c["max_position_difference_mm"])
        );
    }
    println!(
        "files in {}:",
        result["files"]["dir"].as_str().unwrap_or("?")
    );
    if let Some(files) = result["files"].as_object() {
        for (k, v) in files {
            if k != "dir" {
                println!("  {k:<18} {}", v.as_str().unwrap_or("?"));
            }
        }
    }
    println!("done in {:.1} s", num(&result["seconds"]));
}

/// The offline pipeline on `emcal simulate-log` logs.
fn run_offline(args: &DemoArgs) -> anyhow::Result<ExitCode> {
    let start = Instant::now();
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let sim_dir = out.join("sim");
    let pb = fit::spinner("simulating the lab");
    simulate(&sim_dir, args.scenario.as_deref(), args.seed).context("simulating the logs")?;
    pb.finish_and_clear();
    let registration = sim_dir.join("registration.mcap");
    let calibration_log = sim_dir.join("calibration.mcap");
    let validation = sim_dir.join("validation.mcap");

    let calib_path = out.join("calibration.json");
    let report_path = out.join("report.html");
    let outcome = fit_and_save(
        &calibration_log,
        &registration,
        args.model,
        PairingArgs::default(),
        &calib_path,
        &report_path,
    )?;

    let corrector = crate::calibfile::corrector(&outcome.calibration, false)?;
    let corrected = out.join("validation-corrected.mcap");
    let stats = correct::correct_file(&validation, &corrected, &corrector, &Selection::default())?;
    let pairing = eval::pairing_for(&outcome.calibration, &PairingArgs::default())?;
    let log = data::load_log(&validation)?;
    let (em, reference) = data::session_tracks(&log, &pairing)?;
    let ev = eval::evaluate(
        &outcome.calibration,
        &corrector,
        &[Session { em, reference }],
    )?;
    let (raw, cor) = score_log(&corrected, &corrected, pairing.em_tool)?;
    let truth_json: serde_json::Value = std::fs::read_to_string(sim_dir.join("truth.json"))
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or_default();

    let s = &outcome.summary;
    let result = json!({
        "mode": "offline",
        "table1_registration_residual_mm": s["registration_residual_mm"],
        "table2_truth": truth_table(&raw, &cor),
        "table2_eval": ev.to_json(),
        "outside_box": outside_box(&ev),
        "latency": {"estimated_ms": s["latency_ms"], "true_ms": truth_json["latency_ms"]},
        "fit": s,
        "correct": stats,
        "files": {
            "dir": out.display().to_string(),
            "logs": sim_dir.display().to_string(),
            "calibration": calib_path.display().to_string(),
            "report": report_path.display().to_string(),
            "corrected_log": corrected.display().to_string(),
        },
        "seconds": start.elapsed().as_secs_f64(),
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&result)?);
    } else {
        print_tables(
            &result,
            "simulated logs, offline pipeline (simulate → fit → correct → eval)",
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// A child `emcal` process whose stdout lines are collected; stopped on drop (SIGTERM, then
/// SIGKILL), so that it never outlives the demo.
struct ChildProc {
    name: &'static str,
    child: Child,
    lines: Receiver<String>,
    seen: Vec<String>,
    stderr: Arc<Mutex<Vec<u8>>>,
    stderr_thread: Option<thread::JoinHandle<()>>,
}

impl ChildProc {
    fn spawn(name: &'static str, args: &[&std::ffi::OsStr]) -> anyhow::Result<ChildProc> {
        let mut child = Command::new(emcal_exe()?)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting emcal {name}"))?;
        let (tx, lines) = crossbeam_channel::unbounded();
        if let Some(stdout) = child.stdout.take() {
            thread::spawn(move || {
                for line in BufReader::new(stdout).lines() {
                    let Ok(line) = line else { break };
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            });
        }
        let stderr = Arc::new(Mutex::new(Vec::new()));
        let stderr_thread = child.stderr.take().map(|mut pipe| {
            let sink = Arc::clone(&stderr);
            thread::spawn(move || {
                let mut buf = [0u8; 4096];
                while let Ok(n) = pipe.read(&mut buf) {
                    if n == 0 {
                        break;
                    }
                    if let (Ok(mut s), Some(chunk)) = (sink.lock(), buf.get(..n)) {
                        s.extend_from_slice(chunk);
                    }
                }
            })
        });
        Ok(ChildProc {
            name,
            child,
            lines,
            seen: Vec::new(),
            stderr,
            stderr_thread,
        })
    }

    fn stderr_text(&self) -> String {
        self.stderr
            .lock()
            .map(|s| String::from_utf8_lossy(&s).into_owned())
            .unwrap_or_default()
    }

    /// Waits for the stdout line `ready <link>`.
    fn wait_ready(
        &mut self,
        link: &Path,
        timeout: Duration,
        stop: &AtomicBool,
    ) -> anyhow::Result<()> {
        let want = format!("ready {}", link.display());
        let deadline = Instant::now() + timeout;
        while !self.seen.contains(&want) {
            if stop.load(Ordering::SeqCst) {
                bail!("interrupted");
            }
            if let Ok(Some(status)) = self.child.try_wait() {
                // Let the stderr reader catch up.
                thread::sleep(Duration::from_millis(50));
                bail!(
                    "emcal {} exited ({status}) before it was ready: {}",
                    self.name,
                    child_error(&self.stderr_text(), self.name)
                );
            }
            if Instant::now() >= deadline {
                bail!(
                    "emcal {} was not ready within {:.0} s",
                    self.name,
                    timeout.as_secs_f64()
                );
            }
            if let Ok(line) = self.lines.recv_timeout(Duration::from_millis(50)) {
                self.seen.push(line);
            }
        }
        Ok(())
    }

    /// SIGTERM, wait up to `timeout`, then SIGKILL. Returns the exit status and stderr.
    fn stop(&mut self, timeout: Duration) -> anyhow::Result<(ExitStatus, String)> {
        if matches!(self.child.try_wait(), Ok(None)) {
            if let Ok(pid) = i32::try_from(self.child.id()) {
                let _ = nix::sys::signal::kill(
                    nix::unistd::Pid::from_raw(pid),
                    nix::sys::signal::Signal::SIGTERM,
                );
            }
            let deadline = Instant::now() + timeout;
            while matches!(self.child.try_wait(), Ok(None)) && Instant::now() < deadline {
                thread::sleep(Duration::from_millis(20));
            }
            if matches!(self.child.try_wait(), Ok(None)) {
                tracing::warn!("emcal {} did not stop on SIGTERM; killing it", self.name);
                let _ = self.child.kill();
            }
        }
        let status = self
            .child
            .wait()
            .with_context(|| format!("waiting for emcal {}", self.name))?;
        if let Some(t) = self.stderr_thread.take() {
            let _ = t.join();
        }
        Ok((status, self.stderr_text()))
    }

    /// Stops the child and requires a clean exit (its logs are then finalised).
    fn stop_ok(&mut self) -> anyhow::Result<String> {
        let (status, stderr) = self.stop(Duration::from_secs(10))?;
        if !status.success() {
            bail!(
                "emcal {} exited with {status}: {}",
                self.name,
                child_error(&stderr, self.name)
            );
        }
        Ok(stderr)
    }
}

impl Drop for ChildProc {
    fn drop(&mut self) {
        let _ = self.stop(Duration::from_secs(3));
    }
}

/// The scenario of the run (the built-in demo lab or `--scenario`, with `--seed`).
fn load_scenario(args: &DemoArgs) -> anyhow::Result<Scenario> {
    let mut scenario = match &args.scenario {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read the scenario {}", path.display()))?;
            Scenario::from_toml_str(&text)
                .with_context(|| format!("scenario {}", path.display()))?
        }
        None => Scenario::from_toml_str(DEMO_SCENARIO).context("the built-in demo scenario")?,
    };
    if let Some(seed) = args.seed {
        scenario.seed = seed;
    }
    Ok(scenario)
}

/// The sessions' schedule in host time (ns): the sim's clock starts between `t0` and its `ready`.
#[derive(Debug, Clone, Copy)]
struct Schedule {
    t0: u64,
    registration_s: f64,
    calibration_s: f64,
    validation_s: f64,
    /// How much later than its physical instant the later stream (EM) shows a state, s.
    lag_s: f64,
}

impl Schedule {
    fn at(&self, s: f64) -> u64 {
        self.t0.saturating_add((s.max(0.0) * 1e9) as u64)
    }
    fn period_s(&self) -> f64 {
        self.registration_s + self.calibration_s + self.validation_s
    }
    /// Host-time window of the registration session (cycle 0).
    fn registration(&self) -> (u64, u64) {
        (0, self.at(self.registration_s - MARGIN_S))
    }
    fn calibration(&self) -> (u64, u64) {
        (
            self.at(self.registration_s + self.lag_s + MARGIN_S),
            self.at(self.registration_s + self.calibration_s - MARGIN_S),
        )
    }
    /// The validation window of cycle `k`.
    fn validation(&self, k: u32) -> (u64, u64) {
        let base = f64::from(k) * self.period_s() + self.registration_s + self.calibration_s;
        (
            self.at(base + self.lag_s + MARGIN_S),
            self.at(base + self.validation_s - MARGIN_S),
        )
    }
}

/// Sleeps until host time `t` (ns), watching `stop`; the spinner shows `msg`.
fn wait_until(
    t: u64,
    stop: &AtomicBool,
    pb: &indicatif::ProgressBar,
    msg: &str,
) -> anyhow::Result<()> {
    loop {
        let now = now_ns();
        if now >= t {
            return Ok(());
        }
        if stop.load(Ordering::SeqCst) {
            bail!("interrupted");
        }
        pb.set_message(format!("{msg} ({:.1} s)", (t - now) as f64 / 1e9));
        thread::sleep(Duration::from_millis(((t - now) / 1_000_000).clamp(1, 100)));
    }
}

/// [`record::drive`] until host time `until`; `stop` makes it an error.
fn drive(
    recording: Recording,
    until: u64,
    stop: &AtomicBool,
    pb: &indicatif::ProgressBar,
    label: &str,
    route: &mut record::Route<'_>,
) -> anyhow::Result<record::Counts> {
    let driven = record::drive(recording, Some(until), stop, pb, label, route)?;
    if stop.load(Ordering::SeqCst) {
        bail!("interrupted");
    }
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

/// Compares what the client read through the proxy with the proxy's `/aurora/corrected`: frames
/// compared, frames equal (to float32), largest position difference (mm).
fn client_check(client: &[FrameRecord], proxy_log: &Path) -> anyhow::Result<(usize, usize, f64)> {
    let corrected = emcal_log::read_frames(proxy_log, AURORA_CORRECTED)
        .with_context(|| format!("reading {AURORA_CORRECTED} of {}", proxy_log.display()))?;
    let mut by_frame = HashMap::new();
    for (_, f) in &corrected.frames {
        for t in &f.tools {
            if let (Some(frame), Some(p)) = (t.frame, t.t) {
                by_frame.insert((t.handle, frame), (p, t.q));
            }
        }
    }
    let (mut n, mut equal, mut max) = (0usize, 0usize, 0f64);
    for rec in client {
        for t in rec.tools() {
            if t.status != ToolStatus::Ok {
                continue;
            }
            let Some(frame) = t.frame else { continue };
            n += 1;
            let Some((p, q)) = by_frame.get(&(t.handle, frame)) else {
                continue;
            };
            let d = ((t.t[0] - p[0]).powi(2) + (t.t[1] - p[1]).powi(2) + (t.t[2] - p[2]).powi(2))
                .sqrt();
            let dq = q.map_or(f64::INFINITY, |q| {
                q.iter()
                    .zip(t.q)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max)
            });
            max = max.max(d);
            // float32 of a few hundred mm: ~3e-5 mm; a quaternion component: ~6e-8.
            if d < 1e-3 && dq < 1e-6 {
                equal += 1;
            }
        }
    }
    Ok((n, equal, max))
}

/// The live demo.
fn run_live(args: &DemoArgs) -> anyhow::Result<ExitCode> {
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

fn live(args: &DemoArgs, stop: &Arc<AtomicBool>, start: Instant) -> anyhow::Result<ExitCode> {
    let out = &args.out;
    let logs = out.join("logs");
    let links = out.join("links");
    for d in [out, &logs, &links] {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let scenario = load_scenario(args)?;
    let scene = Scene::new(&scenario, scenario.seed).context("invalid scenario")?;
    let scenario_path = out.join("scenario.toml");
    std::fs::write(&scenario_path, scenario.to_toml_string())
        .with_context(|| format!("writing {}", scenario_path.display()))?;
    let rom_path = out.join("reference-tool.rom");
    std::fs::write(&rom_path, DEMO_ROM_TEXT)
        .with_context(|| format!("writing {}", rom_path.display()))?;
    let truth_log = logs.join("truth.mcap");
    let aurora_link = links.join("aurora");
    let reference_link = links.join("reference");
    let proxy_link = links.join("proxy");
    let registration_log = logs.join("registration.mcap");
    let calibration_log = logs.join("calibration.mcap");
    let proxy_log = logs.join("proxy.mcap");
    let validation_log = logs.join("validation.mcap");
    let calib_path = out.join("calibration.json");
    let report_path = out.join("report.html");

    // The reference's passive bodies: the marker body, and the base body if the scenario has one.
    let ref_handles: Vec<u8> = {
        let mut v =
            vec![data::parse_handle(&scenario.reference.handle).map_err(anyhow::Error::msg)?];
        if scenario.reference.base_body {
            v.push(
                data::parse_handle(&scenario.reference.base_handle).map_err(anyhow::Error::msg)?,
            );
        }
        v
    };
    let roms: Vec<RomSpec> = ref_handles
        .iter()
        .map(|h| RomSpec {
            handle: *h,
            path: rom_path.clone(),
            data: DEMO_ROM_TEXT.to_vec(),
        })
        .collect();

    let pb = record::progress("demo");
    pb.set_message("starting the virtual Aurora and reference");
    let t0 = now_ns();
    let mut sim = ChildProc::spawn(
        "sim",
        &[
            "sim".as_ref(),
            "--link".as_ref(),
            aurora_link.as_os_str(),
            "--reference-link".as_ref(),
            reference_link.as_os_str(),
            "--scenario".as_ref(),
            scenario_path.as_os_str(),
            "--truth-log".as_ref(),
            truth_log.as_os_str(),
        ],
    )?;
    sim.wait_ready(&aurora_link, Duration::from_secs(20), stop)?;
    sim.wait_ready(&reference_link, Duration::from_secs(20), stop)?;
    let schedule = Schedule {
        t0,
        registration_s: scene.trajectory(Phase::Registration).duration_s(),
        calibration_s: scene.trajectory(Phase::Calibration).duration_s(),
        validation_s: scene.trajectory(Phase::Validation).duration_s(),
        lag_s: (scenario.latency_ms.max(0.0) + scenario.reference.latency_ms.max(0.0)) / 1000.0
            + 3.0 * scenario.em.jitter_ms.max(scenario.reference.jitter_ms) / 1000.0,
    };
    let setups = |em_path: &Path| {
        vec![
            DeviceSetup::new(Role::Em, em_path),
            DeviceSetup {
                roms: roms.clone(),
                ..DeviceSetup::new(Role::Reference, &reference_link)
            },
        ]
    };

    // Registration and calibration sessions, split by the schedule.
    pb.set_message("connecting to both devices");
    let recording = record::start(setups(&aurora_link), Arc::clone(stop))
        .context("connecting to the virtual devices")?;
    let infos = recording.infos.clone();
    let mut reg_writer = session_log(&registration_log, &recording, "registration")?;
    let mut cal_writer = session_log(&calibration_log, &recording, "calibration")?;
    let (reg_window, cal_window) = (schedule.registration(), schedule.calibration());
    let mut frames_by_phase = [0u64; 2];
    let split_until = cal_window.1;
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
        drive(recording, split_until, stop, &pb, label, &mut route)?
    };
    reg_writer
        .finish()
        .context("finishing the registration log")?;
    cal_writer
        .finish()
        .context("finishing the calibration log")?;
    tracing::info!("calibration sessions recorded: {}", counts.line());

    // Fit.
    pb.set_message("fitting latency, registration and the error field");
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
    let pairing_args = PairingArgs {
        em_tool: (em_handles.len() > 1)
            .then(|| em_handles.iter().copied().min())
            .flatten(),
        ref_tool: (assigned_ref.len() > 1)
            .then(|| assigned_ref.first().copied())
            .flatten(),
        ref_base: assigned_ref.get(1).copied(),
    };
    let outcome = fit_and_save(
        &calibration_log,
        &registration_log,
        args.model,
        pairing_args,
        &calib_path,
        &report_path,
    )
    .context("fitting the recorded sessions")?;
    if stop.load(Ordering::SeqCst) {
        bail!("interrupted");
    }

    // The proxy with the new calibration in front of the virtual Aurora.
    pb.set_message("starting the proxy");
    let mut proxy = ChildProc::spawn(
        "proxy",
        &[
            "proxy".as_ref(),
            "--device".as_ref(),
            aurora_link.as_os_str(),
            "--link".as_ref(),
            proxy_link.as_os_str(),
            "--calib".as_ref(),
            calib_path.as_os_str(),
            "--log".as_ref(),
            proxy_log.as_os_str(),
        ],
    )?;
    proxy.wait_ready(&proxy_link, Duration::from_secs(20), stop)?;

    // A validation session through the proxy: the next one that leaves enough time.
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
    wait_until(window.0, stop, &pb, "waiting for the validation session")?;
    let recording = record::start(setups(&proxy_link), Arc::clone(stop))
        .context("connecting through the proxy")?;
    let val_infos = recording.infos.clone();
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
        drive(
            recording,
            window.1,
            stop,
            &pb,
            "validation session through the proxy",
            &mut route,
        )?;
    }
    pb.set_message("stopping the proxy and the sim");
    proxy.stop_ok().context("stopping the proxy")?;
    sim.stop_ok().context("stopping the sim")?;

    // Evaluate.
    pb.set_message("evaluating");
    merge_validation(&proxy_log, &reference_frames, &validation_log, &val_infos)?;
    let calibration = &outcome.calibration;
    let corrector = crate::calibfile::corrector(calibration, false)?;
    let pairing = eval::pairing_for(calibration, &PairingArgs::default())?;
    let log = data::load_log(&validation_log)?;
    let (em, reference) = data::session_tracks(&log, &pairing)?;
    let ev = eval::evaluate(calibration, &corrector, &[Session { em, reference }])?;
    let (raw, cor) = score_log(&validation_log, &truth_log, pairing.em_tool)?;
    let (client_n, client_equal, client_max) = client_check(&client_frames, &proxy_log)?;
    pb.finish_and_clear();

    let s = &outcome.summary;
    let result = json!({
        "mode": "live",
        "seed": scenario.seed,
        "table1_registration_residual_mm": s["registration_residual_mm"],
        "table2_truth": truth_table(&raw, &cor),
        "table2_eval": ev.to_json(),
        "outside_box": outside_box(&ev),
        "latency": {
            "estimated_ms": s["latency_ms"],
            "true_ms": scenario.latency_ms,
        },
        "fit": s,
        "client": {
            "frames": client_n,
            "matched": client_equal,
            "max_position_difference_mm": client_max,
        },
        "frames": {
            "registration_messages": frames_by_phase[0],
            "calibration_messages": frames_by_phase[1],
            "validation_em_messages": client_frames.len(),
            "validation_reference_messages": reference_frames.len(),
        },
        "sessions_s": {
            "registration": schedule.registration_s,
            "calibration": schedule.calibration_s,
            "validation": schedule.validation_s,
            "validation_recorded": (window.1 - window.0) as f64 / 1e9,
        },
        "files": {
            "dir": out.display().to_string(),
            "scenario": scenario_path.display().to_string(),
            "registration_log": registration_log.display().to_string(),
            "calibration_log": calibration_log.display().to_string(),
            "calibration": calib_path.display().to_string(),
            "report": report_path.display().to_string(),
            "proxy_log": proxy_log.display().to_string(),
            "validation_log": validation_log.display().to_string(),
            "truth_log": truth_log.display().to_string(),
        },
        "seconds": start.elapsed().as_secs_f64(),
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&result)?);
    } else {
        print_tables(
            &result,
            "virtual Aurora and reference (record → fit → proxy → client), against the simulator's truth",
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_demo_scenario_plays_in_under_a_minute() {
        let s = Scenario::from_toml_str(DEMO_SCENARIO).expect("scenario");
        let scene = Scene::new(&s, s.seed).expect("scene");
        let total: f64 = Phase::ALL
            .iter()
            .map(|p| scene.trajectory(*p).duration_s())
            .sum();
        assert!(total > 30.0 && total < 52.0, "{total} s of sessions");
    }

    /// The positions of a session's trajectory every 50 ms.
    fn positions(scene: &Scene, phase: Phase) -> Vec<[f64; 3]> {
        let tr = scene.trajectory(phase);
        let n = (tr.duration_s() / 0.05) as usize;
        (0..=n)
            .map(|i| {
                let p = tr.pose_at(i as f64 * 0.05).translation.vector;
                [p.x, p.y, p.z]
            })
            .collect()
    }

    #[test]
    fn the_demo_calibration_covers_the_cube_and_validation_stays_inside_it() {
        let s = Scenario::from_toml_str(DEMO_SCENARIO).expect("scenario");
        let (centre, half) = (s.volume.centre_mm, 0.5 * s.volume.size_mm);
        for seed in 1..=4 {
            let scene = Scene::new(&s, seed).expect("scene");
            let cal = positions(&scene, Phase::Calibration);
            let val = positions(&scene, Phase::Validation);
            assert!(cal.len() > 500 && val.len() > 200);
            for axis in 0..3 {
                let lo = cal.iter().map(|p| p[axis]).fold(f64::INFINITY, f64::min);
                let hi = cal
                    .iter()
                    .map(|p| p[axis])
                    .fold(f64::NEG_INFINITY, f64::max);
                // The calibration reaches both faces of the cube on every axis.
                assert!(
                    (lo - (centre[axis] - half)).abs() < 1.0
                        && (hi - (centre[axis] + half)).abs() < 1.0,
                    "seed {seed} axis {axis}: calibration spans {lo}..{hi}"
                );
                // Every validation position lies inside the calibrated box.
                for p in &val {
                    assert!(
                        p[axis] > lo && p[axis] < hi,
                        "seed {seed} axis {axis}: validation at {} outside {lo}..{hi}",
                        p[axis]
                    );
                }
            }
        }
    }

    #[test]
    fn schedule_windows_keep_clear_of_the_phase_boundaries() {
        let s = Schedule {
            t0: 1_000_000_000_000,
            registration_s: 10.0,
            calibration_s: 20.0,
            validation_s: 15.0,
            lag_s: 0.1,
        };
        let sec = |t: u64| (t - s.t0) as f64 / 1e9;
        assert!((sec(s.registration().1) - 9.6).abs() < 1e-6);
        let (a, b) = s.calibration();
        assert!((sec(a) - 10.5).abs() < 1e-6 && (sec(b) - 29.6).abs() < 1e-6);
        let (a, b) = s.validation(0);
        assert!((sec(a) - 30.5).abs() < 1e-6 && (sec(b) - 44.6).abs() < 1e-6);
        let (a, _) = s.validation(2);
        assert!((sec(a) - 120.5).abs() < 1e-6);
    }

    #[test]
    fn child_errors_are_one_line() {
        assert_eq!(
            child_error("noise\nemcal: error: bad scenario\nmore", "sim"),
            "bad scenario"
        );
        assert_eq!(child_error("a\nlast line\n\n", "sim"), "last line");
        assert_eq!(child_error("", "sim"), "sim failed");
    }
}
