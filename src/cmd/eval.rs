//! `emcal eval`: the paper's Table 2 on a validation log (`interfaces.md`, "emcal eval"). The
//! evaluation is [`emcal_calib::eval`]; this module loads, runs it and prints.

use std::path::PathBuf;
use std::process::ExitCode;

use emcal_calib::EvalReport;

use crate::args::{JsonArgs, PairingArgs};

/// Flags of `emcal eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The validation log (MCAP with /aurora/frames and /reference/frames), not used for the fit.
    #[arg(value_name = "LOG.mcap")]
    pub log: PathBuf,
    /// The calibration file made by `emcal fit`.
    #[arg(long, value_name = "CALIB.json")]
    pub calib: PathBuf,
    /// JSON output.
    #[command(flatten)]
    pub json: JsonArgs,
    /// Correct outside the box with the model at the nearest point of the box (as `correct --clamp`).
    #[arg(long)]
    pub clamp: bool,
    /// Tool pairing (default: the calibration's).
    #[command(flatten)]
    pub pairing: PairingArgs,
}

/// Runs `emcal eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<ExitCode> {
    let calibration = emcal_calib::calibfile::load(&args.calib)?;
    let corrector = emcal_calib::calibfile::corrector(&calibration, args.clamp);
    let pairing = emcal_calib::pairing_for(&calibration, &args.pairing.into())?;
    let log = crate::console::load_log(&args.log)?;
    let report = emcal_calib::evaluate_log(&calibration, &corrector, &log, &pairing)?;
    if args.json.json {
        JsonArgs::print(&report)?;
    } else {
        print_table(&report);
    }
    Ok(ExitCode::SUCCESS)
}

/// Prints Table 2.
fn print_table(r: &EvalReport) {
    println!(
        "{:<22} {:>10} {:>10} {:>12}",
        "", "original", "corrected", "improvement"
    );
    for (name, f) in [
        ("position error (mm)", &r.position_error_mm),
        ("orientation error (deg)", &r.orientation_error_deg),
    ] {
        println!(
            "{:<22} {:>10.3} {:>10.3} {:>11.1}%",
            name, f.original, f.corrected, f.improvement_pct
        );
    }
    println!(
        "frames: {} ({} outside the calibrated box and {} over the safety bound, counted at their raw error)",
        r.frames, r.frames_outside, r.frames_bound_exceeded
    );
    if r.frames_outside_orientations > 0 {
        println!(
            "{} frames with a sensor axis outside the calibrated axes, counted at their raw error",
            r.frames_outside_orientations
        );
    }
    if let Some(c) = &r.expected_error_coverage {
        println!("{}", expected_line(c));
    }
}

/// The expected error's coverage in one line: overall, then the octants' range.
fn expected_line(c: &emcal_calib::coverage::ExpectedCoverage) -> String {
    let pct = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.1}%", 100.0 * x));
    let (lo, hi) = c
        .regions
        .iter()
        .filter_map(|g| g.covered.position)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
    format!(
        "expected error ({:.0}% bound) held on {} of {} corrected frames in position, {} in orientation; per octant {}..{} in position",
        100.0 * c.target,
        pct(c.overall.position),
        c.overall.frames,
        pct(c.overall.orientation),
        pct(lo.is_finite().then_some(lo)),
        pct(hi.is_finite().then_some(hi)),
    )
}
