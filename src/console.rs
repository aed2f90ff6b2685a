//! The pipeline's steps as the commands run them: spinners on stderr while they work, the
//! warnings the library returns as data (a log cut short) said on stderr, the fit's files written.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context as _;
use emcal_calib::{FitOptions, FitOutcome, LogData};
use emcal_log::Truncation;
use indicatif::{ProgressBar, ProgressStyle};

/// A spinner on stderr for a step that may take more than a second (hidden when stderr is not a
/// terminal).
pub fn spinner(msg: &str) -> ProgressBar {
    let pb = ProgressBar::new_spinner();
    pb.set_style(
        ProgressStyle::with_template("{spinner} {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    pb.set_message(msg.to_string());
    pb.enable_steady_tick(Duration::from_millis(120));
    pb
}

/// A log cut short (a crash, `kill -9`, a full disk) still holds every complete chunk: the writer
/// closes a chunk at least every second precisely so that such a log stays usable. Its frames are
/// used, and the loss is said on stderr, never silently.
pub fn warn_truncated(path: &Path, t: &Truncation) {
    eprintln!(
        "emcal: warning: {} is truncated ({t}); using the frames of its complete chunks",
        path.display()
    );
}

/// Reads one log ([`emcal_calib::load_log`]), saying on stderr where it was cut short.
pub fn load_log(path: &Path) -> anyhow::Result<LogData> {
    let log = emcal_calib::load_log(path)?;
    for t in &log.truncations {
        warn_truncated(path, t);
    }
    Ok(log)
}

/// Reads logs, with a spinner.
pub fn load_logs(paths: &[PathBuf], what: &str) -> anyhow::Result<Vec<LogData>> {
    let pb = spinner(&format!("reading {what} logs"));
    let mut out = Vec::with_capacity(paths.len());
    for p in paths {
        pb.set_message(format!("reading {}", p.display()));
        out.push(load_log(p)?);
    }
    pb.finish_and_clear();
    Ok(out)
}

/// Reads the logs and runs the fit with a spinner.
pub fn fit_logs(
    logs: &[PathBuf],
    registration: &[PathBuf],
    options: &FitOptions,
) -> anyhow::Result<FitOutcome> {
    let cal_logs = load_logs(logs, "calibration")?;
    let reg_logs = load_logs(registration, "registration")?;
    let pb = spinner("fitting");
    let outcome = emcal_calib::fit_with_progress(cal_logs, reg_logs, options, &mut |step| {
        pb.set_message(step.to_string());
    });
    pb.finish_and_clear();
    Ok(outcome?)
}

/// Writes the calibration file and, when asked for, the HTML report of a fit.
pub fn save_fit(
    outcome: &FitOutcome,
    calib: &std::path::Path,
    report: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    emcal_calib::calibfile::save(calib, &outcome.calibration)?;
    if let Some(path) = report
        && let Some(plots) = &outcome.plots
    {
        std::fs::write(
            path,
            emcal_calib::report::render_fit(&outcome.report, plots),
        )
        .with_context(|| format!("writing the report {}", path.display()))?;
    }
    Ok(())
}

/// Corrects a log file offline ([`emcal_calib::correct_file`]) with a spinner, saying on stderr
/// where the input was cut short.
pub fn correct_file(
    input: &Path,
    output: &Path,
    corrector: &emcal_math::correction::Corrector,
    selection: &emcal_calib::Selection,
    expected: Option<&emcal_math::field::ExpectedErrorModel>,
) -> anyhow::Result<emcal_calib::CorrectStats> {
    let pb = spinner(&format!("correcting {}", input.display()));
    let result =
        emcal_calib::correct::correct_file_expected(input, output, corrector, selection, expected);
    pb.finish_and_clear();
    let corrected = result?;
    if let Some(t) = &corrected.truncated {
        warn_truncated(input, t);
    }
    Ok(corrected.stats)
}
