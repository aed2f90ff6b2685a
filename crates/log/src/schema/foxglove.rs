//! `foxglove.FrameTransforms` messages: the frames in metres for Foxglove's 3D panel.

use serde::{Deserialize, Serialize};

use super::*;

/// A `foxglove.Time`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FoxgloveTime {
    /// Seconds.
    pub sec: u32,
    /// Nanoseconds, `< 1e9`.
    pub nsec: u32,
}

impl FoxgloveTime {
    /// The time of `log_time` ns (saturating at `u32::MAX` seconds).
    pub fn from_ns(log_time: u64) -> Self {
        FoxgloveTime {
            sec: u32::try_from(log_time / 1_000_000_000).unwrap_or(u32::MAX),
            // Always < 1e9, so it fits.
            nsec: u32::try_from(log_time % 1_000_000_000).unwrap_or(0),
        }
    }
}

/// A `foxglove.Vector3` (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FoxgloveVector3 {
    /// x
    pub x: f64,
    /// y
    pub y: f64,
    /// z
    pub z: f64,
}

/// A `foxglove.Quaternion` (`x, y, z, w`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FoxgloveQuaternion {
    /// x
    pub x: f64,
    /// y
    pub y: f64,
    /// z
    pub z: f64,
    /// w
    pub w: f64,
}

/// A `foxglove.FrameTransform`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameTransform {
    /// When.
    pub timestamp: FoxgloveTime,
    /// Always [`FOXGLOVE_PARENT_FRAME`] for emcal.
    pub parent_frame_id: String,
    /// `sensor_<handle>`, e.g. `sensor_0A`.
    pub child_frame_id: String,
    /// Position in metres.
    pub translation: FoxgloveVector3,
    /// Orientation.
    pub rotation: FoxgloveQuaternion,
}

/// A `foxglove.FrameTransforms` message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct FrameTransforms {
    /// One transform per `ok` tool of the frame.
    pub transforms: Vec<FrameTransform>,
}

impl FrameTransforms {
    /// The transforms of the `ok` tools of `frame` (mm converted to metres, `[w,x,y,z]` to
    /// `{x,y,z,w}`).
    pub fn from_record(frame: &FrameRecord) -> Self {
        let timestamp = FoxgloveTime::from_ns(frame.log_time);
        FrameTransforms {
            transforms: frame
                .tools()
                .iter()
                .filter(|s| s.status == ToolStatus::Ok)
                .map(|s| FrameTransform {
                    timestamp,
                    parent_frame_id: FOXGLOVE_PARENT_FRAME.to_owned(),
                    child_frame_id: format!("sensor_{:02X}", s.handle),
                    translation: FoxgloveVector3 {
                        x: s.t[0] / 1000.0,
                        y: s.t[1] / 1000.0,
                        z: s.t[2] / 1000.0,
                    },
                    rotation: FoxgloveQuaternion {
                        x: s.q[1],
                        y: s.q[2],
                        z: s.q[3],
                        w: s.q[0],
                    },
                })
                .collect(),
        }
    }
}
