//! `emcal correct`: offline correction of a recorded log (`interfaces.md`, "emcal correct").
//!
//! OUT holds every record of LOG (topics, metadata, attachments) except `/aurora/corrected` and
//! `/foxglove/corrected`, which are replaced by the new correction: exactly one corrected message per
//! raw `/aurora/frames` message, same `log_time`, the same tools in the same order, each with
//! `corrected` and, when false, `reason`.
//!
//! The model was fitted for one EM sensor (the calibration's `em_tool`); by the contract every `ok`
//! tool is corrected unless `--tools` restricts them, since sensors in the same field see nearly the
//! same distortion. Restrict with `--tools` when other sensors should pass raw.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use emcal_math::correction::Corrector;
pub use emcal_proxy::policy::{CorrectStats, Selection, correct_record};

use crate::data::{Handle, parse_handle};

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
    /// Print the counts as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Corrects the log `input` into `output` with `corrector` (the file pipeline of `emcal correct`,
/// reused by `demo`). A failed run removes the partial output.
pub fn correct_file(
    input: &Path,
    output: &Path,
    corrector: &Corrector,
    selection: &Selection,
) -> anyhow::Result<CorrectStats> {
    let same = match (input.canonicalize(), output.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if same {
        anyhow::bail!(
            "--out {} is the input log; write elsewhere",
            output.display()
        );
    }
    let pb = crate::cmd::fit::spinner(&format!("correcting {}", input.display()));
    let result = crate::data::correct_log(input, output, |raw, stats| {
        correct_record(raw, corrector, selection, stats)
    })
    .with_context(|| format!("correcting {} into {}", input.display(), output.display()));
    pb.finish_and_clear();
    if result.is_err() {
        let _ = std::fs::remove_file(output);
    }
    result
}

/// Runs `emcal correct`.
pub fn run(args: CorrectArgs) -> anyhow::Result<ExitCode> {
    let calibration = crate::calibfile::load(&args.calib)?;
    let corrector = crate::calibfile::corrector(&calibration, args.clamp)?;
    let selection = Selection::new(args.tools.clone());
    let stats = correct_file(&args.log, &args.out, &corrector, &selection)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&stats)?);
    } else {
        println!(
            "{} frames: {} tool samples corrected; passed raw: {} outside the box, {} over the \
             safety bound, {} not ok, {} not selected{}",
            stats.frames,
            stats.corrected,
            stats.outside_box,
            stats.bound_exceeded,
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
