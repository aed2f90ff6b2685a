//! Error fields: the distortion of the EM tracker as a function of the measured position.
//!
//! An [`ErrorSample`] holds, for one EM frame, the measured position `p` and the errors of that frame
//! against its truth (`method.md` [23-24]): the position error `e = p − p*` (mm, in the field
//! generator's coordinates `G`) and the rotation error `r = log(R*ᵀ R)` (radians). A fitted
//! [`Model`] predicts both from `p` alone (six outputs `[e_x, e_y, e_z, r_x, r_y, r_z]`), which is all
//! the proxy has at run time.
//!
//! Two model families exist, chosen by a [`ModelSpec`] (the `--model` syntax of `interfaces.md`):
//! - [`BernsteinModel`] ([`bernstein`]): tensor-product Bernstein polynomials of degree `N` [27-29];
//! - [`KdTreeModel`] ([`kdtree`]): KD-tree cells with a linear model per leaf [25-26].
//!
//! Both are used through the [`ErrorField`] trait, so that callers never care which they hold, and
//! both refuse to extrapolate: [`ErrorField::eval`] is `None` outside the box of the fit data.
//! [`cross_validate`] picks between candidates with contiguous time blocks as folds.
//!
//! Orientation-aware fields `e(p, a)` (the error also depends on the measured sensor axis `a`,
//! [`ErrorSample::a`]) live in [`axis`]: [`AxisBernsteinModel`], spec `bernstein:N+axis:M`
//! ([`ModelSpec::BernsteinAxis`], [`Model::BernsteinAxis`]). Callers that have the measured axis
//! use [`ErrorField::eval_unbounded_axis`] and [`ErrorField::axes`]; position-only models ignore
//! the axis there.

pub mod axis;
pub mod axis_cv;
pub mod axis_joint;
pub mod bernstein;
pub mod cv;
pub mod expected;
pub mod kdtree;
pub mod leverage;
pub mod moments;
pub mod robust;
pub mod spacing;

use std::fmt;
use std::str::FromStr;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

pub use axis::{AxisBernsteinModel, AxisCone, AxisModelSpec, MAX_AXIS_DEGREE, sensor_axis};
pub use axis_cv::{
    AXIS_SMOOTHING_CANDIDATES, AxisChoice, MIN_AXIS_SPREAD_DEG, axis_candidates, axis_sector_folds,
    confirm_axis_choice,
};
pub use axis_joint::{RegistrationOffsets, SampleSensor, SensorOffsets, fit_with_registration};
pub use bernstein::BernsteinModel;
pub use cv::{
    CvReport, CvScore, Filled, SMOOTHING_CANDIDATES, SmoothingChoice, choose_smoothing,
    choose_smoothing_of, cross_validate, cross_validate_filled, cross_validate_on_folds,
    cross_validate_with, default_candidates, fold_blocks, fold_ranges,
};
pub use expected::{ExpectedError, ExpectedErrorModel};
pub use kdtree::{KdTreeModel, KdTreeOptions};
pub use leverage::Leverage;
pub use robust::{Loss, RobustOptions, fit_robust, robust_samples};
pub use spacing::{BlockChoice, bound_block_samples, fold_blocks_of, sensor_fold_blocks};

use crate::{Error, Pose, Result};

/// Largest Bernstein degree accepted (`bernstein:1` … `bernstein:8`).
pub const MAX_DEGREE: u32 = 8;

/// One EM frame's error against its truth, as a function of the measured position.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ErrorSample {
    /// The measured sensor position `p` (mm, field-generator coordinates).
    pub p: Point3<f64>,
    /// The position error `e = p − p*` (mm).
    pub e: Vector3<f64>,
    /// The rotation error `r = log(R*ᵀ R)` (axis × angle, radians).
    pub r: Vector3<f64>,
    /// The measured sensor axis `R · ẑ` (unit vector, field-generator coordinates): the coil's
    /// direction, the one direction a 5DOF sensor measures. Position-only models ignore it.
    pub a: Vector3<f64>,
    /// The sample's weight in a fit (`1` unless the truth's uncertainty says otherwise; `> 0`).
    pub w: f64,
    /// A 5DOF sensor's sample: only the rotation across the axis `a` is data (the component of
    /// `r` along `a` is not observed and is filled, `registration::five_dof`), so its rotation
    /// residual is the axis's ([`residual_after`]). `false`: all of `r` is data.
    pub axis_only: bool,
}

impl ErrorSample {
    /// A sample with errors `e`, `r` at `p`, the axis `ẑ` and weight 1 (for synthetic data and
    /// position-only fits; [`error_of`] fills the measured axis).
    pub fn new(p: Point3<f64>, e: Vector3<f64>, r: Vector3<f64>) -> ErrorSample {
        ErrorSample {
            p,
            e,
            r,
            a: Vector3::z(),
            w: 1.0,
            axis_only: false,
        }
    }

    /// The same sample with weight `w`.
    pub fn with_weight(mut self, w: f64) -> ErrorSample {
        self.w = w;
        self
    }

    /// The six outputs `[e_x, e_y, e_z, r_x, r_y, r_z]` in the order every model uses.
    pub fn outputs(&self) -> [f64; 6] {
        [self.e.x, self.e.y, self.e.z, self.r.x, self.r.y, self.r.z]
    }

    /// Whether every number is finite.
    pub fn is_finite(&self) -> bool {
        self.p
            .iter()
            .chain(self.e.iter())
            .chain(self.r.iter())
            .chain(self.a.iter())
            .all(|v| v.is_finite())
            && self.w.is_finite()
            && self.w > 0.0
    }
}

/// The error of a measured pose against its truth (`method.md` [23-24], `interfaces.md`):
/// `e = p_meas − p_true`, `R_err = R_trueᵀ · R_meas`, `r = log(R_err)`, taken at `p = p_meas`.
pub fn error_of(measured: &Pose, truth: &Pose) -> ErrorSample {
    let p = Point3::from(measured.translation.vector);
    let e = measured.translation.vector - truth.translation.vector;
    let r_err = truth.rotation.inverse() * measured.rotation;
    ErrorSample {
        p,
        e,
        r: r_err.scaled_axis(),
        a: measured.rotation * Vector3::z(),
        w: 1.0,
        axis_only: false,
    }
}

/// An axis-aligned box in millimetres (field-generator coordinates), `min ≤ max` per axis.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Aabb {
    /// The lower corner.
    pub min: [f64; 3],
    /// The upper corner.
    pub max: [f64; 3],
}

impl Aabb {
    /// The smallest box holding every point; `None` for no points or a non-finite coordinate.
    pub fn from_points<'a>(points: impl IntoIterator<Item = &'a Point3<f64>>) -> Option<Aabb> {
        let mut b = Aabb {
            min: [f64::INFINITY; 3],
            max: [f64::NEG_INFINITY; 3],
        };
        let mut any = false;
        for p in points {
            for i in 0..3 {
                if !p[i].is_finite() {
                    return None;
                }
                b.min[i] = b.min[i].min(p[i]);
                b.max[i] = b.max[i].max(p[i]);
            }
            any = true;
        }
        any.then_some(b)
    }

    /// Whether `p` lies inside the box or on its surface (false for non-finite `p`).
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }

    /// The point of the box nearest to `p` (each coordinate clamped; NaN becomes the box centre).
    pub fn clamp(&self, p: &Point3<f64>) -> Point3<f64> {
        let mut q = *p;
        for i in 0..3 {
            q[i] = if q[i].is_nan() {
                0.5 * (self.min[i] + self.max[i])
            } else {
                q[i].clamp(self.min[i], self.max[i])
            };
        }
        q
    }

    /// The box's extent per axis, `max − min`.
    pub fn widths(&self) -> [f64; 3] {
        [
            self.max[0] - self.min[0],
            self.max[1] - self.min[1],
            self.max[2] - self.min[2],
        ]
    }

    /// Whether every bound is finite and `min ≤ max` on every axis.
    pub fn is_valid(&self) -> bool {
        (0..3).all(|i| {
            self.min[i].is_finite() && self.max[i].is_finite() && self.min[i] <= self.max[i]
        })
    }
}

/// A fitted error field: predicts `[e_x, e_y, e_z, r_x, r_y, r_z]` (mm, rad) from a measured position.
pub trait ErrorField: Send + Sync {
    /// The box of the fit data: the model is defined inside it only.
    fn bounds(&self) -> &Aabb;

    /// The model's formula at any point, inside the box or not (a polynomial extrapolates, a KD-tree
    /// uses the cell the point falls into). Allocation-free. Prefer [`ErrorField::eval`].
    fn eval_unbounded(&self, p: &Point3<f64>) -> [f64; 6];

    /// The predicted error at `p`, or `None` outside the box (emcal never extrapolates).
    /// Allocation-free.
    fn eval(&self, p: &Point3<f64>) -> Option<[f64; 6]> {
        self.bounds().contains(p).then(|| self.eval_unbounded(p))
    }

    /// The predicted error at the point of the box nearest to `p`. Allocation-free.
    fn eval_clamped(&self, p: &Point3<f64>) -> [f64; 6] {
        self.eval_unbounded(&self.bounds().clamp(p))
    }

    /// The specification this model was fitted with.
    fn spec(&self) -> ModelSpec;

    /// The model's formula at measured position `p` and sensor axis `a` (unit vector), inside the
    /// box and cone or not. Position-only models ignore `a`. Allocation-free.
    fn eval_unbounded_axis(&self, p: &Point3<f64>, a: &Vector3<f64>) -> [f64; 6] {
        let _ = a;
        self.eval_unbounded(p)
    }

    /// The cone of sensor axes the model was fitted on, for models whose errors depend on the
    /// axis (`None`: the model holds for every axis).
    fn axes(&self) -> Option<&AxisCone> {
        None
    }
}

/// Which model to fit, in the `--model` syntax of `interfaces.md`: `bernstein:N` (N = 1..8),
/// `kdtree` (default settings), `kdtree:key=value,...` (see [`KdTreeOptions`]) or
/// `bernstein:N+axis:M` (orientation-aware, M = 0..4, see [`axis`]). `auto` is not a model: the caller resolves it by [`cross_validate`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ModelSpec {
    /// Tensor-product Bernstein polynomials of this degree (1..=8).
    Bernstein {
        /// The degree N: `(N+1)³` coefficients per output.
        degree: u32,
    },
    /// KD-tree cells with a linear model per leaf.
    KdTree(KdTreeOptions),
    /// Orientation-aware Bernstein polynomials `f(p) + Σ_k a_k g_k(p)` ([`axis`]).
    BernsteinAxis {
        /// The degree N of the position part `f` (1..=8).
        degree: u32,
        /// The degree M of the axis terms `g_k` (0..=4).
        axis_degree: u32,
    },
}

impl From<AxisModelSpec> for ModelSpec {
    fn from(s: AxisModelSpec) -> ModelSpec {
        ModelSpec::BernsteinAxis {
            degree: s.degree,
            axis_degree: s.axis_degree,
        }
    }
}

const ACCEPTED_MODELS: &str = "bernstein:N (N = 1..8), bernstein:N+axis:M (M = 0..4), kdtree, or \
    kdtree:key=value,... with keys min_points, fit_points, residual_mm, min_size_mm, max_depth";

impl ModelSpec {
    /// Checks the numbers of the specification (degree range, KD-tree options).
    pub fn validate(&self) -> Result<()> {
        match self {
            ModelSpec::Bernstein { degree } if (1..=MAX_DEGREE).contains(degree) => Ok(()),
            ModelSpec::Bernstein { degree } => Err(Error::BadModelSpec {
                input: self.to_string(),
                reason: format!("degree {degree} is not in 1..=8"),
            }),
            ModelSpec::KdTree(o) => o.validate().map_err(|reason| Error::BadModelSpec {
                input: self.to_string(),
                reason,
            }),
            ModelSpec::BernsteinAxis {
                degree,
                axis_degree,
            } => AxisModelSpec {
                degree: *degree,
                axis_degree: *axis_degree,
            }
            .validate(),
        }
    }

    /// Whether the model's errors depend on the sensor axis (`bernstein:N+axis:M`).
    pub fn uses_axis(&self) -> bool {
        matches!(self, ModelSpec::BernsteinAxis { .. })
    }
}

impl fmt::Display for ModelSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelSpec::Bernstein { degree } => write!(f, "bernstein:{degree}"),
            ModelSpec::KdTree(o) if *o == KdTreeOptions::default() => f.write_str("kdtree"),
            ModelSpec::KdTree(o) => write!(
                f,
                "kdtree:min_points={},fit_points={},residual_mm={},min_size_mm={},max_depth={}",
                o.min_points, o.fit_points, o.residual_mm, o.min_size_mm, o.max_depth
            ),
            ModelSpec::BernsteinAxis {
                degree,
                axis_degree,
            } => write!(f, "bernstein:{degree}+axis:{axis_degree}"),
        }
    }
}

impl FromStr for ModelSpec {
    type Err = Error;

    fn from_str(s: &str) -> Result<ModelSpec> {
        let bad = |reason: String| Error::BadModelSpec {
            input: s.to_string(),
            reason,
        };
        let spec = if s.starts_with("bernstein:") && s.contains("+axis:") {
            ModelSpec::from(s.parse::<AxisModelSpec>()?)
        } else if let Some(n) = s.strip_prefix("bernstein:") {
            let degree: u32 = n.parse().map_err(|_| {
                bad(format!(
                    "degree {n:?} is not a number; accepted: {ACCEPTED_MODELS}"
                ))
            })?;
            ModelSpec::Bernstein { degree }
        } else if s == "kdtree" {
            ModelSpec::KdTree(KdTreeOptions::default())
        } else if let Some(params) = s.strip_prefix("kdtree:") {
            let mut o = KdTreeOptions::default();
            for kv in params.split(',') {
                let (k, v) = kv.split_once('=').ok_or_else(|| {
                    bad(format!(
                        "{kv:?} is not key=value; accepted: {ACCEPTED_MODELS}"
                    ))
                })?;
                let num = |v: &str| -> Result<f64> {
                    v.parse::<f64>()
                        .map_err(|_| bad(format!("{k}: {v:?} is not a number")))
                };
                let int = |v: &str| -> Result<u64> {
                    v.parse::<u64>()
                        .map_err(|_| bad(format!("{k}: {v:?} is not a whole number")))
                };
                match k {
                    "min_points" => o.min_points = int(v)? as usize,
                    "fit_points" => o.fit_points = int(v)? as usize,
                    "residual_mm" => o.residual_mm = num(v)?,
                    "min_size_mm" => o.min_size_mm = num(v)?,
                    "max_depth" => o.max_depth = u32::try_from(int(v)?).unwrap_or(u32::MAX),
                    _ => {
                        return Err(bad(format!(
                            "unknown kdtree key {k:?}; accepted: {ACCEPTED_MODELS}"
                        )));
                    }
                }
            }
            ModelSpec::KdTree(o)
        } else if s == "auto" {
            return Err(bad(format!(
                "\"auto\" is resolved by cross-validation, not a model; accepted: {ACCEPTED_MODELS}"
            )));
        } else {
            return Err(bad(format!("accepted: {ACCEPTED_MODELS}")));
        };
        spec.validate()?;
        Ok(spec)
    }
}

impl Serialize for ModelSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for ModelSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Settings shared by the fits (the model itself is chosen by [`ModelSpec`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitOptions {
    /// Bernstein smoothness penalty, relative: the third differences of the coefficient net along
    /// each axis are penalised with weight `smoothing · trace(AᵀA) / trace(DᵀD)`, so the value does
    /// not depend on the number of samples or the units (see [`bernstein`]). Default `0.3`: with
    /// data filling a ball inside its box, degree 8 then stays within 1.4 × the largest error seen
    /// at the empty corners (1e-2 gave 5 ×) and the fit inside is more accurate than with a weaker
    /// penalty (tested); 0 turns it off.
    pub smoothing: f64,
    /// Bernstein ridge `λ‖c‖²`, relative to the mean diagonal of `AᵀA`. Default `1e-10`: only keeps
    /// the system positive definite when an axis or a corner holds no data.
    pub ridge: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            smoothing: 0.3,
            ridge: 1e-10,
        }
    }
}

impl FitOptions {
    /// Sets [`FitOptions::smoothing`].
    pub fn with_smoothing(mut self, smoothing: f64) -> Self {
        self.smoothing = smoothing;
        self
    }

    /// Sets [`FitOptions::ridge`].
    pub fn with_ridge(mut self, ridge: f64) -> Self {
        self.ridge = ridge;
        self
    }
}

/// A fitted error field of any family (serialised in the calibration file, tagged by `"type"`:
/// `"bernstein"`, `"kdtree"`, `"bernstein_axis"`; the last only in version 2 files).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum Model {
    /// A Bernstein polynomial field.
    Bernstein(BernsteinModel),
    /// A KD-tree field.
    Kdtree(KdTreeModel),
    /// An orientation-aware Bernstein field. As an [`ErrorField`] without an axis it is evaluated
    /// at the mean axis of its cone; the correction always passes the measured axis.
    #[serde(rename = "bernstein_axis")]
    BernsteinAxis(AxisBernsteinModel),
}

impl ErrorField for Model {
    fn bounds(&self) -> &Aabb {
        match self {
            Model::Bernstein(m) => m.bounds(),
            Model::Kdtree(m) => m.bounds(),
            Model::BernsteinAxis(m) => m.bounds(),
        }
    }

    fn eval_unbounded(&self, p: &Point3<f64>) -> [f64; 6] {
        match self {
            Model::Bernstein(m) => m.eval_unbounded(p),
            Model::Kdtree(m) => m.eval_unbounded(p),
            Model::BernsteinAxis(m) => m.eval_unbounded(p, &Vector3::from(m.cone().mean)),
        }
    }

    #[inline]
    fn eval_unbounded_axis(&self, p: &Point3<f64>, a: &Vector3<f64>) -> [f64; 6] {
        match self {
            Model::BernsteinAxis(m) => m.eval_unbounded(p, a),
            _ => self.eval_unbounded(p),
        }
    }

    fn axes(&self) -> Option<&AxisCone> {
        match self {
            Model::BernsteinAxis(m) => Some(m.cone()),
            _ => None,
        }
    }

    fn spec(&self) -> ModelSpec {
        match self {
            Model::Bernstein(m) => m.spec(),
            Model::Kdtree(m) => m.spec(),
            Model::BernsteinAxis(m) => m.spec().into(),
        }
    }
}

impl Model {
    /// The number of fitted numbers per output (Bernstein `(N+1)³`, KD-tree 4 per leaf, axis
    /// models `(N+1)³ + 3·(M+1)³`).
    pub fn parameter_count(&self) -> usize {
        match self {
            Model::Bernstein(m) => m.coefficient_count(),
            Model::Kdtree(m) => 4 * m.leaf_count(),
            Model::BernsteinAxis(m) => m.spec().parameter_count(),
        }
    }
}

/// Fits the model `spec` to `samples` (non-finite samples are refused; axis models read each
/// sample's axis `a` and weight `w`).
pub fn fit_model(spec: &ModelSpec, samples: &[ErrorSample], options: &FitOptions) -> Result<Model> {
    spec.validate()?;
    if let Some(i) = samples.iter().position(|s| !s.is_finite()) {
        return Err(Error::NonFiniteSample { index: i });
    }
    match spec {
        ModelSpec::Bernstein { degree } => Ok(Model::Bernstein(BernsteinModel::fit(
            *degree, samples, options,
        )?)),
        ModelSpec::KdTree(o) => Ok(Model::Kdtree(KdTreeModel::fit(o, samples)?)),
        ModelSpec::BernsteinAxis {
            degree,
            axis_degree,
        } => Ok(Model::BernsteinAxis(AxisBernsteinModel::fit(
            AxisModelSpec {
                degree: *degree,
                axis_degree: *axis_degree,
            },
            samples,
            options,
        )?)),
    }
}

/// The residual of one sample after correction by predicted errors `pred`:
/// position `|e − ê|` (mm) and orientation `|log(exp(r)·exp(−r̂))|` (degrees), since the corrected
/// frame is `(p − ê, R·exp(−r̂))` and `R = R*·exp(r)`, `p = p* + e` (`method.md` [32-33]). For a
/// 5DOF sample ([`ErrorSample::axis_only`]) the orientation is the angle between the true axis
/// `exp(−r)·a` and the corrected one `exp(−r̂)·a`, what `eval` measures: the unobserved rotation
/// about the axis (filled, not data) is not scored. `pred` all zero gives the error before
/// correction.
pub fn residual_after(sample: &ErrorSample, pred: &[f64; 6]) -> (f64, f64) {
    let de = sample.e - Vector3::new(pred[0], pred[1], pred[2]);
    let r = nalgebra::UnitQuaternion::from_scaled_axis(sample.r);
    let rh = nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(pred[3], pred[4], pred[5]));
    let angle = if sample.axis_only {
        let truth = r.inverse() * sample.a;
        let corrected = rh.inverse() * sample.a;
        truth.angle(&corrected)
    } else {
        (r * rh.inverse()).angle()
    };
    (de.norm(), angle.to_degrees())
}

#[cfg(test)]
pub(crate) mod test_fields {
    //! Shared synthetic fields and samples for the tests of this module.
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// `samples` with every 7th one 3 mm off in x and weighted 1e-4 (for weighted fits).
    pub fn down_weighted_outliers(samples: &[ErrorSample]) -> Vec<ErrorSample> {
        let off = Vector3::new(3.0, 0.0, 0.0);
        let bad = |s: &ErrorSample| ErrorSample::new(s.p, s.e + off, s.r).with_weight(1e-4);
        let pick = |(i, s): (usize, &ErrorSample)| if i % 7 == 0 { bad(s) } else { *s };
        samples.iter().enumerate().map(pick).collect()
    }

    /// `n` uniformly random points in a box of `[-100, 100] × [-80, 80] × [-300, -100]` mm with
    /// errors from `field` and optional Gaussian-ish noise of standard deviation `noise`.
    pub fn samples(
        n: usize,
        seed: u64,
        noise: f64,
        field: impl Fn(&Point3<f64>) -> [f64; 6],
    ) -> Vec<ErrorSample> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let p = Point3::new(
                    rng.random_range(-100.0..100.0),
                    rng.random_range(-80.0..80.0),
                    rng.random_range(-300.0..-100.0),
                );
                let f = field(&p);
                let mut nz = || -> f64 {
                    // Sum of uniforms: approximately normal, variance 1.
                    (0..4).map(|_| rng.random_range(-1.0..1.0)).sum::<f64>() * (3.0f64 / 4.0).sqrt()
                };
                let e = Vector3::new(
                    f[0] + noise * nz(),
                    f[1] + noise * nz(),
                    f[2] + noise * nz(),
                );
                let r = Vector3::new(
                    f[3] + noise * 1e-3 * nz(),
                    f[4] + noise * 1e-3 * nz(),
                    f[5] + noise * 1e-3 * nz(),
                );
                ErrorSample::new(p, e, r)
            })
            .collect()
    }

    /// A smooth non-polynomial field of a few millimetres and a few tenths of a degree.
    pub fn smooth(p: &Point3<f64>) -> [f64; 6] {
        let (x, y, z) = (p.x / 100.0, p.y / 80.0, (p.z + 200.0) / 100.0);
        [
            2.0 * (1.3 * x + 0.5 * z).sin() + 0.5 * y * y,
            1.5 * (0.9 * y - 0.7 * x).cos() * z,
            -1.0 + 2.5 * (0.8 * z).exp() - 0.4 * x * y,
            0.004 * (x + z).sin(),
            0.003 * y * z,
            -0.005 * (0.7 * x).cos(),
        ]
    }

    /// An axis within `max_deg` of `centre` (uniform in angle and azimuth).
    pub fn axis_near(rng: &mut ChaCha8Rng, centre: &Vector3<f64>, max_deg: f64) -> Vector3<f64> {
        let tilt = rng.random_range(0.0..max_deg).to_radians();
        let az = rng.random_range(0.0..std::f64::consts::TAU);
        let perp = centre.cross(&Vector3::x()).normalize();
        let turn =
            nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(*centre), az);
        let tilt_axis = nalgebra::Unit::new_normalize(turn * perp);
        nalgebra::UnitQuaternion::from_axis_angle(&tilt_axis, tilt) * *centre
    }

    /// `smooth(p)` plus an axis-dependent term `G(p) a` of about 0.5 mm and 0.05°.
    pub fn oriented(p: &Point3<f64>, a: &Vector3<f64>) -> [f64; 6] {
        let s = smooth(p);
        let (x, y, z) = (p.x / 100.0, p.y / 80.0, (p.z + 200.0) / 100.0);
        let g = [
            [0.6 + 0.2 * x, -0.3 * y, 0.4 * z * x],
            [0.25 * z, 0.5 - 0.2 * x * y, 0.3 * y],
            [-0.4 * x, 0.2, 0.6 + 0.1 * z * z],
        ];
        let mut out = s;
        for (i, gi) in g.iter().enumerate() {
            let ga = gi[0] * a.x + gi[1] * a.y + gi[2] * a.z;
            out[i] += ga;
            out[3 + i] += 1e-3 * ga;
        }
        out
    }

    pub fn axis_samples(
        n: usize,
        seed: u64,
        spread_deg: f64,
        noise: f64,
        field: impl Fn(&Point3<f64>, &Vector3<f64>) -> [f64; 6],
    ) -> Vec<ErrorSample> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let centre = Vector3::new(0.2, -0.3, 1.0).normalize();
        (0..n)
            .map(|_| {
                let p = Point3::new(
                    rng.random_range(-100.0..100.0),
                    rng.random_range(-80.0..80.0),
                    rng.random_range(-300.0..-100.0),
                );
                let axis = axis_near(&mut rng, &centre, spread_deg);
                let f = field(&p, &axis);
                let mut nz = || noise * (rng.random_range(-1.0..1.0) + rng.random_range(-1.0..1.0));
                let e = Vector3::new(f[0] + nz(), f[1] + nz(), f[2] + nz());
                let r = Vector3::new(f[3], f[4], f[5]);
                ErrorSample {
                    a: axis,
                    ..ErrorSample::new(p, e, r)
                }
            })
            .collect()
    }

    /// A quadratic field.
    pub fn quadratic(p: &Point3<f64>) -> [f64; 6] {
        let (x, y, z) = (p.x / 100.0, p.y / 80.0, (p.z + 200.0) / 100.0);
        [
            1.0 + 0.8 * x * x - 0.5 * y * z + 0.3 * z,
            -0.4 + 0.6 * x * y + 0.9 * z * z,
            0.2 - 1.1 * x + 0.7 * y * y - 0.3 * x * z,
            0.002 * x * x,
            -0.003 * y * z + 0.001,
            0.004 * z * z - 0.002 * x,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::{Translation3, UnitQuaternion};

    /// A 5DOF sample's rotation residual is the angle between the true and the corrected axis:
    /// a prediction that differs from the sample only in its component along the axis (the part
    /// no 5DOF sensor observes, 1.15°) leaves almost none (second order: 0.0023°), where the same
    /// sample scored as 6DOF has that 1.15° as its residual; a prediction off across the axis by
    /// 0.1° leaves 0.1°.
    #[test]
    fn a_five_dof_sample_is_scored_on_its_axis_alone() {
        let a = Vector3::new(0.3, -0.2, 0.9).normalize();
        let across = a.cross(&Vector3::x()).normalize();
        let r = 0.004 * across + 0.003 * a;
        let sample = ErrorSample {
            a,
            axis_only: true,
            ..ErrorSample::new(Point3::new(1.0, 2.0, -200.0), Vector3::zeros(), r)
        };
        let about = r + 0.02 * a;
        let pred = [0.0, 0.0, 0.0, about.x, about.y, about.z];
        assert!(residual_after(&sample, &pred).1 < 0.003);
        let six = ErrorSample {
            axis_only: false,
            ..sample
        };
        assert_relative_eq!(
            residual_after(&six, &pred).1,
            0.02f64.to_degrees(),
            epsilon = 1e-6
        );
        let off = r + 0.1f64.to_radians() * across.cross(&a);
        let pred = [0.0, 0.0, 0.0, off.x, off.y, off.z];
        assert_relative_eq!(residual_after(&sample, &pred).1, 0.1, epsilon = 1e-4);
    }

    #[test]
    fn error_of_matches_definition() {
        let truth = Pose::from_parts(
            Translation3::new(10.0, -5.0, -200.0),
            UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0),
        );
        let r_err = Vector3::new(0.01, -0.02, 0.005);
        let e = Vector3::new(0.5, -1.5, 2.0);
        let measured = Pose::from_parts(
            Translation3::from(truth.translation.vector + e),
            truth.rotation * UnitQuaternion::from_scaled_axis(r_err),
        );
        let s = error_of(&measured, &truth);
        assert_relative_eq!(s.e, e, epsilon = 1e-12);
        assert_relative_eq!(s.r, r_err, epsilon = 1e-12);
        assert_relative_eq!(s.p, Point3::new(10.5, -6.5, -198.0), epsilon = 1e-12);
    }

    #[test]
    fn model_spec_syntax() {
        assert_eq!(
            "bernstein:4".parse::<ModelSpec>().unwrap(),
            ModelSpec::Bernstein { degree: 4 }
        );
        assert_eq!(
            ModelSpec::Bernstein { degree: 4 }.to_string(),
            "bernstein:4"
        );
        assert_eq!(
            "kdtree".parse::<ModelSpec>().unwrap(),
            ModelSpec::KdTree(KdTreeOptions::default())
        );
        let custom = ModelSpec::KdTree(
            KdTreeOptions::default()
                .with_min_points(12)
                .with_residual_mm(0.125),
        );
        let text = custom.to_string();
        assert!(text.starts_with("kdtree:min_points=12,"), "{text}");
        assert_eq!(text.parse::<ModelSpec>().unwrap(), custom);
        assert_eq!(
            "kdtree:min_points=7".parse::<ModelSpec>().unwrap(),
            ModelSpec::KdTree(KdTreeOptions::default().with_min_points(7))
        );
        for bad in [
            "bernstein:0",
            "bernstein:9",
            "bernstein:x",
            "poly:3",
            "auto",
            "kdtree:foo=1",
            "kdtree:min_points=0",
        ] {
            let err = bad.parse::<ModelSpec>().unwrap_err().to_string();
            assert!(err.contains(bad), "{err}");
        }
        let err = "poly:3".parse::<ModelSpec>().unwrap_err().to_string();
        assert!(
            err.contains("bernstein:N") && err.contains("kdtree"),
            "{err}"
        );
    }

    #[test]
    fn aabb_clamp_and_contains() {
        let b = Aabb {
            min: [0.0, -1.0, 2.0],
            max: [1.0, 1.0, 3.0],
        };
        assert!(b.contains(&Point3::new(0.5, 0.0, 2.0)));
        assert!(!b.contains(&Point3::new(0.5, 0.0, 3.5)));
        assert!(!b.contains(&Point3::new(f64::NAN, 0.0, 2.5)));
        assert_eq!(
            b.clamp(&Point3::new(-4.0, 5.0, 2.5)),
            Point3::new(0.0, 1.0, 2.5)
        );
    }

    fn fitted(spec: &str) -> &'static Model {
        use std::sync::OnceLock;
        static B8: OnceLock<Model> = OnceLock::new();
        static KD: OnceLock<Model> = OnceLock::new();
        let cell = if spec == "kdtree" { &KD } else { &B8 };
        cell.get_or_init(|| {
            let s = test_fields::samples(1200, 51, 0.05, test_fields::smooth);
            fit_model(&spec.parse().unwrap(), &s, &FitOptions::default()).unwrap()
        })
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(200))]
        #[test]
        fn eval_is_finite_anywhere_in_the_box(
            u in proptest::array::uniform3(0.0f64..=1.0),
            corner in proptest::bool::ANY,
            kd in proptest::bool::ANY,
        ) {
            let m = fitted(if kd { "kdtree" } else { "bernstein:8" });
            let b = m.bounds();
            let u = if corner { u.map(|v| v.round()) } else { u };
            let p = Point3::new(
                b.min[0] + u[0] * (b.max[0] - b.min[0]),
                b.min[1] + u[1] * (b.max[1] - b.min[1]),
                b.min[2] + u[2] * (b.max[2] - b.min[2]),
            );
            let e = m.eval(&p);
            proptest::prop_assert!(e.is_some(), "{:?} outside {:?}", p, b);
            let e = e.unwrap_or([f64::NAN; 6]);
            proptest::prop_assert!(e.iter().all(|v| v.is_finite()), "{:?} at {:?}", e, p);
            // Bounded too: nothing beyond ten times the field's size (a few mm, a few 0.01 rad).
            proptest::prop_assert!(e[..3].iter().all(|v| v.abs() < 50.0), "{:?} at {:?}", e, p);
        }

        #[test]
        fn model_spec_text_round_trips(
            degree in 1u32..=8,
            min_points in 1usize..500,
            residual in 0.0f64..1.0,
        ) {
            let b = ModelSpec::Bernstein { degree };
            proptest::prop_assert_eq!(b.to_string().parse::<ModelSpec>().ok(), Some(b));
            let k = ModelSpec::KdTree(KdTreeOptions::default().with_min_points(min_points).with_residual_mm(residual));
            proptest::prop_assert_eq!(k.to_string().parse::<ModelSpec>().ok(), Some(k));
        }
    }

    #[test]
    fn fit_refuses_non_finite_samples() {
        let mut s = test_fields::samples(50, 1, 0.0, test_fields::quadratic);
        s[7].e.x = f64::NAN;
        assert!(matches!(
            fit_model(
                &ModelSpec::Bernstein { degree: 2 },
                &s,
                &FitOptions::default()
            ),
            Err(Error::NonFiniteSample { index: 7 })
        ));
    }
}
