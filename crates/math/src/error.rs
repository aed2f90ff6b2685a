//! The error type of emcal-math.

/// Everything that can go wrong in emcal-math. Variants carry the numbers that explain the failure.
#[derive(Clone, Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A number that must be finite was NaN or infinite.
    #[error("non-finite number in {what}")]
    NonFinite {
        /// What held the number.
        what: &'static str,
    },
    /// A quaternion read from outside is too far from unit norm.
    #[error("quaternion norm {norm} is not 1")]
    BadQuaternion {
        /// Its norm.
        norm: f64,
    },
    // --- registration, latency, scoring (engineer A) ---
    /// Two inputs that must be the same length are not.
    #[error("{what}: lengths differ ({left} vs {right})")]
    LengthMismatch {
        /// What was compared.
        what: &'static str,
        /// Length of the first input.
        left: usize,
        /// Length of the second input.
        right: usize,
    },
    /// A weight is negative or not finite.
    #[error("weight {index} is {value}: weights must be finite and non-negative")]
    BadWeight {
        /// Index of the weight.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// Too few points (with positive weight) for a closed-form fit.
    #[error("{what}: need at least {need} with positive weight, got {got}")]
    TooFewPoints {
        /// What was counted.
        what: &'static str,
        /// How many are needed.
        need: usize,
        /// How many there are.
        got: usize,
    },
    /// The input does not determine the answer.
    #[error("degenerate input: {what}")]
    Degenerate {
        /// Which degeneracy.
        what: &'static str,
    },
    /// Too few pose pairs for a registration.
    #[error("too few poses for a registration: need at least {need}, got {got}; record more poses")]
    TooFewPoses {
        /// How many are needed.
        need: usize,
        /// How many there are.
        got: usize,
    },
    /// The tool hardly rotated, so the registration is undetermined.
    #[error(
        "too little rotation: the largest relative rotation is {max_deg:.2}°, need at least {need_deg:.2}°; rotate the tool more (about two different axes)"
    )]
    TooLittleRotation {
        /// The largest relative rotation found, degrees.
        max_deg: f64,
        /// The required minimum, degrees.
        need_deg: f64,
    },
    /// All relative rotations share nearly one axis.
    #[error(
        "the tool rotated about a single axis only (axis spread {spread_deg:.2}°, need {need_deg:.2}°): rotate the tool about a second axis"
    )]
    SingleAxisRotation {
        /// The spread of the rotation axes, degrees.
        spread_deg: f64,
        /// The required minimum spread, degrees.
        need_deg: f64,
    },
    /// An option value is out of its range.
    #[error("invalid option {what}: {value}")]
    BadOption {
        /// The option.
        what: &'static str,
        /// Its value.
        value: f64,
    },
    /// No EM frame could be paired with the reference at any candidate latency.
    #[error(
        "no EM frame overlaps the reference track (within {max_gap_ms} ms gaps) at any latency in [{min_ms}, {max_ms}] ms"
    )]
    NoOverlap {
        /// Smallest candidate latency, ms.
        min_ms: f64,
        /// Largest candidate latency, ms.
        max_ms: f64,
        /// Longest reference gap interpolated across, ms.
        max_gap_ms: f64,
    },
    // --- error fields, correction, calibration file (engineer B) ---
    /// A `--model` specification that cannot be parsed or is out of range.
    #[error("bad model {input:?}: {reason}")]
    BadModelSpec {
        /// The text or specification given.
        input: String,
        /// What is wrong and what is accepted.
        reason: String,
    },
    /// A fit sample holds a NaN or infinite number.
    #[error("error sample {index} holds a non-finite number")]
    NonFiniteSample {
        /// Index of the sample.
        index: usize,
    },
    /// Too few samples to fit a model.
    #[error("{what}: need at least {need} samples, got {got}")]
    TooFewSamples {
        /// What was to be fitted.
        what: &'static str,
        /// How many are needed.
        need: usize,
        /// How many there are.
        got: usize,
    },
    /// A least-squares system could not be factorised.
    #[error("cannot solve the least-squares system of {what}: not positive definite")]
    Singular {
        /// Which system.
        what: &'static str,
    },
    /// A model's contents are inconsistent (sizes, indices, bounds).
    #[error("invalid model: {reason}")]
    InvalidModel {
        /// What is wrong.
        reason: String,
    },
    /// The calibration file is not complete JSON.
    #[error("calibration file is truncated (JSON ends at line {line}, column {column})")]
    CalibrationTruncated {
        /// Line of the end.
        line: usize,
        /// Column of the end.
        column: usize,
    },
    /// The calibration file holds a non-finite number (or a `null` where a number must be).
    #[error("calibration file holds a non-finite number: {detail}")]
    CalibrationNonFinite {
        /// Where, as serde or the validator reports it.
        detail: String,
    },
    /// The calibration file's `"format"` is not `"emcal-calibration"`.
    #[error("not an emcal calibration file: \"format\" is {found}, expected \"emcal-calibration\"")]
    CalibrationFormat {
        /// The value found (JSON text), or `missing`.
        found: String,
    },
    /// The calibration file's `"version"` is not one this emcal reads.
    #[error(
        "unknown calibration file version {found} (this emcal reads versions 1 to {supported})"
    )]
    CalibrationVersion {
        /// The value found (JSON text), or `missing`.
        found: String,
        /// The newest version supported.
        supported: u32,
    },
    /// The calibration file has no `"sha256"` field.
    #[error("calibration file has no \"sha256\" checksum field")]
    CalibrationMissingChecksum,
    /// The calibration file's checksum does not match its contents.
    #[error(
        "calibration file checksum mismatch: stored {stored}, computed {computed} (the file was altered or damaged)"
    )]
    CalibrationChecksum {
        /// The stored value.
        stored: String,
        /// The SHA-256 of the canonical form.
        computed: String,
    },
    /// The calibration file is not valid JSON or does not match the schema (unknown field, missing
    /// field, wrong type, wrong sizes).
    #[error("invalid calibration file: {message}")]
    CalibrationInvalid {
        /// The parser's or validator's message, naming the field.
        message: String,
    },
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
