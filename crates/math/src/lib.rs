//! emcal-math: the calibration mathematics of Wu & Taylor, *A Framework for Calibration of
//! Electromagnetic Surgical Navigation Systems*, as written out in `method.md`, and beyond it where
//! noted. Pure computation: no I/O.
//!
//! # Error fields, correction and the calibration file
//! [`error_of`] turns a measured pose and its truth into an [`ErrorSample`] (`e = p − p*`,
//! `r = log(R*ᵀR)`, at the measured `p`). [`fit_model`] fits a [`Model`] chosen by a [`ModelSpec`]
//! (`bernstein:N` or `kdtree`, the `--model` syntax): tensor-product Bernstein polynomials
//! ([`field::bernstein`]: blocked normal equations, one Cholesky for all six outputs, a relative
//! third-difference smoothness penalty so empty corners do not swing) or KD-tree cells with a linear
//! model per leaf ([`field::kdtree`]: median splits on the widest axis, sparse leaves borrow nearest
//! samples). [`cross_validate`] scores candidates on contiguous time-block folds and picks the
//! simplest within 1 % of the best combined score ([`field::cv`]). A [`Corrector`] applies a model
//! without allocating, never extrapolates outside the fit box and refuses corrections beyond its
//! [`SafetyBound`]. [`Calibration`] is the strict, checksummed calibration file.
//!
//! ```
//! use emcal_math::{Corrector, ErrorSample, FitOptions, ModelSpec, Outcome, SafetyBound, fit_model};
//! use nalgebra::{Point3, Vector3};
//!
//! // A linear distortion sampled on a grid.
//! let mut samples = Vec::new();
//! for i in 0..6 {
//!     for j in 0..6 {
//!         for k in 0..6 {
//!             let p = Point3::new(20.0 * i as f64, 20.0 * j as f64, -100.0 - 20.0 * k as f64);
//!             let e = Vector3::new(0.01 * p.x, -0.02 * p.y, 0.5);
//!             samples.push(ErrorSample::new(p, e, Vector3::zeros()));
//!         }
//!     }
//! }
//! let spec: ModelSpec = "bernstein:2".parse().unwrap();
//! let model = fit_model(&spec, &samples, &FitOptions::default()).unwrap();
//! let corrector = Corrector::new(model, SafetyBound::from_samples(&samples));
//! let (q, t, outcome) = corrector.correct_ndi([1.0, 0.0, 0.0, 0.0], [50.0, 50.0, -150.0]);
//! assert_eq!(outcome, Outcome::Corrected);
//! approx::assert_relative_eq!(t[0], 50.0 - 0.5, epsilon = 1e-6);
//! approx::assert_relative_eq!(t[2], -150.0 - 0.5, epsilon = 1e-6);
//! assert_eq!(q, [1.0, 0.0, 0.0, 0.0]);
//! ```
#![deny(missing_docs)]

pub mod calibration;
pub mod clock;
pub mod correction;
mod error;
pub mod field;
pub mod horn;
pub mod interp;
pub mod latency;
pub mod pose;
pub mod registration;
pub mod score;

pub use calibration::Calibration;
pub use correction::{Corrector, Outcome, SafetyBound};
pub use error::{Error, Result};
pub use field::{
    Aabb, BernsteinModel, CvReport, CvScore, ErrorField, ErrorSample, FitOptions, KdTreeModel,
    KdTreeOptions, Model, ModelSpec, cross_validate, error_of, fit_model,
};
pub use horn::{horn, horn_rotation};
pub use interp::{
    DEFAULT_MAX_GAP_NS, DEFAULT_MAX_GAP_PERIODS, GapLimit, Interpolated, Session, TruthNoise,
    count_pairs_at_latency, interpolate, interpolate_kinematics, normalised_weights,
    pair_at_latency, pair_with_variances, pose_pairs_at_latency,
};
pub use latency::{
    LatencyEstimate, LatencyOptions, estimate_latency, estimate_latency_near,
    estimate_latency_near_from, register_at_latency,
};
pub use pose::{Pose, PoseJson, Stamped};
pub use registration::{
    PosePair, Registration, RegistrationOptions, ResidualStats, RobustLoss, SensorKind,
    refine_registration, register, residual_stats, truth_pose,
};
pub use score::{TruthScore, score_against_truth};
