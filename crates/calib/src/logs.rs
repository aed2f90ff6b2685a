//! Logs as calibration data: the tracker topics of one MCAP file.
//!
//! Each file is one session (`interfaces.md`, "emcal fit"); readers keep the first arrival of
//! each (handle, frame) (done by `emcal_log`). A log cut short keeps the frames of its complete
//! chunks, and says so in [`LogData::truncations`] for the caller to report.
//!
//! A topic's frames are kept in compact arrays ([`TopicFrames`]: one time, one frame number and
//! one end index per frame, and every frame's tools in one flat array), so a frame costs its
//! tools' 64 bytes each and 24 bytes more, with no allocation of its own.

use std::path::{Path, PathBuf};

use emcal_log::{AURORA_FRAMES, FrameStream, REFERENCE_FRAMES, ToolStatus, Truncation};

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

/// One device reply of a [`TopicFrames`]: its time and its tools (borrowed from the arrays).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameObs<'a> {
    /// Its time (ns): the MCAP `log_time`, or its device clock's time once re-timed
    /// ([`crate::clock::retime`]).
    pub log_time: u64,
    /// The tools in the order of the reply.
    pub tools: &'a [ToolObs],
}

impl<'a> FrameObs<'a> {
    /// The tool with this handle, if present.
    pub fn tool(&self, handle: u8) -> Option<&'a ToolObs> {
        self.tools.iter().find(|t| t.handle == handle)
    }
}

/// The frames of one tracker topic, in file order, in compact arrays (module docs).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TopicFrames {
    // Frame k: its time, the device's frame number (the first tool that has one) and the end of
    // its tools in `tools` (they start at the previous frame's end).
    log_time: Vec<u64>,
    frame_number: Vec<Option<u32>>,
    end: Vec<usize>,
    tools: Vec<ToolObs>,
}

impl TopicFrames {
    /// Appends a frame: its time, the device's frame number, its tools in reply order.
    pub fn push(
        &mut self,
        log_time: u64,
        frame_number: Option<u32>,
        tools: impl IntoIterator<Item = ToolObs>,
    ) {
        self.tools.extend(tools);
        self.log_time.push(log_time);
        self.frame_number.push(frame_number);
        self.end.push(self.tools.len());
    }

    /// Frames.
    pub fn len(&self) -> usize {
        self.log_time.len()
    }

    /// No frame.
    pub fn is_empty(&self) -> bool {
        self.log_time.is_empty()
    }

    /// Frame `k`, if there is one.
    pub fn get(&self, k: usize) -> Option<FrameObs<'_>> {
        let start = match k.checked_sub(1) {
            Some(j) => *self.end.get(j)?,
            None => 0,
        };
        let end = *self.end.get(k)?;
        Some(FrameObs {
            log_time: *self.log_time.get(k)?,
            tools: self.tools.get(start..end)?,
        })
    }

    /// The frames in order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = FrameObs<'_>> + Clone + '_ {
        self.log_time
            .iter()
            .zip(&self.end)
            .enumerate()
            .map(|(k, (&log_time, &end))| {
                let start = k.checked_sub(1).and_then(|j| self.end.get(j));
                FrameObs {
                    log_time,
                    tools: self.tools.get(start.map_or(0, |&s| s)..end).unwrap_or(&[]),
                }
            })
    }

    /// Every frame's time, in order.
    pub fn log_times(&self) -> &[u64] {
        &self.log_time
    }

    /// Every frame's device frame number (the first tool that has one), in order.
    pub fn frame_numbers(&self) -> &[Option<u32>] {
        &self.frame_number
    }

    /// Every tool of every frame, in order (for questions about a handle over the whole log).
    pub fn all_tools(&self) -> &[ToolObs] {
        &self.tools
    }

    /// Whether the tool `handle` is `ok` in some frame.
    pub fn ever_ok(&self, handle: u8) -> bool {
        self.tools.iter().any(|t| t.handle == handle && t.ok)
    }

    /// The frames' times, to be replaced by device-clock times ([`crate::clock::retime`]).
    pub(crate) fn log_times_mut(&mut self) -> &mut [u64] {
        &mut self.log_time
    }

    fn shrink_to_fit(&mut self) {
        self.log_time.shrink_to_fit();
        self.frame_number.shrink_to_fit();
        self.end.shrink_to_fit();
        self.tools.shrink_to_fit();
    }
}

/// The tracker data of one log file.
#[derive(Clone, Debug, Default)]
pub struct LogData {
    /// Where it came from (for messages).
    pub path: PathBuf,
    /// `/aurora/frames`, de-duplicated, in file order.
    pub em: TopicFrames,
    /// `/reference/frames`, de-duplicated, in file order.
    pub reference: TopicFrames,
    /// The EM system's serial number from the session metadata (`VER 0`'s `NDI S/N`), when present.
    pub serial: Option<String>,
    /// Where the file was cut short (one entry per topic read): its frames up to there are used.
    pub truncations: Vec<Truncation>,
}

fn obs(t: &emcal_log::ToolRecord) -> ToolObs {
    let ok = t.status == ToolStatus::Ok;
    ToolObs {
        handle: t.handle,
        ok: ok && t.q.is_some() && t.t.is_some(),
        flagged: t.out_of_volume || t.partially_out_of_volume,
        q: t.q.unwrap_or([f64::NAN; 4]),
        t: t.t.unwrap_or([f64::NAN; 3]),
    }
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
    while let Some(item) = stream.next_frame() {
        let (topic, log_time, frame) = item?;
        let number = frame.tools.iter().find_map(|t| t.frame);
        let topic = if topic == 0 {
            &mut log.em
        } else {
            &mut log.reference
        };
        topic.push(log_time, number, frame.tools.iter().map(obs));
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
    use super::{ToolObs, TopicFrames};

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

    /// Frames at these times with these tools (no frame numbers).
    pub(crate) fn frames(frames: Vec<(u64, Vec<ToolObs>)>) -> TopicFrames {
        let mut out = TopicFrames::default();
        for (t, tools) in frames {
            out.push(t, None, tools);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::test_obs::{frames, tool};

    #[test]
    fn frames_keep_their_tools_and_times_in_order() {
        let f = frames(vec![
            (5, vec![tool(1, true), tool(2, false)]),
            (3, vec![]),
            (9, vec![tool(2, true)]),
        ]);
        assert_eq!(f.len(), 3);
        let seen: Vec<(u64, Vec<u8>)> = f
            .iter()
            .map(|o| (o.log_time, o.tools.iter().map(|t| t.handle).collect()))
            .collect();
        assert_eq!(seen, [(5, vec![1, 2]), (3, vec![]), (9, vec![2])]);
        assert_eq!(f.iter().len(), 3);
        assert_eq!(f.get(2).unwrap().tool(2).map(|t| t.ok), Some(true));
        assert_eq!(f.get(1).unwrap().tools, &[]);
        assert!(f.get(3).is_none());
        assert_eq!(f.log_times(), [5, 3, 9]);
        assert!(f.ever_ok(2) && f.ever_ok(1) && !f.ever_ok(3));
        assert!(super::TopicFrames::default().is_empty());
    }
}
