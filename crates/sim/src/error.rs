//! The error type of emcal-sim.

/// Everything that can go wrong in emcal-sim. Variants carry what explains the failure.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The scenario TOML did not parse (syntax, a wrong type, or an unknown key, which the message
    /// names together with its line).
    #[error("scenario: {message}")]
    Toml {
        /// The parser's message.
        message: String,
    },
    /// A scenario value is out of its allowed range.
    #[error("scenario: `{key}` = {value}: {reason}")]
    Invalid {
        /// The dotted key, e.g. `em.rate_hz`.
        key: String,
        /// The offending value, as written.
        value: String,
        /// What is allowed.
        reason: &'static str,
    },
    /// A sensor or body index that the scene does not have.
    #[error("no {what} with index {index} (the scene has {count})")]
    NoSuchIndex {
        /// `"EM sensor"` or `"reference body"`.
        what: &'static str,
        /// The index asked for.
        index: usize,
        /// How many there are.
        count: usize,
    },
    /// A pose given in the scenario is not a valid NDI pose.
    #[error("scenario: `{key}`: {source}")]
    Pose {
        /// The dotted key of the pose.
        key: String,
        /// What was wrong with it.
        source: emcal_math::Error,
    },
    /// A scenario tool beyond the Aurora's four ports.
    #[error("an Aurora has 4 ports; tool {tool} has none")]
    NoPort {
        /// The tool's number (from 1).
        tool: usize,
    },
    /// The truth log could not be created or started.
    #[error("{what} the truth log {}: {source}", .path.display())]
    TruthLog {
        /// What failed.
        what: &'static str,
        /// The log's path.
        path: std::path::PathBuf,
        /// emcal-log's error.
        source: emcal_log::Error,
    },
    /// The truth log could not be finished.
    #[error("finishing the truth log: {source}")]
    TruthLogFinish {
        /// emcal-log's error.
        source: emcal_log::Error,
    },
    /// The truth log was finished while a device still held it.
    #[error("the truth log is still in use by a device")]
    TruthLogInUse,
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
