//! `emcal fit`: latency, registration and error-field fit from recorded logs; writes a calibration
//! file (`interfaces.md`, "emcal fit" and "Calibration file"). The pipeline is
//! [`emcal_calib::fit`]; this module reads the logs, runs it with a spinner, writes the files and
//! prints.

use std::path::PathBuf;
use std::process::ExitCode;

use emcal_calib::clock::Timing;
use emcal_calib::fit::REFINE_ROUNDS;
use emcal_calib::{FitOptions, FitReport, RefineOn};
use serde::Serialize;

use crate::args::{JsonArgs, ModelArgs, PairingArgs};
use crate::console;

/// Flags of `emcal fit`.
#[derive(Debug, clap::Args)]
pub struct FitArgs {
    /// Calibration logs (MCAP), each one session with /aurora/frames and /reference/frames.
    #[arg(required = true, value_name = "LOG.mcap")]
    pub logs: Vec<PathBuf>,
    /// Where to write the calibration file (JSON).
    #[arg(long, value_name = "CALIB.json")]
    pub out: PathBuf,
    /// A log used for the registration and latency only (repeat the flag for more files). Without
    /// it the calibration logs serve.
    #[arg(long = "registration", value_name = "REG.mcap")]
    pub registration: Vec<PathBuf>,
    /// The error model.
    #[command(flatten)]
    pub model: ModelArgs,
    /// Write a self-contained HTML report with plots here.
    #[arg(long, value_name = "FILE.html")]
    pub report: Option<PathBuf>,
    /// JSON output.
    #[command(flatten)]
    pub json: JsonArgs,
    /// Fix the latency in milliseconds (> 0: EM frames arrive later) instead of estimating it.
    #[arg(long, value_name = "X", allow_negative_numbers = true, value_parser = parse_latency)]
    pub latency_ms: Option<f64>,
    /// Rounds of alternating refinement: fit the field, correct the frames, re-estimate latency
    /// and registration on the corrected frames, refit (0: the paper's single pass).
    #[arg(long, default_value_t = REFINE_ROUNDS, value_name = "N")]
    pub refine_rounds: usize,
    /// Which corrected frames the refinement rounds register on: `all` (registration and
    /// calibration logs: the calibration frames' orientations pin `F_B` where a few static
    /// registration poses cannot) or `registration` (the registration logs only). The first,
    /// uncorrected registration always uses the registration logs only.
    #[arg(long, value_enum, default_value_t = RefineOnArg::All, value_name = "LOGS")]
    pub refine_on: RefineOnArg,
    /// Tool pairing.
    #[command(flatten)]
    pub pairing: PairingArgs,
    /// Frame times: `device` (each tracker's frame counter mapped to host time by the lower
    /// envelope of its arrivals; a log without frame numbers falls back to host times with a
    /// warning) or `host` (the arrival times as logged).
    #[arg(long, default_value = "device", value_name = "device|host")]
    pub timing: Timing,
    /// The Bernstein smoothness weight (relative to the data, ≥ 0; 0: none). Without it, chosen by
    /// cross-validation among 0, 0.03, 0.3 and 3 (`--json` key `smoothing`).
    #[arg(long, value_name = "X", value_parser = parse_smoothing)]
    pub smoothing: Option<f64>,
    /// A calibration file of the same calibration body made where the field has no
    /// orientation-dependent error (e.g. metal removed): an orientation-aware model takes `F_B`'s
    /// offset along the sensor's coil from its registration, which the data of a field whose error
    /// depends on the sensor axis cannot determine (calib/README.md).
    #[arg(long, value_name = "CALIB.json")]
    pub f_b_from: Option<PathBuf>,
}

fn parse_smoothing(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && (0.0..=1e6).contains(&v) => Ok(v),
        _ => Err(format!(
            "`{s}` is not a smoothness weight (a finite number in 0..=1e6)"
        )),
    }
}

/// `--refine-on`: the logs whose corrected frames the refinement rounds register on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RefineOnArg {
    /// The registration and the calibration logs.
    All,
    /// The registration logs only (the calibration logs when no `--registration` is given).
    Registration,
}

impl From<RefineOnArg> for RefineOn {
    fn from(a: RefineOnArg) -> RefineOn {
        match a {
            RefineOnArg::All => RefineOn::All,
            RefineOnArg::Registration => RefineOn::Registration,
        }
    }
}

fn parse_latency(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v.abs() <= 10_000.0 => Ok(v),
        _ => Err(format!(
            "`{s}` is not a latency in milliseconds (a finite number, |x| ≤ 10000)"
        )),
    }
}

/// The `--json` object: the fit's report and where its files went.
#[derive(Serialize)]
struct FitJson<'a> {
    #[serde(flatten)]
    fit: &'a FitReport,
    out: String,
    #[serde(rename = "report", skip_serializing_if = "Option::is_none")]
    report_path: Option<String>,
}

/// Runs `emcal fit`.
pub fn run(args: FitArgs) -> anyhow::Result<ExitCode> {
    let options = FitOptions {
        model: args.model.model,
        latency_ms: args.latency_ms,
        pairing: args.pairing.into(),
        plots: args.report.is_some(),
        refine_rounds: args.refine_rounds,
        refine_on: args.refine_on.into(),
        timing: args.timing,
        smoothing: args.smoothing,
        f_b_prior: match &args.f_b_from {
            Some(path) => Some(
                emcal_calib::calibfile::load(path)?
                    .registration
                    .f_b
                    .to_pose()
                    .map_err(|e| anyhow::anyhow!("{}: F_B: {e}", path.display()))?,
            ),
            None => None,
        },
    };
    let outcome = console::fit_logs(&args.logs, &args.registration, &options)?;
    console::save_fit(&outcome, &args.out, args.report.as_deref())?;
    if args.json.json {
        JsonArgs::print(&FitJson {
            fit: &outcome.report,
            out: args.out.display().to_string(),
            report_path: args.report.as_ref().map(|p| p.display().to_string()),
        })?;
    } else {
        print_summary(&outcome.report);
        println!("calibration written to {}", args.out.display());
        if let Some(path) = &args.report {
            println!("report written to {}", path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn print_summary(s: &FitReport) {
    let r = &s.registration_residual_mm;
    println!(
        "latency: {:.2} ms ({})",
        s.latency_ms,
        if s.latency_estimated {
            "estimated"
        } else {
            "fixed"
        }
    );
    println!(
        "registration residual (mean |E_R|, mm): x {:.3}  y {:.3}  z {:.3}  (RMS {:.3}, max {:.3})",
        r[0], r[1], r[2], s.registration_rms_mm, s.registration_max_mm
    );
    println!(
        "model: {}  cross-validated error: {:.3} mm, {:.3} deg (before correction {:.3} mm, {:.3} deg)",
        s.model,
        s.cv_position_error_mm,
        s.cv_orientation_error_deg,
        s.fit_error_before.position_mm,
        s.fit_error_before.orientation_deg
    );
    println!(
        "frames used: registration {}, fit {}",
        s.frames_used.registration, s.frames_used.fit
    );
    let clocks = s.clock.unwrap_or_default();
    for (name, c) in [("EM", clocks.em), ("reference", clocks.reference)] {
        match c {
            Some(c) => println!(
                "{name} clock: {:.4} Hz ({:+.1} ppm), arrival jitter {:.2} ms, {} late frames, {} segment(s)",
                c.rate_hz, c.drift_ppm, c.jitter_ms, c.late_frames, c.segments
            ),
            None => println!("{name} frames timed by host arrival"),
        }
    }
}
