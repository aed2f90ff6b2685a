//! The crate's one error type.
//!
//! Variants that wrap another error say *what was being done* in their message and carry the
//! cause as their `source`, so that a chain printer (`anyhow`'s `{:#}`) prints one line such as
//! `reading a.mcap: the log has no messages on /aurora/frames`.

use std::path::PathBuf;

/// Everything that can go wrong in the calibration pipeline.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The log layer (MCAP reading or writing) failed.
    #[error(transparent)]
    Log(#[from] emcal_log::Error),
    /// The numerical layer (registration, latency, fit, calibration format) failed.
    #[error(transparent)]
    Math(#[from] emcal_math::Error),
    /// The operating system failed a read, write or open.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// Reading a log failed.
    #[error("reading {}", path.display())]
    ReadLog {
        /// The log.
        path: PathBuf,
        /// Why.
        #[source]
        source: Box<Error>,
    },
    /// The sensors' sample counts of a several-sensor fit do not add up to its samples.
    #[error("the sensors' sample counts {lengths:?} do not add up to the {samples} samples")]
    SensorLengths {
        /// The counts, sensor by sensor.
        lengths: Vec<usize>,
        /// The samples.
        samples: usize,
    },
    /// A log has no message on a topic the pipeline needs.
    #[error("the log has no messages on {topic}")]
    NoMessages {
        /// The topic.
        topic: String,
    },
    /// Creating an output log failed.
    #[error("creating {}", path.display())]
    CreateLog {
        /// The log to be written.
        path: PathBuf,
        /// Why.
        #[source]
        source: emcal_log::Error,
    },
    /// Auto-pairing found no message at all on a topic.
    #[error("no messages on {topic}")]
    NothingToPair {
        /// The topic.
        topic: String,
    },
    /// Auto-pairing could not choose a tool by the contract's rule.
    #[error(
        "cannot pair {topic} automatically ({total} messages; {listing}); choose with {flag} HANDLE"
    )]
    AmbiguousPairing {
        /// The topic.
        topic: String,
        /// Messages on it.
        total: usize,
        /// Every handle with its `ok` count (`0A ok in 120, ...`).
        listing: String,
        /// The flag that chooses explicitly.
        flag: String,
    },
    /// A reference base body was given without the reference tool.
    #[error("--ref-base needs --ref-tool")]
    RefBaseNeedsRefTool,
    /// The reference base and tool are the same handle.
    #[error("--ref-base and --ref-tool name the same handle {handle:02X}")]
    SameReferenceHandle {
        /// The handle.
        handle: u8,
    },
    /// `--em-tool` names the same handle twice.
    #[error("--em-tool names {handle:02X} twice")]
    SameEmHandle {
        /// The handle.
        handle: u8,
    },
    /// A chosen tool is never `ok` in one of the logs.
    #[error("{}: tool {handle:02X} ({flag}) is never ok in this log", path.display())]
    ToolNeverOk {
        /// The log.
        path: PathBuf,
        /// The tool.
        handle: u8,
        /// The flag (or role) that chose it.
        flag: String,
    },
    /// A log has no usable frame of a paired tool.
    #[error(
        "{}: no usable frames of {what} {handle:02X} ({ok} ok, {flagged} out of volume, {invalid} invalid)",
        path.display()
    )]
    NoUsableFrames {
        /// The log.
        path: PathBuf,
        /// `EM tool` or `reference tool`.
        what: &'static str,
        /// The tool.
        handle: u8,
        /// Frames with the tool present and ok.
        ok: usize,
        /// Of those, out of volume.
        flagged: usize,
        /// Of those, invalid poses.
        invalid: usize,
    },
    /// The latency estimation failed.
    #[error("estimating the latency on {logs}")]
    Latency {
        /// The logs, comma-separated.
        logs: String,
        /// Why.
        #[source]
        source: emcal_math::Error,
    },
    /// The registration failed.
    #[error("registration on {logs}")]
    Registration {
        /// The logs, comma-separated.
        logs: String,
        /// Why.
        #[source]
        source: emcal_math::Error,
    },
    /// Too few calibration frames could be paired with the reference.
    #[error(
        "only {found} calibration frames could be paired with the reference (need at least \
         {need}); check the latency and that both trackers saw the tools at the same time"
    )]
    TooFewFrames {
        /// Frames paired.
        found: usize,
        /// Frames needed.
        need: usize,
    },
    /// The cross-validation of the candidate models failed.
    #[error("cross-validation")]
    CrossValidation(#[source] emcal_math::Error),
    /// Fitting a model failed.
    #[error("fitting {spec}{purpose}")]
    ModelFit {
        /// The model (`--model` syntax).
        spec: String,
        /// What the fit was for (empty for the final model).
        purpose: &'static str,
        /// Why.
        #[source]
        source: emcal_math::Error,
    },
    /// The cross-validation has no score for the model it chose.
    #[error("no score for {spec}")]
    NoScore {
        /// The model.
        spec: String,
    },
    /// A calibration fails the format's checks when written.
    #[error("the calibration cannot be written")]
    CalibrationUnwritable(#[source] emcal_math::Error),
    /// A freshly made calibration does not load back through the strict loader.
    #[error("the calibration does not load back")]
    CalibrationReload(#[source] emcal_math::Error),
    /// Reading a calibration file failed.
    #[error("reading the calibration file {}", path.display())]
    ReadCalibration {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The fit's errors need a safety bound beyond
    /// [`MAX_SAFETY_BOUND`](crate::calibfile::MAX_SAFETY_BOUND): no file is written.
    #[error(
        "the fitted errors need a safety bound of {position_mm:.1} mm / {orientation_deg:.1}°, \
         beyond the ceiling of 50 mm / 30° a calibration file may carry; no calibration written. \
         These logs are not a field this model can represent: a 5DOF sensor's arbitrary roll read \
         as a 6DOF rotation (name it as one: --em-tool HANDLE:5dof), a wrong --em-tool / \
         --ref-tool pairing, or frames from another setup"
    )]
    FitBoundTooLarge {
        /// The bound the fit asked for, mm.
        position_mm: f64,
        /// The bound the fit asked for, degrees.
        orientation_deg: f64,
    },
    /// A calibration's `safety_bound` is beyond
    /// [`MAX_SAFETY_BOUND`](crate::calibfile::MAX_SAFETY_BOUND).
    #[error(
        "safety_bound {position_mm} mm / {orientation_deg}° is beyond the ceiling of 50 mm / 30° \
         (a corrupted or hand-edited file)"
    )]
    SafetyBoundTooLarge {
        /// The file's position bound, mm.
        position_mm: f64,
        /// The file's orientation bound, degrees.
        orientation_deg: f64,
    },
    /// A calibration file is invalid.
    #[error("calibration file {}", path.display())]
    CalibrationFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        #[source]
        source: Box<Error>,
    },
    /// A stored transform of a calibration is unusable.
    #[error("{field}")]
    CalibrationField {
        /// The field (`registration.f_a`, ...).
        field: &'static str,
        /// Why.
        #[source]
        source: emcal_math::Error,
    },
    /// A stored handle of a calibration is not a port handle.
    #[error("pairing.{field}: {message}")]
    BadStoredHandle {
        /// The field (`em_tool`, ...).
        field: &'static str,
        /// The parser's message.
        message: String,
    },
    /// A calibration file's path has no file name.
    #[error("{} is not a file name", path.display())]
    NotAFileName {
        /// The path.
        path: PathBuf,
    },
    /// Writing a calibration file failed.
    #[error("writing the calibration file {}", path.display())]
    WriteCalibration {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// No validation frame could be paired with the reference.
    #[error(
        "no EM frame could be paired with the reference at the calibration's latency ({latency_ms:.2} ms)"
    )]
    NothingToEvaluate {
        /// The calibration's latency (ms).
        latency_ms: f64,
    },
    /// The output of an offline correction is its input.
    #[error("--out {} is the input log; write elsewhere", path.display())]
    OutputIsInput {
        /// The path.
        path: PathBuf,
    },
    /// A simulated frame is stamped before the Unix epoch (a log time must be unsigned).
    #[error("log time {log_time_ns} ns is before the Unix epoch")]
    BeforeEpoch {
        /// The frame's log time (ns).
        log_time_ns: i64,
    },
    /// An offline correction failed.
    #[error("correcting {} into {}", input.display(), output.display())]
    Correct {
        /// The input log.
        input: PathBuf,
        /// The output log.
        output: PathBuf,
        /// Why.
        #[source]
        source: Box<Error>,
    },
}

impl Error {
    /// A failed model fit (`purpose`: what it was for, empty for the final model).
    pub(crate) fn model_fit(
        spec: &emcal_math::field::ModelSpec,
        purpose: &'static str,
        source: emcal_math::Error,
    ) -> Error {
        Error::ModelFit {
            spec: spec.to_string(),
            purpose,
            source,
        }
    }
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
