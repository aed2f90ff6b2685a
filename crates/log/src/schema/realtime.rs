//! The fixed-size, `Copy`, heap-free frame types of the real-time path ([`FrameRecord`],
//! [`ToolSample`]) and the status and reason vocabularies of the contract.

use serde::{Deserialize, Serialize};

use super::MAX_TOOLS;

/// A tool's status in one frame.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, Default,
)]
#[serde(rename_all = "snake_case")]
pub enum ToolStatus {
    /// A valid pose.
    Ok,
    /// The tool is enabled but not seen in this frame.
    #[default]
    Missing,
    /// The port handle is disabled.
    Disabled,
    /// The port handle is not occupied.
    Unoccupied,
}

/// Why a tool on `/aurora/corrected` was not corrected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    /// Outside the calibrated volume.
    OutsideBox,
    /// The model asked for more than its safety bound.
    BoundExceeded,
    /// The tool was not `ok` (missing, disabled...).
    NotOk,
    /// The user restricted correction to other tools.
    NotSelected,
    /// The sensor axis lies outside the range of axes an orientation-aware model was fitted on.
    OutsideOrientations,
    /// Read only, from logs of emcal before `"tapered"`: such a tool (`corrected` true) is read as
    /// [`ToolSample::tapered`] and this reason is never written.
    EdgeTaper,
}

/// One tool of one frame, fixed size and `Copy` for the real-time path.
///
/// `q`, `t` and `rms` are meaningful only when `status` is [`ToolStatus::Ok`] (they are not
/// written otherwise). `port_status` and `frame` must be `Some` for `ok` and `missing` tools.
/// `corrected` / `reason` are written only on `/aurora/corrected`, where `corrected` is required.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ToolSample {
    /// Port handle.
    pub handle: u8,
    /// Status.
    pub status: ToolStatus,
    /// Quaternion `[w, x, y, z]`.
    pub q: [f64; 4],
    /// Position `[x, y, z]`, mm.
    pub t: [f64; 3],
    /// Device RMS error, mm.
    pub rms: f64,
    /// Port status word.
    pub port_status: Option<u32>,
    /// Device frame number.
    pub frame: Option<u32>,
    /// Port status bit 0x40.
    pub out_of_volume: bool,
    /// Port status bit 0x80.
    pub partially_out_of_volume: bool,
    /// Whether the correction was applied (only on `/aurora/corrected`).
    pub corrected: Option<bool>,
    /// Why not, when `corrected` is `Some(false)`.
    pub reason: Option<Reason>,
    /// Partially corrected (only with `corrected` `Some(true)`): just outside the box's faces or
    /// past the safety bound, where the correction fades to zero so the pose moves continuously.
    pub tapered: bool,
    /// The bound of the remaining error at this pose (only on corrected tools of
    /// `/aurora/corrected`, when the calibration has one).
    pub expected_error: Option<ExpectedError>,
}

/// The 95 % bound of the remaining error at a corrected pose (`"expected_error"`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpectedError {
    /// Position (mm).
    pub pos_mm: f64,
    /// Orientation (degrees).
    pub rot_deg: f64,
}

impl ToolSample {
    /// An `ok` tool with its pose; the volume flags are taken from `port_status` bits 0x40/0x80.
    pub fn ok(
        handle: u8,
        q: [f64; 4],
        t: [f64; 3],
        rms: f64,
        port_status: u32,
        frame: u32,
    ) -> Self {
        ToolSample {
            handle,
            status: ToolStatus::Ok,
            q,
            t,
            rms,
            port_status: Some(port_status),
            frame: Some(frame),
            out_of_volume: port_status & 0x40 != 0,
            partially_out_of_volume: port_status & 0x80 != 0,
            corrected: None,
            reason: None,
            tapered: false,
            expected_error: None,
        }
    }

    /// A `missing` tool; the volume flags are taken from `port_status` bits 0x40/0x80.
    pub fn missing(handle: u8, port_status: u32, frame: u32) -> Self {
        ToolSample {
            handle,
            status: ToolStatus::Missing,
            port_status: Some(port_status),
            frame: Some(frame),
            out_of_volume: port_status & 0x40 != 0,
            partially_out_of_volume: port_status & 0x80 != 0,
            ..ToolSample::default()
        }
    }

    /// A `disabled` tool.
    pub fn disabled(handle: u8) -> Self {
        ToolSample {
            handle,
            status: ToolStatus::Disabled,
            ..ToolSample::default()
        }
    }

    /// An `unoccupied` port handle.
    pub fn unoccupied(handle: u8) -> Self {
        ToolSample {
            handle,
            status: ToolStatus::Unoccupied,
            ..ToolSample::default()
        }
    }

    /// The same sample with the correction outcome set (for `/aurora/corrected`): a reason only
    /// when not corrected, `tapered` false.
    pub fn with_correction(mut self, corrected: bool, reason: Option<Reason>) -> Self {
        self.corrected = Some(corrected);
        self.reason = if corrected { None } else { reason };
        self.tapered = false;
        self
    }

    /// The same sample corrected only partly (`"corrected": true, "tapered": true`).
    pub fn tapered(self) -> Self {
        ToolSample {
            tapered: true,
            ..self.with_correction(true, None)
        }
    }
}

/// One device reply (BX or TX): up to [`MAX_TOOLS`] tools, fixed size and `Copy`. Two records are
/// equal when their times and their tools are (the slots past [`FrameRecord::len`] are not part of
/// the record: a record reused after [`FrameRecord::clear`] keeps old tools there).
#[derive(Debug, Clone, Copy)]
pub struct FrameRecord {
    /// Host wall-clock ns (Unix epoch) at the arrival of the reply's last byte.
    pub log_time: u64,
    len: u8,
    tools: [ToolSample; MAX_TOOLS],
}

impl PartialEq for FrameRecord {
    fn eq(&self, other: &Self) -> bool {
        self.log_time == other.log_time && self.tools() == other.tools()
    }
}

impl FrameRecord {
    /// An empty frame at `log_time`.
    pub fn new(log_time: u64) -> Self {
        FrameRecord {
            log_time,
            len: 0,
            tools: [ToolSample::default(); MAX_TOOLS],
        }
    }

    /// A frame holding `tools`; an error if there are more than [`MAX_TOOLS`].
    pub fn from_tools(log_time: u64, tools: &[ToolSample]) -> crate::Result<Self> {
        let mut frame = FrameRecord::new(log_time);
        for tool in tools {
            frame.push(*tool)?;
        }
        Ok(frame)
    }

    /// Appends a tool; an error (and no change) when the record is full.
    #[inline]
    pub fn push(&mut self, tool: ToolSample) -> crate::Result<()> {
        let slot = self
            .tools
            .get_mut(usize::from(self.len))
            .ok_or(crate::Error::TooManyTools {
                count: usize::from(self.len) + 1,
                max: MAX_TOOLS,
            })?;
        *slot = tool;
        self.len += 1;
        Ok(())
    }

    /// Removes every tool.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// The tools, in reply order.
    pub fn tools(&self) -> &[ToolSample] {
        &self.tools[..usize::from(self.len)]
    }

    /// The tools, mutable (e.g. to apply a correction in place).
    pub fn tools_mut(&mut self) -> &mut [ToolSample] {
        &mut self.tools[..usize::from(self.len)]
    }

    /// Number of tools.
    pub fn len(&self) -> usize {
        usize::from(self.len)
    }

    /// Whether the frame holds no tool.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equality_ignores_slots_past_the_length() {
        let a = ToolSample::ok(10, [1.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0], 0.1, 0x31, 7);
        let b = ToolSample::missing(11, 0x31, 8);
        let fresh = FrameRecord::from_tools(5, &[a]).unwrap();
        let mut reused = FrameRecord::from_tools(5, &[b, b]).unwrap();
        reused.clear();
        reused.push(a).unwrap();
        assert_eq!(reused, fresh);
        reused.push(b).unwrap();
        assert_ne!(reused, fresh);
        let later = FrameRecord::from_tools(6, &[a]).unwrap();
        assert_ne!(later, fresh);
    }
}
