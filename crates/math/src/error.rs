//! The error type of emcal-math.

/// Everything that can go wrong in emcal-math. Variants carry the numbers that explain the failure.
#[derive(Debug, thiserror::Error)]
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
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
