//! Offline correction of a recorded log (`interfaces.md`, "emcal correct").
//!
//! The output holds every record of the input (topics, metadata, attachments) except
//! `/aurora/corrected` and `/foxglove/corrected`, which are replaced by the new correction:
//! exactly one corrected message per raw `/aurora/frames` message, same `log_time`, the same tools
//! in the same order, each with `corrected` and, when false, `reason`. Each frame is corrected by
//! [`emcal_proxy::policy::correct_record`], the function the proxy's policy uses.

use std::path::Path;

use emcal_log::{
    AURORA_CORRECTED, AURORA_FRAMES, FOXGLOVE_CORRECTED, FrameTopic, LogOptions, LogReader,
    LogWriter, Truncation,
};
use emcal_math::correction::Corrector;
use emcal_math::field::ExpectedErrorModel;
use emcal_proxy::policy::{CorrectStats, Selection, correct_record};

use crate::{Error, Result};

/// What an offline correction did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Corrected {
    /// The counts of the correction.
    pub stats: CorrectStats,
    /// Where the input was cut short: its messages up to there were copied and corrected.
    pub truncated: Option<Truncation>,
}

/// Corrects the log `input` into `output` with `corrector`. A failed run removes the partial
/// output; an output that is the input is refused.
pub fn correct_file(
    input: &Path,
    output: &Path,
    corrector: &Corrector,
    selection: &Selection,
) -> Result<Corrected> {
    correct_file_expected(input, output, corrector, selection, None)
}

/// [`correct_file`], every corrected tool also given `expected`'s bound at its measured position
/// ([`emcal_proxy::expected::annotate`], as the proxy gives it).
pub fn correct_file_expected(
    input: &Path,
    output: &Path,
    corrector: &Corrector,
    selection: &Selection,
    expected: Option<&ExpectedErrorModel>,
) -> Result<Corrected> {
    let same = match (input.canonicalize(), output.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if same {
        return Err(Error::OutputIsInput {
            path: output.to_path_buf(),
        });
    }
    let result = copy_corrected(input, output, corrector, selection, expected).map_err(|source| {
        Error::Correct {
            input: input.to_path_buf(),
            output: output.to_path_buf(),
            source: Box::new(source),
        }
    });
    if result.is_err() {
        let _ = std::fs::remove_file(output);
    }
    result
}

fn copy_corrected(
    input: &Path,
    output: &Path,
    corrector: &Corrector,
    selection: &Selection,
    expected: Option<&ExpectedErrorModel>,
) -> Result<Corrected> {
    let mut reader = LogReader::open(input)?;
    let mut writer =
        LogWriter::create(output, LogOptions::default()).map_err(|source| Error::CreateLog {
            path: output.to_path_buf(),
            source,
        })?;
    let mut stats = CorrectStats::default();
    let copy = emcal_log::copy_through(
        &mut reader,
        &mut writer,
        &[AURORA_CORRECTED, FOXGLOVE_CORRECTED],
        |m, w| {
            if m.topic() != AURORA_FRAMES {
                return Ok(());
            }
            let raw = m.tracker_frame()?.to_record(m.log_time)?;
            let mut corrected = correct_record(&raw, corrector, selection, &mut stats);
            if let Some(m) = expected {
                emcal_proxy::expected::annotate(&raw, &mut corrected, m);
            }
            // `frame` mirrors the corrected frame onto /foxglove/corrected.
            w.frame(FrameTopic::AuroraCorrected, &corrected)
        },
    )?;
    writer.finish()?;
    if stats.frames == 0 {
        return Err(Error::NoMessages {
            topic: AURORA_FRAMES.to_string(),
        });
    }
    Ok(Corrected {
        stats,
        truncated: copy.truncated,
    })
}
