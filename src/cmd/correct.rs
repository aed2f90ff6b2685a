//! `emcal correct`: offline correction of a recorded log (`interfaces.md`, "emcal correct"). The
//! correction is [`emcal_calib::correct`] (the proxy's own policy, frame by frame); this module
//! loads the calibration, runs it with a spinner and prints.
//!
//! The model was fitted for one EM sensor (the calibration's `em_tool`); by the contract every `ok`
//! tool is corrected unless `--tools` restricts them, since sensors in the same field see nearly the
//! same distortion. Restrict with `--tools` when other sensors should pass raw.

use std::path::PathBuf;
use std::process::ExitCode;

use emcal_calib::{Handle, parse_handle};

use crate::args::JsonArgs;
use crate::console;

/// Flags of `emcal correct`.
#[derive(Debug, clap::Args)]
pub struct CorrectArgs {
    /// The log to correct (MCAP with /aurora/frames).
    #[arg(value_name = "LOG.mcap")]
    pub log: PathBuf,
    /// The calibration file made by `emcal fit`.
    #[arg(long, value_name = "CALIB.json")]
    pub calib: PathBuf,
    /// Where to write the corrected log (must differ from LOG).
    #[arg(long, value_name = "OUT.mcap")]
    pub out: PathBuf,
    /// Correct only these tools (comma-separated hex handles, e.g. 0A,0B); the others are copied
    /// with reason "not_selected". Default: every ok tool.
    #[arg(long, value_name = "HANDLES", value_delimiter = ',', value_parser = parse_handle)]
    pub tools: Vec<u8>,
    /// Outside the calibrated box, correct with the model at the nearest point of the box instead
    /// of passing the frame raw.
    #[arg(long)]
    pub clamp: bool,
    /// JSON output (the counts).
    #[command(flatten)]
    pub json: JsonArgs,
}

/// Runs `emcal correct`.
pub fn run(args: CorrectArgs) -> anyhow::Result<ExitCode> {
    let calibration = emcal_calib::calibfile::load(&args.calib)?;
    let corrector = emcal_calib::calibfile::corrector(&calibration, args.clamp);
    let selection = emcal_calib::calibfile::selection(Some(&calibration), args.tools.clone());
    let expected = calibration.expected_error.as_ref();
    let stats = console::correct_file(&args.log, &args.out, &corrector, &selection, expected)?;
    if args.json.json {
        // The counts in their declaration order (as `emcal correct --json` has printed them).
        println!("{}", serde_json::to_string_pretty(&stats)?);
    } else {
        println!(
            "{} frames: {} tool samples corrected; passed raw: {} outside the box, {} over the \
             safety bound, {} outside the calibrated axes, {} not ok, {} not selected{}",
            stats.frames,
            stats.corrected,
            stats.outside_box,
            stats.bound_exceeded,
            stats.outside_orientations,
            stats.not_ok,
            stats.not_selected,
            if args.tools.is_empty() {
                String::new()
            } else {
                format!(
                    " (tools {})",
                    args.tools
                        .iter()
                        .map(|h| Handle(*h).to_string())
                        .collect::<Vec<_>>()
                        .join(",")
                )
            }
        );
        println!("corrected log written to {}", args.out.display());
    }
    Ok(ExitCode::SUCCESS)
}
