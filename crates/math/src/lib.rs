//! emcal-math: the calibration mathematics of Wu & Taylor, *A Framework for Calibration of
//! Electromagnetic Surgical Navigation Systems*, as written out in `method.md`, and beyond it where
//! noted. Pure computation: no I/O.
#![deny(missing_docs)]

mod error;
pub mod horn;
pub mod pose;
pub mod registration;

pub use error::{Error, Result};
pub use pose::{Pose, PoseJson, Stamped};
pub use horn::{horn, horn_rotation};
pub use registration::{
    PosePair, Registration, RegistrationOptions, ResidualStats, RobustLoss, register, residual_stats,
    truth_pose,
};
