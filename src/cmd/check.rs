//! `emcal check`: whether a calibration still holds, from a short verification recording
//! (`interfaces.md`, "Additions of the second wave"). The check is [`emcal_calib::check`]; this
//! module loads, runs it and prints. Exit status 0 when it holds, 2 when it does not.

use std::path::PathBuf;
use std::process::ExitCode;

use emcal_calib::check::{CheckReport, Limits, parse_limits};

use crate::args::{JsonArgs, PairingArgs};

/// Flags of `emcal check`.
#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    /// The verification log (a minute of poses through the working volume, recorded as for a
    /// calibration).
    #[arg(value_name = "LOG.mcap")]
    pub log: PathBuf,
    /// The calibration file made by `emcal fit`.
    #[arg(long, value_name = "CALIB.json")]
    pub calib: PathBuf,
    /// The largest mean error after correction, overall and per region, mm and degrees (default:
    /// the calibration's cross-validated error doubled, at least 0.3 mm and 0.15° above it).
    #[arg(long, value_name = "MM,DEG", value_parser = parse_limits)]
    pub max_error: Option<Limits>,
    /// Also write an HTML page: the verdict, the regions, and the regions on slices of the
    /// calibrated box, failing ones named.
    #[arg(long, value_name = "FILE.html")]
    pub report: Option<PathBuf>,
    /// JSON output.
    #[command(flatten)]
    pub json: JsonArgs,
    /// Tool pairing (default: the calibration's).
    #[command(flatten)]
    pub pairing: PairingArgs,
}

/// Runs `emcal check`.
pub fn run(args: CheckArgs) -> anyhow::Result<ExitCode> {
    let calibration = emcal_calib::calibfile::load(&args.calib)?;
    let corrector = emcal_calib::calibfile::corrector(&calibration, false);
    let pairing = emcal_calib::pairing_for(&calibration, &args.pairing.into())?;
    let log = crate::console::load_log(&args.log)?;
    let limits = args
        .max_error
        .unwrap_or_else(|| Limits::from_cross_validation(&calibration.cross_validation));
    let report =
        emcal_calib::check::check_log(&calibration, &corrector, &log, &pairing, Some(limits))?;
    if let Some(path) = &args.report {
        let page =
            emcal_calib::report::check::render(&report, limits, &calibration.fit_summary.bounds);
        std::fs::write(path, page)
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
    }
    if args.json.json {
        JsonArgs::print(&report)?;
    } else {
        print_verdict(&report, limits);
    }
    Ok(if report.holds {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(2)
    })
}

/// Prints the verdict and the regions.
fn print_verdict(r: &CheckReport, limits: Limits) {
    println!(
        "{}: mean error after correction {:.3} mm, {:.3} deg (limits {} mm, {} deg)",
        if r.holds { "holds" } else { "fails" },
        r.position_error_mm,
        r.orientation_error_deg,
        limits.position_mm,
        limits.orientation_deg
    );
    for g in &r.regions {
        println!(
            "  {:<9} around ({:.0}, {:.0}, {:.0}) mm: {:.3} mm, {:.3} deg over {} frames{}",
            g.name,
            g.centre_mm[0],
            g.centre_mm[1],
            g.centre_mm[2],
            g.position_error_mm,
            g.orientation_error_deg,
            g.frames,
            if g.holds { "" } else { "  <- FAILS" }
        );
    }
}
