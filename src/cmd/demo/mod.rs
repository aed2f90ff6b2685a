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
//! 3. fits (latency, registration, model by cross-validation: `emcal_calib::fit`) and writes the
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

//!
//! Split by mode: [`live`] and [`offline`]; the demo's child processes in `child`, the live
//! sessions' schedule in `schedule`, the scores against the truth in `score`, the result and its
//! tables in `tables`.

mod child;
mod live;
mod offline;
mod schedule;
mod score;
mod tables;

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};

use anyhow::{Context as _, bail};
use emcal_calib::{FitOptions, FitOutcome, ModelChoice, PairingChoice, RefineOn};
use emcal_sim::Scenario;

use crate::args::{JsonArgs, ModelArgs};

/// Flags of `emcal demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// JSON output.
    #[command(flatten)]
    pub json: JsonArgs,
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
    /// The error model to fit.
    #[command(flatten)]
    pub model: ModelArgs,
    /// Run the offline pipeline on `emcal simulate-log` logs instead (no ptys, no proxy).
    #[arg(long)]
    pub offline: bool,
    /// Let the demo's proxy serve its corrected poses over OpenIGTLink on this port (e.g. 18944,
    /// for 3D Slicer; docs/slicer.md).
    #[arg(long, value_name = "N", conflicts_with = "offline")]
    pub igtl_port: Option<u16>,
    /// Offline: simulate clean host arrival times. By default a scenario without `[arrival]`
    /// tables gets a loaded host's (`ArrivalConfig::loaded_host`, as `calib/scenarios/jitter.toml`);
    /// the live demo's arrivals are this machine's own.
    #[arg(long)]
    pub clean_times: bool,
}

/// The fit on one calibration log and one registration log; writes the calibration file and the
/// HTML report.
fn fit_and_save(
    calibration_log: &Path,
    registration_log: &Path,
    model: ModelChoice,
    pairing: PairingChoice,
    calib_path: &Path,
    report_path: &Path,
) -> anyhow::Result<FitOutcome> {
    let options = FitOptions {
        model,
        latency_ms: None,
        pairing,
        plots: true,
        refine_rounds: emcal_calib::fit::REFINE_ROUNDS,
        refine_on: RefineOn::All,
        timing: emcal_calib::clock::Timing::Device,
        smoothing: None,
        f_b_prior: None,
    };
    let outcome = crate::console::fit_logs(
        &[calibration_log.to_path_buf()],
        &[registration_log.to_path_buf()],
        &options,
    )?;
    crate::console::save_fit(&outcome, calib_path, Some(report_path))?;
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

/// The offline demo's scenario file: `--scenario` (or simulate-log's default) with a loaded
/// host's arrival delays unless it has its own or `--clean-times` asks for none; written to
/// `out/scenario.toml`.
fn offline_scenario(args: &DemoArgs, out: &Path) -> anyhow::Result<PathBuf> {
    let mut scenario = match &args.scenario {
        Some(_) => load_scenario(args)?,
        None => Scenario::default(),
    };
    if args.clean_times {
        scenario.arrival = emcal_sim::clock::ArrivalConfig::default();
    } else if scenario.arrival.is_off() {
        scenario.arrival = emcal_sim::clock::ArrivalConfig::loaded_host();
    }
    let path = out.join("scenario.toml");
    std::fs::write(&path, scenario.to_toml_string())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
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
        offline::run(&args)
    } else {
        live::run(&args)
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

#[cfg(test)]
mod tests {
    use super::*;
    use emcal_sim::{Phase, Scene};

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
    fn child_errors_are_one_line() {
        assert_eq!(
            child_error("noise\nemcal: error: bad scenario\nmore", "sim"),
            "bad scenario"
        );
        assert_eq!(child_error("a\nlast line\n\n", "sim"), "last line");
        assert_eq!(child_error("", "sim"), "sim failed");
    }
}
