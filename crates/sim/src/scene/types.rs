//! The values a scene hands out: sensors and bodies, samples and their flags, simulated sessions
//! and the ground truth written to `truth.json`.

use serde::{Deserialize, Serialize};

use emcal_math::PoseJson;

use crate::Pose;
use crate::field::DistortionField;
use crate::scenario::{ClockConfig, NoiseConfig, Phase, Scenario, VolumeConfig};

/// What an EM sensor measures.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum SensorKind {
    /// Full pose.
    #[serde(rename = "6dof")]
    SixDof,
    /// Position and axis direction; the reported roll is the minimal rotation from `+z`.
    #[serde(rename = "5dof")]
    FiveDof,
}

/// One EM sensor of the scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorInfo {
    /// Its port handle.
    pub handle: u8,
    /// 6DOF or 5DOF.
    pub kind: SensorKind,
    /// Index of the scenario tool it belongs to (a dual-5DOF tool has two sensors).
    pub tool: usize,
    /// `F_B` of this sensor: sensor coordinates → marker body coordinates.
    pub f_b: Pose,
}

/// The role of a body the optical reference tracks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BodyRole {
    /// The marker body on the calibration object.
    Tool,
    /// The base body fixed to the field generator.
    Base,
}

/// One body the optical reference tracks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BodyInfo {
    /// Its port handle.
    pub handle: u8,
    /// Tool or base.
    pub role: BodyRole,
}

/// Status flags of one sample, as the device would report them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Flags {
    /// The tool is not seen (status missing; the pose is then not reported).
    pub missing: bool,
    /// Out of the measurement volume (port status 0x40).
    pub out_of_volume: bool,
    /// Partially out of the volume (port status 0x80).
    pub partially_out_of_volume: bool,
}

/// One sample of a sensor or body.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    /// What the device reports (distortion and noise applied; in the device's own coordinates).
    pub measured: Pose,
    /// The true pose in the same coordinates (for an EM sensor: in `G`, without distortion).
    pub truth: Pose,
    /// Status flags.
    pub flags: Flags,
}

/// One EM frame of one sensor in a simulated session.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EmFrame {
    /// Host receive time (ns since the Unix epoch): MCAP `log_time`.
    pub log_time_ns: i64,
    /// The device's frame number.
    pub frame: u32,
    /// The sensor's port handle.
    pub handle: u8,
    /// Index of the sensor in [`Scene::sensors`](crate::Scene::sensors).
    pub sensor: usize,
    /// Physical instant of the measurement, seconds since the session's start.
    pub t_phys_s: f64,
    /// What the EM tracker reports.
    pub measured: Pose,
    /// The true sensor pose in `G`.
    pub truth: Pose,
    /// Status flags.
    pub flags: Flags,
}

/// One optical reference frame of one body in a simulated session.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefFrame {
    /// Host receive time (ns since the Unix epoch).
    pub log_time_ns: i64,
    /// The device's frame number.
    pub frame: u32,
    /// The body's port handle.
    pub handle: u8,
    /// Index of the body in [`Scene::bodies`](crate::Scene::bodies).
    pub body: usize,
    /// Physical instant of the measurement, seconds since the session's start.
    pub t_phys_s: f64,
    /// What the optical tracker reports (camera coordinates; `F_OT` itself without a base body).
    pub measured: Pose,
    /// The true pose in the same coordinates.
    pub truth: Pose,
    /// Status flags.
    pub flags: Flags,
}

/// A whole simulated session: every frame of both trackers, each sorted by `log_time_ns`.
#[derive(Clone, Debug, PartialEq)]
pub struct SimSession {
    /// Which session.
    pub phase: Phase,
    /// Host time of the session's physical start (ns since the Unix epoch).
    pub start_ns: i64,
    /// Length of the trajectory (s).
    pub duration_s: f64,
    /// EM frames: one per sensor per device frame (all sensors of a frame share `log_time_ns`).
    pub em: Vec<EmFrame>,
    /// Reference frames: one per body per device frame.
    pub reference: Vec<RefFrame>,
}

/// A sensor as `truth.json` lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorTruth {
    /// Handle, two hex digits.
    pub handle: String,
    /// `6dof` or `5dof`.
    pub kind: SensorKind,
    /// Index of its tool in the scenario.
    pub tool: usize,
    /// Its `F_B`.
    pub f_b: PoseJson,
}

/// The reference tracker as `truth.json` lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceTruth {
    /// Handle of the marker body on the calibration object.
    pub handle: String,
    /// Handle of the base body, when there is one.
    pub base_handle: Option<String>,
    /// Pose of the base body in camera coordinates, when there is one.
    pub camera_base: Option<PoseJson>,
    /// Its own delay from physical instant to host (ms).
    pub latency_ms: f64,
    /// Its clock.
    pub clock: ClockConfig,
}

/// One session as `truth.json` lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionTruth {
    /// Which session.
    pub phase: Phase,
    /// Trajectory kind.
    pub trajectory: String,
    /// Host time of its physical start (ns).
    pub start_ns: i64,
    /// Its length (s).
    pub duration_s: f64,
    /// EM device frames (replies).
    pub em_frames: usize,
    /// Reference device frames (replies).
    pub reference_frames: usize,
}

/// The ground truth of a scene (`truth.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Truth {
    /// Always `"emcal-sim-truth"`.
    pub format: String,
    /// Format version (1).
    pub version: u32,
    /// The seed the scene was drawn from.
    pub seed: u64,
    /// `F_A`: field generator → reference coordinates (the base body's when there is one).
    pub f_a: PoseJson,
    /// `F_B` of the first sensor (the default pairing).
    pub f_b: PoseJson,
    /// True latency (ms; > 0: EM frames arrive later than reference frames of the same instant).
    pub latency_ms: f64,
    /// The noise standard deviations.
    pub noise: NoiseConfig,
    /// The distortion field, completely.
    pub field: DistortionField,
    /// Every EM sensor.
    pub sensors: Vec<SensorTruth>,
    /// The reference tracker.
    pub reference: ReferenceTruth,
    /// The EM tracker's clock.
    pub em_clock: ClockConfig,
    /// The volumes.
    pub volume: VolumeConfig,
    /// The sessions written (filled by the caller that writes them).
    pub sessions: Vec<SessionTruth>,
    /// The scenario the scene was built from.
    pub scenario: Scenario,
}
