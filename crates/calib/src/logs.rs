//! Logs as calibration data: the tracker topics of one MCAP file.
//!
//! Each file is one session (`interfaces.md`, "emcal fit"); readers keep the first arrival of
//! each (handle, frame) (done by `emcal_log`). A log cut short keeps the frames of its complete
//! chunks, and says so in [`LogData::truncations`] for the caller to report.

use std::path::{Path, PathBuf};

use emcal_log::{
    AURORA_FRAMES, FrameStream, REFERENCE_FRAMES, ToolStatus, TrackerFrame, Truncation,
};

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

// One pass over the file: each frame becomes its compact observation as it is decoded, so no
// decoded message (nor its JSON) is kept beyond the frame being read.
fn read(path: &Path) -> Result<LogData> {
    let mut log = LogData {
        path: path.to_path_buf(),
        ..Default::default()
    };
    let mut stream = FrameStream::open(path, &[AURORA_FRAMES, REFERENCE_FRAMES])?;
    for item in stream.by_ref() {
        let m = item?;
        let number = m.frame.tools.iter().find_map(|t| t.frame);
        let frame = FrameObs {
            log_time: m.log_time,
            tools: obs(&m.frame),
        };
        if m.topic == AURORA_FRAMES {
            log.em.push(frame);
            log.em_frame_numbers.push(number);
        } else {
            log.reference.push(frame);
            log.reference_frame_numbers.push(number);
        }
    }
    for name in [AURORA_FRAMES, REFERENCE_FRAMES] {
        if let Some(t) = stream.reader().truncation() {
            log.truncations.push(t.clone());
        }
        let dropped = stream.duplicates_dropped_on(name);
        if dropped > 0 {
            tracing::info!(topic = %name, dropped, "repeated frames ignored");
        }
    }
    log.em.shrink_to_fit();
    log.reference.shrink_to_fit();
    for (topic, frames) in [(AURORA_FRAMES, &log.em), (REFERENCE_FRAMES, &log.reference)] {
        if frames.is_empty() {
            return Err(Error::NoMessages {
                topic: topic.to_string(),
            });
        }
    }
    log.serial = serial_of(stream.metadata());
    Ok(log)
}

/// The serial number in a log's metadata maps (as [`crate::serial::read_serial`], from the maps
/// the frame pass collected): `device_serial` of the first map that has one, else the first
/// `NDI S/N` line in any value.
fn serial_of(maps: &[std::collections::BTreeMap<String, String>]) -> Option<String> {
    let direct = maps.iter().find_map(|map| {
        map.get("device_serial")
            .filter(|s| !s.trim().is_empty())
            .map(|s| s.trim().to_string())
    });
    direct.or_else(|| {
        maps.iter().find_map(|map| {
            map.values()
                .find_map(|v| crate::serial::serial_from_text(v))
        })
    })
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
