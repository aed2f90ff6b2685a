//! Logs as calibration data: the tracker topics of one MCAP file.
//!
//! Each file is one session (`interfaces.md`, "emcal fit"); readers keep the first arrival of
//! each (handle, frame) (done by `emcal_log`). A log cut short keeps the frames of its complete
//! chunks, and says so in [`LogData::truncations`] for the caller to report.

use std::path::{Path, PathBuf};

use emcal_log::{AURORA_FRAMES, REFERENCE_FRAMES, ToolStatus, TrackerFrame, Truncation};

use crate::{Error, Result};

/// One tool of one frame, as the calibration needs it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ToolObs {
    /// Port handle.
    pub handle: u8,
    /// Status `ok` (a pose is present).
    pub ok: bool,
    /// Out of volume or partially out of volume: never calibration data.
    pub flagged: bool,
    /// Quaternion `[w, x, y, z]` (meaningful when `ok`).
    pub q: [f64; 4],
    /// Translation (mm, meaningful when `ok`).
    pub t: [f64; 3],
}

/// One device reply: its log time and its tools.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameObs {
    /// MCAP `log_time` (ns since the Unix epoch).
    pub log_time: u64,
    /// The tools in the order of the reply.
    pub tools: Vec<ToolObs>,
}

impl FrameObs {
    /// The tool with this handle, if present.
    pub fn tool(&self, handle: u8) -> Option<&ToolObs> {
        self.tools.iter().find(|t| t.handle == handle)
    }
}

/// The tracker data of one log file.
#[derive(Clone, Debug, Default)]
pub struct LogData {
    /// Where it came from (for messages).
    pub path: PathBuf,
    /// `/aurora/frames`, de-duplicated, in file order.
    pub em: Vec<FrameObs>,
    /// `/reference/frames`, de-duplicated, in file order.
    pub reference: Vec<FrameObs>,
    /// The EM system's serial number from the session metadata (`VER 0`'s `NDI S/N`), when present.
    pub serial: Option<String>,
    /// Where the file was cut short (one entry per topic read): its frames up to there are used.
    pub truncations: Vec<Truncation>,
    /// The device's frame number of each of [`LogData::em`] (the first tool that has one), for
    /// device-clock timing ([`crate::clock`]); empty when not read.
    pub em_frame_numbers: Vec<Option<u32>>,
    /// The same for [`LogData::reference`].
    pub reference_frame_numbers: Vec<Option<u32>>,
}

fn obs(frame: &TrackerFrame) -> Vec<ToolObs> {
    frame
        .tools
        .iter()
        .map(|t| {
            let ok = t.status == ToolStatus::Ok;
            ToolObs {
                handle: t.handle,
                ok: ok && t.q.is_some() && t.t.is_some(),
                flagged: t.out_of_volume || t.partially_out_of_volume,
                q: t.q.unwrap_or([f64::NAN; 4]),
                t: t.t.unwrap_or([f64::NAN; 3]),
            }
        })
        .collect()
}

/// Reads the tracker topics of one log. A malformed message or a log without `/aurora/frames` or
/// `/reference/frames` is refused with an error that names the problem; a log cut short keeps the
/// frames of its complete chunks ([`LogData::truncations`]).
pub fn load_log(path: &Path) -> Result<LogData> {
    let wrap = |source: Error| Error::ReadLog {
        path: path.to_path_buf(),
        source: Box::new(source),
    };
    std::fs::metadata(path).map_err(|e| wrap(e.into()))?;
    read(path).map_err(wrap)
}

fn read(path: &Path) -> Result<LogData> {
    let topics = emcal_log::read_frame_topics(path, &[AURORA_FRAMES, REFERENCE_FRAMES])?;
    let mut log = LogData {
        path: path.to_path_buf(),
        ..Default::default()
    };
    for (name, frames) in topics {
        if let Some(t) = &frames.truncated {
            log.truncations.push(t.clone());
        }
        let converted: Vec<FrameObs> = frames
            .frames
            .iter()
            .map(|(t, f)| FrameObs {
                log_time: *t,
                tools: obs(f),
            })
            .collect();
        if frames.duplicates_dropped > 0 {
            tracing::info!(topic = %name, dropped = frames.duplicates_dropped, "repeated frames ignored");
        }
        let numbers = frames
            .frames
            .iter()
            .map(|(_, f)| f.tools.iter().find_map(|t| t.frame))
            .collect();
        if name == AURORA_FRAMES {
            log.em = converted;
            log.em_frame_numbers = numbers;
        } else {
            log.reference = converted;
            log.reference_frame_numbers = numbers;
        }
    }
    for (topic, frames) in [(AURORA_FRAMES, &log.em), (REFERENCE_FRAMES, &log.reference)] {
        if frames.is_empty() {
            return Err(Error::NoMessages {
                topic: topic.to_string(),
            });
        }
    }
    log.serial = crate::serial::read_serial(path)?;
    Ok(log)
}

/// Observation constructors shared by the unit tests of this crate.
#[cfg(test)]
pub(crate) mod test_obs {
    use super::{FrameObs, ToolObs};

    /// A tool at a fixed pose.
    pub(crate) fn tool(handle: u8, ok: bool) -> ToolObs {
        ToolObs {
            handle,
            ok,
            flagged: false,
            q: [1.0, 0.0, 0.0, 0.0],
            t: [1.0, 2.0, 3.0],
        }
    }

    /// A frame at `t` with these tools.
    pub(crate) fn frame(t: u64, tools: Vec<ToolObs>) -> FrameObs {
        FrameObs { log_time: t, tools }
    }
}
