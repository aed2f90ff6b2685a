//! The scenario: everything a simulated lab is made of, read from TOML (`docs/scenario.md`).
//!
//! Every key has a default, so an empty file is the default scenario; unknown keys are refused
//! with the key named. [`Scenario::from_toml_str`] parses and then [`Scenario::validate`]s.

use emcal_math::PoseJson;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

mod validate;

pub use validate::parse_handle;

/// A whole simulated lab (`docs/scenario.md`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    /// Seed of everything random (rig, field, trajectories, noise, clocks). `--seed` overrides it.
    pub seed: u64,
    /// True latency in milliseconds: EM frames reach the host this much later than the reference
    /// frames of the same physical instant (`interfaces.md`).
    pub latency_ms: f64,
    /// The calibration volume and the tracker's measurement volume.
    pub volume: VolumeConfig,
    /// The unknown transforms `F_A`, `F_B` and the optional reference base body.
    pub rig: RigConfig,
    /// The distortion field.
    pub field: FieldConfig,
    /// Measurement noise of both trackers.
    pub noise: NoiseConfig,
    /// The EM tracker's clock.
    pub em: ClockConfig,
    /// The optical reference tracker: clock, handles, base body.
    pub reference: ReferenceConfig,
    /// The registration session's trajectory (default: 300 static poses).
    pub registration: TrajectoryConfig,
    /// The calibration session's trajectory (default: a 60 s hand-held sweep).
    pub calibration: TrajectoryConfig,
    /// The validation session's trajectory (default: a 25 s sweep on another path).
    pub validation: TrajectoryConfig,
    /// The EM tools (default: one 6DOF sensor).
    pub tools: Vec<ToolConfig>,
    /// Host arrival delays of both devices (default none).
    pub arrival: crate::clock::ArrivalConfig,
    /// Events that change the field during a run (`[[events]]`, default none).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub events: Vec<crate::events::EventConfig>,
}

impl Default for Scenario {
    fn default() -> Self {
        Scenario {
            seed: 1,
            latency_ms: 83.7,
            volume: VolumeConfig::default(),
            rig: RigConfig::default(),
            field: FieldConfig::default(),
            noise: NoiseConfig::default(),
            em: ClockConfig::default(),
            reference: ReferenceConfig::default(),
            registration: TrajectoryConfig::default(),
            calibration: TrajectoryConfig::default(),
            validation: TrajectoryConfig::default(),
            tools: vec![ToolConfig::default()],
            arrival: crate::clock::ArrivalConfig::default(),
            events: Vec::new(),
        }
    }
}

/// The calibration cube and the tracker's measurement volume, in field-generator coordinates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VolumeConfig {
    /// Centre of the calibration cube (mm).
    pub centre_mm: [f64; 3],
    /// Edge of the calibration cube (mm); trajectories stay inside it unless their `extent_mm` is larger.
    pub size_mm: f64,
    /// Lower corner of the tracker's measurement volume (mm); outside it frames are flagged
    /// `out_of_volume`.
    pub tracker_min_mm: [f64; 3],
    /// Upper corner of the tracker's measurement volume (mm).
    pub tracker_max_mm: [f64; 3],
    /// Within this distance inside the measurement volume's boundary frames are flagged
    /// `partially_out_of_volume` (mm).
    pub partial_margin_mm: f64,
}

impl Default for VolumeConfig {
    fn default() -> Self {
        // The Aurora planar field generator's cube volume: 500 mm wide, from 50 mm to 550 mm in front.
        VolumeConfig {
            centre_mm: [0.0, 0.0, -250.0],
            size_mm: 200.0,
            tracker_min_mm: [-250.0, -250.0, -550.0],
            tracker_max_mm: [250.0, 250.0, -50.0],
            partial_margin_mm: 10.0,
        }
    }
}

/// The rig's unknown transforms. Absent transforms are drawn from the seed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RigConfig {
    /// `F_A` (field generator → reference coordinates); random when absent.
    pub f_a: Option<PoseJson>,
    /// Length of the random `F_A`'s translation (mm): how far the camera is from the field
    /// generator, or the base body when `reference.base_body` is set. Default 1500 (camera),
    /// 150 (base body).
    pub reference_distance_mm: Option<f64>,
    /// Length of the random `F_B` translations (mm): how far each EM sensor sits from the marker
    /// body's origin.
    pub sensor_offset_mm: f64,
}

impl Default for RigConfig {
    fn default() -> Self {
        RigConfig {
            f_a: None,
            reference_distance_mm: None,
            sensor_offset_mm: 80.0,
        }
    }
}

pub use crate::field_config::{BumpConfig, FieldConfig, RippleConfig, SmoothConfig};

/// Gaussian measurement noise, standard deviation per axis.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseConfig {
    /// EM position noise (mm per axis).
    pub em_position_mm: f64,
    /// EM orientation noise (degrees per axis).
    pub em_orientation_deg: f64,
    /// Optical body position noise (mm per axis).
    pub reference_position_mm: f64,
    /// Optical body orientation noise (degrees per axis).
    pub reference_orientation_deg: f64,
}

impl Default for NoiseConfig {
    fn default() -> Self {
        NoiseConfig {
            em_position_mm: 0.06,
            em_orientation_deg: 0.02,
            reference_position_mm: 0.03,
            reference_orientation_deg: 0.01,
        }
    }
}

impl NoiseConfig {
    /// The indicator value a 6DOF EM sensor reports: the order of its position noise, and never
    /// exactly 0 (the smallest value on the wire's 10⁻⁴ grid at least), since 0 is what a 5DOF
    /// sensor reports (`ndi-protocol.md` §4.3) and clients tell them apart by it.
    pub fn em_indicator(&self) -> f64 {
        (self.em_position_mm * 3f64.sqrt()).max(1e-4)
    }

    /// The indicator value an optical body reports: the order of its position noise.
    pub fn reference_indicator(&self) -> f64 {
        self.reference_position_mm * 3f64.sqrt()
    }
}

/// A tracker's clock: frame rate, rate error and host receive-time jitter.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClockConfig {
    /// Nominal frame rate (Hz).
    pub rate_hz: f64,
    /// Rate error of the device clock (parts per million; > 0 runs fast).
    pub drift_ppm: f64,
    /// Standard deviation of the host receive-time jitter (ms; Gaussian, clipped at 3σ).
    pub jitter_ms: f64,
}

impl Default for ClockConfig {
    fn default() -> Self {
        ClockConfig {
            rate_hz: 40.0,
            drift_ppm: 30.0,
            jitter_ms: 1.0,
        }
    }
}

/// The optical reference tracker.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReferenceConfig {
    /// Nominal frame rate (Hz).
    pub rate_hz: f64,
    /// Rate error (ppm).
    pub drift_ppm: f64,
    /// Receive-time jitter (ms).
    pub jitter_ms: f64,
    /// The reference's own delay from the physical instant to the host (ms); the EM tracker's is
    /// this plus the scenario's `latency_ms`.
    pub latency_ms: f64,
    /// Port handle of the marker body on the calibration object (two hex digits).
    pub handle: String,
    /// Whether a base body is fixed to the field generator (then `F_OT = T_base⁻¹ · T_tool`).
    pub base_body: bool,
    /// Port handle of the base body.
    pub base_handle: String,
    /// Pose of the base body in the camera (`T_W_base`); random when absent.
    pub camera_base: Option<PoseJson>,
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        ReferenceConfig {
            rate_hz: 60.0,
            drift_ppm: -20.0,
            jitter_ms: 0.5,
            latency_ms: 0.0,
            handle: "01".to_owned(),
            base_body: false,
            base_handle: "02".to_owned(),
            camera_base: None,
        }
    }
}

/// The kind of a trajectory.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrajectoryKind {
    /// Registration poses: hold each, move between them with rotations about all axes.
    Static,
    /// A semi-static robot grid: move, settle, hold.
    Grid,
    /// A continuous hand-held sweep with rotation (smooth random path).
    Sweep,
    /// A fast periodic sweep on a slowly wandering path (for latency tests).
    Periodic,
}

impl TrajectoryKind {
    /// The lowercase name used in TOML.
    pub fn name(self) -> &'static str {
        match self {
            TrajectoryKind::Static => "static",
            TrajectoryKind::Grid => "grid",
            TrajectoryKind::Sweep => "sweep",
            TrajectoryKind::Periodic => "periodic",
        }
    }
}

/// One session's trajectory. Absent keys take the defaults of the phase and the kind
/// (`docs/scenario.md`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrajectoryConfig {
    /// The kind; default `static` for registration, `sweep` otherwise.
    pub kind: Option<TrajectoryKind>,
    /// Number of static poses (default 300).
    pub poses: Option<u32>,
    /// Hold time at each static pose or grid point (s; default 1.0 static, 0.5 grid).
    pub hold_s: Option<f64>,
    /// Move time between poses or grid points (s; default 0.7 static, 0.4 grid).
    pub move_s: Option<f64>,
    /// Grid points per axis (default 5).
    pub grid_points: Option<u32>,
    /// Rotation amplitude about each axis (degrees; default 40 static, 20 grid, 30 sweep, 15 periodic).
    pub rotation_deg: Option<f64>,
    /// Duration of a sweep or periodic trajectory (s; default 60 calibration, 25 otherwise).
    pub duration_s: Option<f64>,
    /// Frequency of the periodic sweep (Hz; default 2.5).
    pub frequency_hz: Option<f64>,
    /// Amplitude of the periodic sweep (mm; default 40).
    pub amplitude_mm: Option<f64>,
    /// Edge of the cube the trajectory covers (mm; default the volume's `size_mm`, and
    /// [`VALIDATION_EXTENT_FRACTION`] of it for the validation). Larger than `size_mm` puts frames
    /// outside the calibrated box.
    pub extent_mm: Option<f64>,
    /// Centre of that cube (mm; default the volume's `centre_mm`).
    pub centre_mm: Option<[f64; 3]>,
}

/// The kind of an EM tool.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ToolKind {
    /// One 6DOF sensor.
    #[serde(rename = "6dof")]
    SixDof,
    /// One 5DOF sensor (no roll about its axis).
    #[serde(rename = "5dof")]
    FiveDof,
    /// A dual-5DOF port: two 5DOF sensors on one tool, two handles.
    #[serde(rename = "dual-5dof")]
    Dual5Dof,
}

/// An EM tool on the calibration object.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ToolConfig {
    /// The tool's kind.
    pub kind: ToolKind,
    /// Port handle of its (first) sensor, two hex digits; default the next free handle from `0A`.
    pub handle: Option<String>,
    /// `F_B` of its (first) sensor; random when absent.
    pub f_b: Option<PoseJson>,
    /// Random missing episodes per minute (Poisson).
    pub missing_per_min: f64,
    /// Random out-of-volume episodes per minute (Poisson).
    pub out_of_volume_per_min: f64,
    /// Mean duration of the random episodes (s; exponential).
    pub episode_mean_s: f64,
    /// Explicit episodes.
    pub episodes: Vec<EpisodeConfig>,
}

impl Default for ToolConfig {
    fn default() -> Self {
        ToolConfig {
            kind: ToolKind::SixDof,
            handle: None,
            f_b: None,
            missing_per_min: 0.0,
            out_of_volume_per_min: 0.0,
            episode_mean_s: 0.5,
            episodes: Vec::new(),
        }
    }
}

/// What happens to a tool during an episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeKind {
    /// The tool is not seen (status missing).
    Missing,
    /// The tool is out of the measurement volume (port status 0x40).
    OutOfVolume,
    /// The tool is partially out of the volume (port status 0x80).
    PartiallyOutOfVolume,
}

/// A session: which trajectory and which part of the truth.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// Registration (and latency) data.
    Registration,
    /// Calibration (field fit) data.
    Calibration,
    /// Validation data, on another path.
    Validation,
}

impl Phase {
    /// All phases in session order.
    pub const ALL: [Phase; 3] = [Phase::Registration, Phase::Calibration, Phase::Validation];

    /// The lowercase name (also the log's file stem in `simulate-log`).
    pub fn name(self) -> &'static str {
        match self {
            Phase::Registration => "registration",
            Phase::Calibration => "calibration",
            Phase::Validation => "validation",
        }
    }

    pub(crate) fn index(self) -> u64 {
        match self {
            Phase::Registration => 0,
            Phase::Calibration => 1,
            Phase::Validation => 2,
        }
    }
}

/// An explicit episode of a tool.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeConfig {
    /// What happens.
    pub kind: EpisodeKind,
    /// Start, seconds after the session's start.
    pub start_s: f64,
    /// Duration (s).
    pub duration_s: f64,
    /// The session it happens in; every session when absent.
    #[serde(default)]
    pub phase: Option<Phase>,
}

/// The default validation trajectory's cube edge as a fraction of the volume's `size_mm`: a sweep
/// over the full cube does not reach the cube's faces everywhere, so the calibration data's box (the
/// calibrated box) is smaller than the cube, and a validation sweep over the full cube left about
/// 9 % of its frames outside it, uncorrected. At 0.8 the default validation lies inside the
/// calibrated box (no frame outside on seeds 1-5).
pub const VALIDATION_EXTENT_FRACTION: f64 = 0.8;

/// A trajectory with every default resolved for its phase.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ResolvedTrajectory {
    /// The kind.
    pub kind: TrajectoryKind,
    /// Static poses.
    pub poses: u32,
    /// Hold time (s).
    pub hold_s: f64,
    /// Move time (s).
    pub move_s: f64,
    /// Grid points per axis.
    pub grid_points: u32,
    /// Rotation amplitude (radians).
    pub rotation_rad: f64,
    /// Duration of sweep / periodic (s).
    pub duration_s: f64,
    /// Periodic frequency (Hz).
    pub frequency_hz: f64,
    /// Periodic amplitude (mm).
    pub amplitude_mm: f64,
    /// Cube edge (mm).
    pub extent_mm: f64,
    /// Cube centre (mm).
    pub centre_mm: [f64; 3],
}

impl Scenario {
    /// Parses a scenario from TOML text and validates it. Unknown keys are refused with their name.
    pub fn from_toml_str(text: &str) -> Result<Scenario> {
        let scenario: Scenario = toml::from_str(text).map_err(|e| Error::Toml {
            message: e.to_string().trim_end().replace('\n', " "),
        })?;
        scenario.validate()?;
        Ok(scenario)
    }

    /// The scenario as TOML text (every key written).
    pub fn to_toml_string(&self) -> String {
        // Serialising plain structs of numbers, strings and options cannot fail.
        toml::to_string(self).unwrap_or_default()
    }

    /// The trajectory of a phase, with every default resolved.
    pub fn trajectory(&self, phase: Phase) -> ResolvedTrajectory {
        let c = match phase {
            Phase::Registration => &self.registration,
            Phase::Calibration => &self.calibration,
            Phase::Validation => &self.validation,
        };
        let kind = c.kind.unwrap_or(match phase {
            Phase::Registration => TrajectoryKind::Static,
            _ => TrajectoryKind::Sweep,
        });
        let (hold, mv, rot) = match kind {
            TrajectoryKind::Static => (1.0, 0.7, 40.0),
            TrajectoryKind::Grid => (0.5, 0.4, 20.0),
            TrajectoryKind::Sweep => (0.0, 0.0, 30.0),
            TrajectoryKind::Periodic => (0.0, 0.0, 15.0),
        };
        ResolvedTrajectory {
            kind,
            poses: c.poses.unwrap_or(300),
            hold_s: c.hold_s.unwrap_or(hold),
            move_s: c.move_s.unwrap_or(mv),
            grid_points: c.grid_points.unwrap_or(5),
            rotation_rad: c.rotation_deg.unwrap_or(rot).to_radians(),
            duration_s: c.duration_s.unwrap_or(match phase {
                Phase::Calibration => 60.0,
                _ => 25.0,
            }),
            frequency_hz: c.frequency_hz.unwrap_or(2.5),
            amplitude_mm: c.amplitude_mm.unwrap_or(40.0),
            extent_mm: c.extent_mm.unwrap_or(match phase {
                Phase::Validation => VALIDATION_EXTENT_FRACTION * self.volume.size_mm,
                _ => self.volume.size_mm,
            }),
            centre_mm: c.centre_mm.unwrap_or(self.volume.centre_mm),
        }
    }
}

impl ReferenceConfig {
    /// The reference tracker's clock settings.
    pub fn clock(&self) -> ClockConfig {
        ClockConfig {
            rate_hz: self.rate_hz,
            drift_ppm: self.drift_ppm,
            jitter_ms: self.jitter_ms,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_validation_sweep_lies_inside_the_calibration_sweeps_box() {
        use crate::Trajectory;
        use nalgebra::UnitQuaternion;
        let s = Scenario::default();
        let val = s.trajectory(Phase::Validation);
        assert_eq!(val.extent_mm, VALIDATION_EXTENT_FRACTION * s.volume.size_mm);
        assert_eq!(s.trajectory(Phase::Calibration).extent_mm, s.volume.size_mm);
        // Frames at 40 Hz; the smallest margin of the validation positions inside the box of the
        // calibration positions, over several seeds (any seed pair: the path generator is one).
        let positions = |phase: Phase, seed: u64| {
            let traj = Trajectory::new(&s.trajectory(phase), UnitQuaternion::identity(), seed);
            let n = (traj.duration_s() * 40.0) as usize;
            (0..n)
                .map(|k| traj.pose_at(k as f64 / 40.0).translation.vector)
                .collect::<Vec<_>>()
        };
        let mut worst = f64::INFINITY;
        for seed in 0..8 {
            let cal = positions(Phase::Calibration, 100 + seed);
            let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for p in &cal {
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
            for p in positions(Phase::Validation, 200 + seed) {
                for a in 0..3 {
                    worst = worst.min(p[a] - lo[a]).min(hi[a] - p[a]);
                }
            }
        }
        // A margin of several millimetres: more than the distortion moves a measured position.
        assert!(
            worst > 5.0,
            "validation {worst:.2} mm inside the calibration box"
        );
    }

    #[test]
    fn empty_file_is_the_default() {
        let s = Scenario::from_toml_str("").unwrap();
        assert_eq!(s, Scenario::default());
        assert_eq!(
            s.trajectory(Phase::Registration).kind,
            TrajectoryKind::Static
        );
        assert_eq!(s.trajectory(Phase::Registration).poses, 300);
        assert_eq!(s.trajectory(Phase::Calibration).kind, TrajectoryKind::Sweep);
        assert_eq!(s.trajectory(Phase::Calibration).duration_s, 60.0);
        assert_eq!(s.tools.len(), 1);
    }

    #[test]
    fn unknown_keys_are_named() {
        for (text, key) in [
            ("sed = 3", "sed"),
            ("[noise]\nem_position = 0.1", "em_position"),
            ("[[tools]]\nkind = \"6dof\"\ncolour = 1", "colour"),
            ("[calibration]\nkind = \"sweep\"\nspeed = 3", "speed"),
            ("[field.bump]\nwidth = 3", "width"),
        ] {
            let err = Scenario::from_toml_str(text).unwrap_err().to_string();
            assert!(err.contains(&format!("`{key}`")), "{text:?} gave {err}");
        }
    }

    #[test]
    fn bad_values_are_named() {
        for (text, key) in [
            ("[em]\nrate_hz = 0", "em.rate_hz"),
            ("[field]\nfamily = \"wobbly\"", "field.family"),
            ("[calibration]\nduration_s = -1", "calibration.duration_s"),
            ("[reference]\nhandle = \"XYZ\"", "reference.handle"),
            ("tools = []", "tools"),
            (
                "[[tools]]\nkind = \"6dof\"\nf_b = { q = [2.0, 0.0, 0.0, 0.0], t = [0.0, 0.0, 0.0] }",
                "tools[0].f_b",
            ),
        ] {
            let err = Scenario::from_toml_str(text).unwrap_err().to_string();
            assert!(err.contains(key), "{text:?} gave {err}");
        }
        let err = Scenario::from_toml_str("[em]\nrate_hz = \"fast\"")
            .unwrap_err()
            .to_string();
        assert!(err.contains("rate_hz"), "{err}");
    }

    #[test]
    fn round_trips_through_toml() {
        let mut s = Scenario::default();
        s.calibration.kind = Some(TrajectoryKind::Grid);
        s.tools.push(ToolConfig {
            kind: ToolKind::Dual5Dof,
            episodes: vec![EpisodeConfig {
                kind: EpisodeKind::Missing,
                start_s: 1.0,
                duration_s: 2.0,
                phase: Some(Phase::Validation),
            }],
            ..ToolConfig::default()
        });
        let back = Scenario::from_toml_str(&s.to_toml_string()).unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn handles_parse() {
        assert_eq!(parse_handle("k", "0a").unwrap(), 0x0A);
        assert_eq!(parse_handle("k", "FF").unwrap(), 0xFF);
        assert!(parse_handle("k", "1").is_err());
    }
}
