//! emcal-math: the calibration mathematics of Wu & Taylor, *A Framework for Calibration of
//! Electromagnetic Surgical Navigation Systems*, as written out in `method.md`, and beyond it where
//! noted. Pure computation: no I/O.
#![deny(missing_docs)]

pub mod calibration;
pub mod correction;
mod error;
pub mod field;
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
pub use field::{
    Aabb, BernsteinModel, CvReport, CvScore, ErrorField, ErrorSample, FitOptions, KdTreeModel,
    KdTreeOptions, Model, ModelSpec, cross_validate, error_of, fit_model,
};
pub use correction::{Corrector, Outcome, SafetyBound};
pub use calibration::Calibration;
