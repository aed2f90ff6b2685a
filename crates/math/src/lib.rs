//! emcal-math: the calibration mathematics of Wu & Taylor, *A Framework for Calibration of
//! Electromagnetic Surgical Navigation Systems*, as written out in `method.md`, and beyond it where
//! noted. Pure computation: no I/O.
#![deny(missing_docs)]

pub mod calibration;
pub mod correction;
mod error;
pub mod field;
pub mod horn;
pub mod interp;
pub mod latency;
pub mod pose;
pub mod registration;
pub mod score;

pub use error::{Error, Result};
pub use pose::{Pose, PoseJson, Stamped};
pub use horn::{horn, horn_rotation};
pub use interp::{DEFAULT_MAX_GAP_NS, Session, interpolate, pair_at_latency};
pub use latency::{LatencyEstimate, LatencyOptions, estimate_latency, register_at_latency};
pub use score::{TruthScore, score_against_truth};
pub use registration::{
    PosePair, Registration, RegistrationOptions, ResidualStats, RobustLoss, refine_registration,
    register, residual_stats, truth_pose,
};
pub use field::{
    Aabb, BernsteinModel, CvReport, CvScore, ErrorField, ErrorSample, FitOptions, KdTreeModel,
    KdTreeOptions, Model, ModelSpec, cross_validate, error_of, fit_model,
};
pub use correction::{Corrector, Outcome, SafetyBound};
pub use calibration::Calibration;
