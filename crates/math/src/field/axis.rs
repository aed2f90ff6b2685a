//! Orientation-aware error fields: errors that depend on where the sensor points (issue 9).
//!
//! Near metal, an EM tracker's error depends on the sensor's orientation as well as its position.
//! The model here is
//!
//! `e(p, a) = f(p) + Σ_k a_k g_k(p)`  (and `r(p, a)` likewise, the same basis for all six outputs),
//!
//! with `a` the measured sensor axis ([`sensor_axis`]: the coil's direction, the sensor's `z` axis,
//! the axis a 5DOF sensor measures), `f` a tensor-product Bernstein polynomial of degree `N` and
//! each `g_k` one of degree `M` (`M = 0..4`; `M = 0` makes `g_k` a constant), both on the same box
//! as in [`super::bernstein`]. The spec is `bernstein:N+axis:M` ([`AxisModelSpec`]).
//!
//! The model is still linear in its `(N+1)³ + 3·(M+1)³` coefficients, so the fit is the one of
//! [`super::bernstein`]: normal equations gathered from weighted moments (`moments.rs`: products
//! of the bases of `f` and `g_k`, times `a_k` or `a_k a_l`, are moments of higher degree), one
//! Cholesky factorisation for all six outputs, the relative smoothness penalty applied to the net
//! of `f` (third differences) and of each `g_k` (first differences, [`AXIS_PENALTY_ORDER`])
//! separately (each block's weight relative to its own share of `trace(AᵀA)`), and the tiny ridge.
//! The fit inside the pipeline also corrects the registration the samples were measured through
//! ([`super::axis_joint`]).
//!
//! # Orientation range
//! Extrapolation in orientation is refused like extrapolation in space: the model stores the cone
//! of axes it was fitted on ([`AxisCone`]: the normalised mean axis and the largest angle of any
//! fitted axis from it), and [`AxisBernsteinModel::eval`] is `None` for a position outside the box
//! or an axis outside the cone.

use faer::{Mat, Side};
use nalgebra::{Point3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use super::bernstein::{
    MAX_BASIS, Net, PENALTY_ORDER, add_penalty_at, basis, check_box_and_coefficients,
    difference_gram, fit_box, join_outputs, split_outputs, unit_coordinates,
};
use super::moments::{AxisReach, BernsteinMoments};
use super::{Aabb, ErrorSample, FitOptions, MAX_DEGREE, ModelSpec};
use crate::{Error, Result};

/// Largest degree of the axis terms `g_k` (`bernstein:N+axis:0` … `bernstein:N+axis:4`).
pub const MAX_AXIS_DEGREE: u32 = 4;

/// The sensor axis of a measured rotation: `R · ẑ`, the coil's direction (the sensor's `z` axis,
/// the one direction a 5DOF sensor measures).
pub fn sensor_axis(rotation: &UnitQuaternion<f64>) -> Vector3<f64> {
    rotation * Vector3::z()
}

/// Whether a sample can enter an axis fit: finite numbers, positive weight and a unit axis (to
/// 1e-6).
pub(crate) fn is_axis_sample(s: &ErrorSample) -> bool {
    s.is_finite() && (s.a.norm() - 1.0).abs() < 1e-6
}

/// The range of sensor axes a model was fitted on: a cone about a mean axis.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisCone {
    /// The cone's axis (unit vector).
    pub mean: [f64; 3],
    /// The largest angle of a fitted axis from `mean` (degrees, 0..=180).
    pub max_angle_deg: f64,
}

impl AxisCone {
    /// The cone holding every axis: about their normalised mean, as wide as the farthest one.
    /// Axes whose mean nearly cancels give the whole sphere (180°). `None` for no axes or a
    /// non-finite one.
    pub fn from_axes<'a>(axes: impl IntoIterator<Item = &'a Vector3<f64>> + Clone) -> Option<Self> {
        let mut sum = Vector3::zeros();
        let mut n = 0usize;
        for a in axes.clone() {
            if !a.iter().all(|v| v.is_finite()) {
                return None;
            }
            sum += a.normalize();
            n += 1;
        }
        if n == 0 {
            return None;
        }
        if sum.norm() < 1e-6 * n as f64 {
            return Some(AxisCone {
                mean: [0.0, 0.0, 1.0],
                max_angle_deg: 180.0,
            });
        }
        let mean = sum.normalize();
        let max_angle_deg = axes
            .into_iter()
            .map(|a| a.normalize().angle(&mean).to_degrees())
            .fold(0.0, f64::max);
        Some(AxisCone {
            mean: [mean.x, mean.y, mean.z],
            max_angle_deg,
        })
    }

    /// Whether `a` (any length but zero) lies inside the cone or on its surface; false for a
    /// non-finite or zero axis. Allocation-free.
    pub fn contains(&self, a: &Vector3<f64>) -> bool {
        let n = a.norm();
        if !(n.is_finite() && n > 0.0) {
            return false;
        }
        let c = (a.x * self.mean[0] + a.y * self.mean[1] + a.z * self.mean[2]) / n;
        // Compare cosines with a rounding allowance of 1e-12 so the fitted axes themselves pass.
        c >= self.max_angle_deg.to_radians().cos() - 1e-12
    }

    fn is_valid(&self) -> bool {
        let m = Vector3::from(self.mean);
        m.iter().all(|v| v.is_finite())
            && (m.norm() - 1.0).abs() < 1e-9
            && (0.0..=180.0).contains(&self.max_angle_deg)
    }
}

/// An orientation-aware model specification, `bernstein:N+axis:M` (`N = 1..8`, `M = 0..4`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AxisModelSpec {
    /// The degree `N` of the position part `f`.
    pub degree: u32,
    /// The degree `M` of the axis terms `g_k`.
    pub axis_degree: u32,
}

impl AxisModelSpec {
    /// Checks both degrees.
    pub fn validate(&self) -> Result<()> {
        ModelSpec::Bernstein {
            degree: self.degree,
        }
        .validate()
        .map_err(|_| self.bad(format!("degree {} is not in 1..={MAX_DEGREE}", self.degree)))?;
        if self.axis_degree > MAX_AXIS_DEGREE {
            return Err(self.bad(format!(
                "axis degree {} is not in 0..={MAX_AXIS_DEGREE}",
                self.axis_degree
            )));
        }
        Ok(())
    }

    /// Fitted numbers per output: `(N+1)³ + 3·(M+1)³`.
    pub fn parameter_count(&self) -> usize {
        let (n1, m1) = (self.degree as usize + 1, self.axis_degree as usize + 1);
        n1.pow(3) + 3 * m1.pow(3)
    }

    fn bad(&self, reason: String) -> Error {
        Error::BadModelSpec {
            input: self.to_string(),
            reason,
        }
    }
}

impl fmt::Display for AxisModelSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "bernstein:{}+axis:{}", self.degree, self.axis_degree)
    }
}

impl FromStr for AxisModelSpec {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        let bad = |reason: &str| Error::BadModelSpec {
            input: s.to_string(),
            reason: format!("{reason}; accepted: bernstein:N+axis:M (N = 1..8, M = 0..4)"),
        };
        let rest = s
            .strip_prefix("bernstein:")
            .ok_or_else(|| bad("not a bernstein spec"))?;
        let (n, m) = rest
            .split_once("+axis:")
            .ok_or_else(|| bad("no \"+axis:\" part"))?;
        let spec = AxisModelSpec {
            degree: n.parse().map_err(|_| bad("the degree is not a number"))?,
            axis_degree: m
                .parse()
                .map_err(|_| bad("the axis degree is not a number"))?,
        };
        spec.validate()?;
        Ok(spec)
    }
}

impl Serialize for AxisModelSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for AxisModelSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        String::deserialize(d)?
            .parse()
            .map_err(serde::de::Error::custom)
    }
}

/// A fitted orientation-aware field `f(p) + Σ_k a_k g_k(p)` (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "AxisFile", into = "AxisFile")]
pub struct AxisBernsteinModel {
    spec: AxisModelSpec,
    bounds: Aabb,
    cone: AxisCone,
    /// `[e_x, e_y, e_z, r_x, r_y, r_z]` per basis function: `(N+1)³` of `f`, then `(M+1)³` of
    /// each of `g_x`, `g_y`, `g_z`.
    coef: Vec<[f64; 6]>,
    /// The coefficients of `f` in the layout of its evaluation.
    f: Net,
    /// Those of `g_x`, `g_y`, `g_z`, stacked.
    g: Net,
}

/// The calibration file's form of an orientation-aware model.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AxisFile {
    degree: u32,
    axis_degree: u32,
    #[serde(rename = "box")]
    bounds: Aabb,
    axes: AxisCone,
    /// Coefficients of `f`, then of `g_x`, `g_y`, `g_z`: position part (mm).
    position: Vec<[f64; 3]>,
    /// The same for the rotation part (rad).
    rotation: Vec<[f64; 3]>,
}

impl TryFrom<AxisFile> for AxisBernsteinModel {
    type Error = Error;

    fn try_from(f: AxisFile) -> Result<Self> {
        if f.position.len() != f.rotation.len() {
            return Err(Error::InvalidModel {
                reason: format!(
                    "an axis model needs as many position as rotation coefficients, found {} and {}",
                    f.position.len(),
                    f.rotation.len()
                ),
            });
        }
        let coef = join_outputs(&f.position, &f.rotation);
        let spec = AxisModelSpec {
            degree: f.degree,
            axis_degree: f.axis_degree,
        };
        AxisBernsteinModel::from_parts(spec, f.bounds, f.axes, coef)
    }
}

impl From<AxisBernsteinModel> for AxisFile {
    fn from(m: AxisBernsteinModel) -> Self {
        let (position, rotation) = split_outputs(&m.coef);
        AxisFile {
            degree: m.spec.degree,
            axis_degree: m.spec.axis_degree,
            bounds: m.bounds,
            axes: m.cone,
            position,
            rotation,
        }
    }
}

/// The basis values of one sample into `row` (length `spec.parameter_count()`).
#[inline]
pub(crate) fn design_row(
    spec: &AxisModelSpec,
    bounds: &Aabb,
    p: &Point3<f64>,
    a: &Vector3<f64>,
) -> Basis {
    let (n, m) = (spec.degree as usize, spec.axis_degree as usize);
    let mut bn = [[0.0; MAX_BASIS]; 3];
    let mut bm = [[0.0; MAX_BASIS]; 3];
    for ((bni, bmi), u) in bn
        .iter_mut()
        .zip(bm.iter_mut())
        .zip(unit_coordinates(bounds, p))
    {
        basis(n, u, bni);
        basis(m, u, bmi);
    }
    Basis {
        n1: n + 1,
        m1: m + 1,
        bn,
        bm,
        a: [a.x, a.y, a.z],
    }
}

/// The per-axis Bernstein values of one sample for both degrees, and its axis.
pub(crate) struct Basis {
    n1: usize,
    m1: usize,
    bn: [[f64; MAX_BASIS]; 3],
    bm: [[f64; MAX_BASIS]; 3],
    a: [f64; 3],
}

impl Basis {
    /// Calls `visit(index, weight)` for every basis function, in coefficient order.
    #[inline]
    pub(crate) fn for_each(&self, mut visit: impl FnMut(usize, f64)) {
        let mut idx = 0;
        for j in 0..self.n1 {
            for k in 0..self.n1 {
                let bjk = self.bn[0][j] * self.bn[1][k];
                for l in 0..self.n1 {
                    visit(idx, bjk * self.bn[2][l]);
                    idx += 1;
                }
            }
        }
        for ak in self.a {
            for j in 0..self.m1 {
                for k in 0..self.m1 {
                    let bjk = ak * self.bm[0][j] * self.bm[1][k];
                    for l in 0..self.m1 {
                        visit(idx, bjk * self.bm[2][l]);
                        idx += 1;
                    }
                }
            }
        }
    }
}

impl AxisBernsteinModel {
    /// Fits `spec` to `samples` by weighted regularised least squares (module docs; each sample
    /// counts with its weight `w`, its axis is `a`). Refuses non-finite samples and axes that are
    /// not unit vectors.
    pub fn fit(spec: AxisModelSpec, samples: &[ErrorSample], options: &FitOptions) -> Result<Self> {
        spec.validate()?;
        if let Some(i) = samples.iter().position(|s| !is_axis_sample(s)) {
            return Err(Error::NonFiniteSample { index: i });
        }
        let bounds = fit_box(samples)?;
        let cone =
            AxisCone::from_axes(samples.iter().map(|s| &s.a)).ok_or(Error::TooFewSamples {
                what: "axis model",
                need: 1,
                got: 0,
            })?;
        let reach = Some(AxisReach::of(spec));
        let coef = BernsteinMoments::accumulate_with_axes(spec.degree, reach, &bounds, samples)?
            .axis_normal_equations(spec)?
            .solve(options)?;
        Self::from_parts(spec, bounds, cone, coef)
    }

    /// Builds a model from its parts, checking spec, coefficient count, box, cone and finiteness.
    pub fn from_parts(
        spec: AxisModelSpec,
        bounds: Aabb,
        cone: AxisCone,
        coef: Vec<[f64; 6]>,
    ) -> Result<Self> {
        spec.validate().map_err(|e| Error::InvalidModel {
            reason: e.to_string(),
        })?;
        let need = spec.parameter_count();
        if coef.len() != need {
            return Err(Error::InvalidModel {
                reason: format!("{spec} needs {need} coefficients, found {}", coef.len()),
            });
        }
        check_box_and_coefficients(&bounds, &coef, "axis model")?;
        if !cone.is_valid() {
            return Err(Error::InvalidModel {
                reason: format!("axis cone {cone:?} is not a unit axis with an angle in 0..=180"),
            });
        }
        let (n1, m1) = (spec.degree as usize + 1, spec.axis_degree as usize + 1);
        let (f, g) = coef.split_at(n1.pow(3).min(coef.len()));
        Ok(AxisBernsteinModel {
            spec,
            bounds,
            cone,
            f: Net::new(n1, 1, f),
            g: Net::new(m1, 3, g),
            coef,
        })
    }

    /// The specification.
    pub fn spec(&self) -> AxisModelSpec {
        self.spec
    }

    /// The box of the fit data.
    pub fn bounds(&self) -> &Aabb {
        &self.bounds
    }

    /// The cone of fitted axes.
    pub fn cone(&self) -> &AxisCone {
        &self.cone
    }

    /// The coefficients (module docs for the order).
    pub fn coefficients(&self) -> &[[f64; 6]] {
        &self.coef
    }

    /// The formula at any position and axis, inside the box and cone or not: `f`, then the sum
    /// of the `a_k g_k`, each by the nets' evaluation of [`super::bernstein`] (the same instance
    /// as a position-only model's). Allocation-free.
    pub fn eval_unbounded(&self, p: &Point3<f64>, a: &Vector3<f64>) -> [f64; 6] {
        let u = unit_coordinates(&self.bounds, p);
        let mut out = self.f.eval(u);
        for (o, g) in out.iter_mut().zip(self.g.eval_scaled(u, [a.x, a.y, a.z])) {
            *o += g;
        }
        out
    }

    /// The predicted `[e_x, e_y, e_z, r_x, r_y, r_z]` at measured position `p` and axis `a`, or
    /// `None` outside the box or the cone of axes (no extrapolation). Allocation-free.
    pub fn eval(&self, p: &Point3<f64>, a: &Vector3<f64>) -> Option<[f64; 6]> {
        (self.bounds.contains(p) && self.cone.contains(a)).then(|| self.eval_unbounded(p, a))
    }
}

/// The order of the difference penalty on the axis terms' nets: first differences, which pull
/// each `g_k` towards a constant (the best-determined axis term, `bernstein:N+axis:0`). The third
/// differences of `f` would leave a net of degree `M ≤ 2` free: the `3·(M+1)³` coefficients would
/// rest on the ridge alone, and a sweep, which sees each position with few axes, does not
/// determine them (`bernstein:4+axis:2` validated at 3.1 mm on the orientation scenario).
const AXIS_PENALTY_ORDER: usize = 1;

/// `K = DᵀD` for first differences on `n1` points (row-major `n1 × n1`; zero for `n1 = 1`).
fn first_difference_gram(n1: usize) -> Vec<f64> {
    let mut k = vec![0.0; n1 * n1];
    for r in 0..n1.saturating_sub(AXIS_PENALTY_ORDER) {
        k[r * n1 + r] += 1.0;
        k[(r + 1) * n1 + r + 1] += 1.0;
        k[r * n1 + r + 1] -= 1.0;
        k[(r + 1) * n1 + r] -= 1.0;
    }
    k
}

/// The weighted normal equations `AᵀWA`, `AᵀWY` of a set of samples for one axis spec and box
/// (sums over samples, so the training system of a cross-validation fold is `total − fold`).
#[derive(Clone, Debug)]
pub(crate) struct AxisNormalEquations {
    spec: AxisModelSpec,
    /// `AᵀWA`, `m × m`, `m = spec.parameter_count()`.
    gram: Mat<f64>,
    /// `AᵀWY`, `m × 6`.
    rhs: Mat<f64>,
    /// Number of samples summed.
    n: usize,
}

impl AxisNormalEquations {
    /// Sums the normal equations of `samples` densely, in blocks of `BLOCK_ROWS` rows, each row
    /// and its outputs scaled by `√w`: the reference the moments (`moments.rs`) are tested against.
    #[cfg(test)]
    pub(crate) fn accumulate<'a>(
        spec: AxisModelSpec,
        bounds: &Aabb,
        samples: impl Iterator<Item = &'a ErrorSample>,
    ) -> Self {
        use super::bernstein::BLOCK_ROWS;
        use faer::linalg::matmul::matmul;
        use faer::{Accum, MatRef, Par};
        let m = spec.parameter_count();
        let mut gram = Mat::<f64>::zeros(m, m);
        let mut rhs = Mat::<f64>::zeros(m, 6);
        let mut a = vec![0.0; BLOCK_ROWS * m];
        let mut y = vec![0.0; BLOCK_ROWS * 6];
        let mut rows = 0;
        let mut n = 0;
        let flush = |rows: usize, a: &[f64], y: &[f64], gram: &mut Mat<f64>, rhs: &mut Mat<f64>| {
            if rows > 0 {
                let ab = MatRef::from_row_major_slice(&a[..rows * m], rows, m);
                let yb = MatRef::from_row_major_slice(&y[..rows * 6], rows, 6);
                matmul(gram.as_mut(), Accum::Add, ab.transpose(), ab, 1.0, Par::Seq);
                matmul(rhs.as_mut(), Accum::Add, ab.transpose(), yb, 1.0, Par::Seq);
            }
        };
        for s in samples {
            let sw = s.w.sqrt();
            if let (Some(arow), Some(yrow)) = (
                a.get_mut(rows * m..(rows + 1) * m),
                y.get_mut(rows * 6..(rows + 1) * 6),
            ) {
                design_row(&spec, bounds, &s.p, &s.a).for_each(|i, v| arow[i] = sw * v);
                for (yo, v) in yrow.iter_mut().zip(s.outputs()) {
                    *yo = sw * v;
                }
            }
            rows += 1;
            n += 1;
            if rows == BLOCK_ROWS {
                flush(rows, &a, &y, &mut gram, &mut rhs);
                rows = 0;
            }
        }
        flush(rows, &a, &y, &mut gram, &mut rhs);
        AxisNormalEquations { spec, gram, rhs, n }
    }

    /// `AᵀWA` and `AᵀWY`.
    #[cfg(test)]
    pub(crate) fn parts(&self) -> (&Mat<f64>, &Mat<f64>) {
        (&self.gram, &self.rhs)
    }

    /// A system from its sums (`gram` `m × m`, `rhs` `m × 6`, `n` samples).
    pub(crate) fn from_sums(spec: AxisModelSpec, gram: Mat<f64>, rhs: Mat<f64>, n: usize) -> Self {
        AxisNormalEquations { spec, gram, rhs, n }
    }

    /// Solves the regularised system (module docs) for the coefficients.
    pub(crate) fn solve(&self, options: &FitOptions) -> Result<Vec<[f64; 6]>> {
        let m = self.spec.parameter_count();
        let llt = self.regularised(options)?;
        let c = faer::linalg::solvers::Solve::solve(&llt, self.rhs.as_ref());
        let coef: Vec<[f64; 6]> = (0..m).map(|i| std::array::from_fn(|o| c[(i, o)])).collect();
        if coef.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::Singular {
                what: "the axis fit",
            });
        }
        Ok(coef)
    }

    /// The Cholesky factor of `AᵀWA` with the smoothness penalty and the ridge (module docs).
    pub(crate) fn regularised(
        &self,
        options: &FitOptions,
    ) -> Result<faer::linalg::solvers::Llt<f64>> {
        let spec = self.spec;
        if self.n == 0 {
            return Err(Error::TooFewSamples {
                what: "axis model",
                need: 1,
                got: 0,
            });
        }
        for (what, value) in [("smoothing", options.smoothing), ("ridge", options.ridge)] {
            if !(value >= 0.0 && value.is_finite()) {
                return Err(Error::BadOption { what, value });
            }
        }
        let m = spec.parameter_count();
        let gram = &self.gram;
        let trace: f64 = (0..m).map(|i| gram[(i, i)]).sum();
        let mut h = gram.clone();
        let (n1, m1) = (spec.degree as usize + 1, spec.axis_degree as usize + 1);
        // The blocks of f, g_x, g_y, g_z: (offset, size per axis).
        let blocks = [
            (0, n1),
            (n1.pow(3), m1),
            (n1.pow(3) + m1.pow(3), m1),
            (n1.pow(3) + 2 * m1.pow(3), m1),
        ];
        for (bi, (offset, b1)) in blocks.into_iter().enumerate() {
            // f: third differences; each g_k: first differences (AXIS_PENALTY_ORDER).
            let order = if bi == 0 {
                PENALTY_ORDER
            } else {
                AXIS_PENALTY_ORDER
            };
            if options.smoothing > 0.0 && b1 > order {
                let size = b1.pow(3);
                let block_trace: f64 = (offset..offset + size).map(|i| gram[(i, i)]).sum();
                let k = if bi == 0 {
                    difference_gram(b1)
                } else {
                    first_difference_gram(b1)
                };
                let tr_k: f64 = (0..b1).map(|i| k[i * b1 + i]).sum();
                let tr_p = 3.0 * tr_k * (b1 * b1) as f64;
                add_penalty_at(
                    &mut h,
                    &k,
                    b1,
                    options.smoothing * block_trace / tr_p,
                    offset,
                );
            }
        }
        let ridge = options.ridge * trace / m as f64;
        for i in 0..m {
            h[(i, i)] += ridge;
        }
        h.llt(Side::Lower).map_err(|_| Error::Singular {
            what: "the axis fit",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::test_fields::{axis_samples, oriented, smooth};
    use crate::field::{BernsteinModel, ErrorField, residual_after};

    /// Mean position and orientation residuals of `pred` on `check`.
    fn mean_residual(
        check: &[ErrorSample],
        pred: impl Fn(&ErrorSample) -> Option<[f64; 6]>,
    ) -> (f64, f64, usize) {
        let (mut p, mut o, mut n) = (0.0, 0.0, 0);
        for c in check {
            if let Some(e) = pred(c) {
                let (dp, dq) = residual_after(c, &e);
                p += dp;
                o += dq;
                n += 1;
            }
        }
        (p / n as f64, o / n as f64, n)
    }

    #[test]
    fn spec_parses_prints_and_refuses() {
        let s: AxisModelSpec = "bernstein:4+axis:2".parse().unwrap();
        assert_eq!(
            s,
            AxisModelSpec {
                degree: 4,
                axis_degree: 2
            }
        );
        assert_eq!(s.to_string(), "bernstein:4+axis:2");
        assert_eq!(s.parameter_count(), 125 + 3 * 27);
        assert_eq!(
            "bernstein:3+axis:0"
                .parse::<AxisModelSpec>()
                .unwrap()
                .parameter_count(),
            64 + 3
        );
        for bad in [
            "bernstein:4",
            "bernstein:9+axis:1",
            "bernstein:0+axis:1",
            "bernstein:4+axis:5",
            "bernstein:x+axis:1",
            "bernstein:4+axis:",
            "kdtree+axis:1",
        ] {
            let e = bad.parse::<AxisModelSpec>().unwrap_err().to_string();
            assert!(e.contains(bad), "{bad}: {e}");
        }
        let json = serde_json::to_string(&s).unwrap();
        assert_eq!(json, "\"bernstein:4+axis:2\"");
        assert_eq!(serde_json::from_str::<AxisModelSpec>(&json).unwrap(), s);
    }

    #[test]
    fn reproduces_an_axis_field_of_its_own_degrees() {
        // f of degree 2, g_k of degree 1: reproduced to 1e-9 without regularisation.
        let field = |p: &Point3<f64>, a: &Vector3<f64>| {
            let (x, y, z) = (p.x / 100.0, p.y / 80.0, (p.z + 200.0) / 100.0);
            let f = 0.3 + x * x * y - z * z + x * y * z;
            let g = [0.5 + x, -0.2 * y + z, 0.7 * x - 0.1];
            let ga = g[0] * a.x + g[1] * a.y + g[2] * a.z;
            [
                f + ga,
                f - ga,
                2.0 * ga,
                0.01 * f,
                0.02 * ga,
                -0.01 * (f + ga),
            ]
        };
        let s = axis_samples(1500, 11, 60.0, 0.0, field);
        let spec = "bernstein:2+axis:1".parse().unwrap();
        let opts = FitOptions::default().with_smoothing(0.0).with_ridge(0.0);
        let m = AxisBernsteinModel::fit(spec, &s, &opts).unwrap();
        for c in axis_samples(200, 12, 50.0, 0.0, field) {
            let Some(e) = m.eval(&c.p, &c.a) else {
                continue;
            };
            let t = field(&c.p, &c.a);
            for o in 0..6 {
                assert!(
                    (e[o] - t[o]).abs() < 1e-9,
                    "output {o}: {} vs {}",
                    e[o],
                    t[o]
                );
            }
        }
    }

    #[test]
    fn axis_terms_remove_what_a_position_model_cannot() {
        let noise = 0.05;
        let fit = axis_samples(4000, 1, 35.0, noise, oriented);
        let check = axis_samples(1000, 2, 30.0, noise, oriented);
        let opts = FitOptions::default();
        let axis =
            AxisBernsteinModel::fit("bernstein:6+axis:2".parse().unwrap(), &fit, &opts).unwrap();
        let pos = BernsteinModel::fit(6, &fit, &opts).unwrap();
        // The noise floor: the residual of the true field itself.
        let floor = mean_residual(&check, |c| Some(oriented(&c.p, &c.a)));
        let with_axis = mean_residual(&check, |c| axis.eval(&c.p, &c.a));
        let without = mean_residual(&check, |c| pos.eval(&c.p));
        assert!(with_axis.2 > 900, "{} checked", with_axis.2);
        assert!(
            with_axis.0 < floor.0 + 0.03,
            "axis model {:.4} mm, floor {:.4} mm",
            with_axis.0,
            floor.0
        );
        assert!(
            without.0 > floor.0 + 0.1,
            "position-only {:.4} mm, floor {:.4} mm",
            without.0,
            floor.0
        );
        assert!(
            with_axis.1 < floor.1 + 0.01,
            "axis model {:.5}°, floor {:.5}°",
            with_axis.1,
            floor.1
        );
    }

    #[test]
    fn without_orientation_dependence_it_matches_the_position_model() {
        let field = |p: &Point3<f64>, _: &Vector3<f64>| smooth(p);
        let fit = axis_samples(3000, 3, 35.0, 0.05, field);
        let check = axis_samples(800, 4, 30.0, 0.05, field);
        let opts = FitOptions::default();
        let axis =
            AxisBernsteinModel::fit("bernstein:4+axis:1".parse().unwrap(), &fit, &opts).unwrap();
        let pos = BernsteinModel::fit(4, &fit, &opts).unwrap();
        let with_axis = mean_residual(&check, |c| axis.eval(&c.p, &c.a));
        let without = mean_residual(&check, |c| pos.eval(&c.p));
        assert!(
            with_axis.0 < without.0 * 1.05 + 0.002,
            "axis {:.4} vs position-only {:.4} mm",
            with_axis.0,
            without.0
        );
    }

    #[test]
    fn refuses_axes_outside_the_cone_and_positions_outside_the_box() {
        let fit = axis_samples(800, 5, 35.0, 0.0, oriented);
        let m = AxisBernsteinModel::fit(
            "bernstein:2+axis:0".parse().unwrap(),
            &fit,
            &FitOptions::default(),
        )
        .unwrap();
        let cone = *m.cone();
        // The cone is about the data's mean axis, not the sampling centre: a little wider than 35°.
        assert!(
            cone.max_angle_deg > 30.0 && cone.max_angle_deg <= 37.0,
            "{cone:?}"
        );
        for s in &fit {
            assert!(m.eval(&s.p, &s.a).is_some());
        }
        let mean = Vector3::from(cone.mean);
        let tilt = nalgebra::Unit::new_normalize(mean.cross(&Vector3::x()));
        let outside =
            UnitQuaternion::from_axis_angle(&tilt, (cone.max_angle_deg + 1.0).to_radians()) * mean;
        let inside =
            UnitQuaternion::from_axis_angle(&tilt, (cone.max_angle_deg - 1.0).to_radians()) * mean;
        let p = fit[0].p;
        assert!(m.eval(&p, &outside).is_none());
        assert!(m.eval(&p, &inside).is_some());
        assert!(m.eval(&p, &Vector3::zeros()).is_none());
        assert!(m.eval(&p, &Vector3::new(f64::NAN, 0.0, 1.0)).is_none());
        let b = *m.bounds();
        assert!(
            m.eval(&Point3::new(b.max[0] + 1.0, p.y, p.z), &mean)
                .is_none()
        );
        // Axes all around the sphere: the cone is the whole sphere.
        let all = [Vector3::x(), -Vector3::x(), Vector3::y(), -Vector3::y()];
        let c = AxisCone::from_axes(all.iter()).unwrap();
        assert_eq!(c.max_angle_deg, 180.0);
        assert!(c.contains(&-Vector3::z()));
        assert!(AxisCone::from_axes([].iter()).is_none());
    }

    #[test]
    fn refuses_bad_samples() {
        let mut s = axis_samples(100, 6, 20.0, 0.0, oriented);
        s[7].a = Vector3::new(0.0, 0.0, 2.0);
        let err = AxisBernsteinModel::fit(
            "bernstein:2+axis:1".parse().unwrap(),
            &s,
            &FitOptions::default(),
        )
        .unwrap_err();
        assert!(matches!(err, Error::NonFiniteSample { index: 7 }), "{err}");
        let empty = AxisBernsteinModel::fit(
            "bernstein:2+axis:1".parse().unwrap(),
            &[],
            &FitOptions::default(),
        );
        assert!(empty.is_err());
    }

    #[test]
    fn serde_round_trips_and_checks_counts() {
        let s = axis_samples(600, 7, 30.0, 0.0, oriented);
        let m = AxisBernsteinModel::fit(
            "bernstein:3+axis:1".parse().unwrap(),
            &s,
            &FitOptions::default(),
        )
        .unwrap();
        let mut v = serde_json::to_value(&m).unwrap();
        assert_eq!(v["degree"], 3);
        assert_eq!(v["axis_degree"], 1);
        assert_eq!(v["position"].as_array().unwrap().len(), 64 + 24);
        let back: AxisBernsteinModel = serde_json::from_value(v.clone()).unwrap();
        assert_eq!(back, m);
        v["rotation"].as_array_mut().unwrap().pop();
        assert!(serde_json::from_value::<AxisBernsteinModel>(v.clone()).is_err());
        v["position"].as_array_mut().unwrap().pop();
        let err = serde_json::from_value::<AxisBernsteinModel>(v.clone())
            .unwrap_err()
            .to_string();
        assert!(err.contains("needs 88 coefficients, found 87"), "{err}");
        let mut w = serde_json::to_value(&m).unwrap();
        w["axes"]["mean"] = serde_json::json!([0.0, 0.0, 2.0]);
        assert!(serde_json::from_value::<AxisBernsteinModel>(w).is_err());
    }

    const POSITION: [ModelSpec; 4] = [
        ModelSpec::Bernstein { degree: 2 },
        ModelSpec::Bernstein { degree: 3 },
        ModelSpec::Bernstein { degree: 4 },
        ModelSpec::Bernstein { degree: 5 },
    ];

    /// Cross-validation over four position-only and (with `axes`) two axis candidates.
    fn auto(samples: &[ErrorSample], axes: bool) -> crate::field::CvReport {
        let mut specs = POSITION.to_vec();
        if axes {
            specs.push("bernstein:3+axis:1".parse().unwrap());
            specs.push("bernstein:4+axis:2".parse().unwrap());
        }
        crate::field::cross_validate_with(samples, &specs, 5, &FitOptions::default()).unwrap()
    }

    #[test]
    fn auto_picks_axis_terms_only_when_the_data_need_them() {
        let with = auto(&axis_samples(3000, 8, 35.0, 0.05, oriented), true);
        assert!(with.best.uses_axis(), "{:?}", with.scores);
        assert_eq!(with.scores.len(), 6);
        let flat_samples = axis_samples(3000, 9, 35.0, 0.05, |p, _| smooth(p));
        let flat = auto(&flat_samples, true);
        // A position-only model, the one chosen among position-only candidates alone.
        assert!(!flat.best.uses_axis(), "{:?}", flat.scores);
        assert_eq!(flat.best, auto(&flat_samples, false).best);
        // The position-only scores do not change when axis candidates are added.
        assert_eq!(flat.scores[..4], auto(&flat_samples, false).scores[..]);
    }

    #[test]
    fn auto_offers_axis_candidates_only_for_spread_axes() {
        let wide = axis_samples(500, 10, 35.0, 0.0, oriented);
        let specs = crate::field::axis_candidates(&wide);
        assert_eq!(specs.len(), 3);
        assert!(specs.iter().all(ModelSpec::uses_axis));
        let narrow = axis_samples(500, 10, 5.0, 0.0, oriented);
        assert!(crate::field::axis_candidates(&narrow).is_empty());
    }

    #[test]
    fn weights_count_like_repeated_samples() {
        let s = axis_samples(400, 13, 30.0, 0.05, oriented);
        let mut repeated = s.clone();
        repeated.extend_from_slice(&s[..100]);
        let mut weighted = s.clone();
        for w in &mut weighted[..100] {
            w.w = 2.0;
        }
        let spec = "bernstein:2+axis:1".parse().unwrap();
        let opts = FitOptions::default().with_smoothing(0.0);
        let a = AxisBernsteinModel::fit(spec, &repeated, &opts).unwrap();
        let b = AxisBernsteinModel::fit(spec, &weighted, &opts).unwrap();
        for (ca, cb) in a.coefficients().iter().zip(b.coefficients()) {
            for o in 0..6 {
                assert!(
                    (ca[o] - cb[o]).abs() < 1e-8 * (1.0 + ca[o].abs()),
                    "{ca:?} {cb:?}"
                );
            }
        }
        let plain = AxisBernsteinModel::fit(spec, &s, &opts).unwrap();
        assert_ne!(plain.coefficients(), b.coefficients());
    }

    #[test]
    fn model_spec_and_model_carry_axis_models() {
        let spec: ModelSpec = "bernstein:3+axis:1".parse().unwrap();
        assert_eq!(
            spec,
            ModelSpec::BernsteinAxis {
                degree: 3,
                axis_degree: 1
            }
        );
        assert_eq!(spec.to_string(), "bernstein:3+axis:1");
        assert!("bernstein:3+axis:5".parse::<ModelSpec>().is_err());
        let s = axis_samples(600, 14, 30.0, 0.0, oriented);
        let m = crate::field::fit_model(&spec, &s, &FitOptions::default()).unwrap();
        assert_eq!(m.spec(), spec);
        assert_eq!(m.parameter_count(), 64 + 24);
        let v = serde_json::to_value(&m).unwrap();
        assert_eq!(v["type"], "bernstein_axis");
        assert_eq!(serde_json::from_value::<crate::field::Model>(v).unwrap(), m);
        let c = *m.axes().unwrap();
        let p = s[0].p;
        let crate::field::Model::BernsteinAxis(inner) = &m else {
            panic!("not an axis model")
        };
        assert_eq!(
            m.eval_unbounded_axis(&p, &s[0].a),
            inner.eval_unbounded(&p, &s[0].a)
        );
        assert_eq!(
            m.eval_unbounded(&p),
            inner.eval_unbounded(&p, &Vector3::from(c.mean))
        );
    }

    #[test]
    fn sensor_axis_is_the_rotated_z_axis() {
        let q = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2);
        let a = sensor_axis(&q);
        assert!((a - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12, "{a}");
        // Roll about the axis does not change it.
        let roll = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.234);
        assert!((sensor_axis(&(q * roll)) - a).norm() < 1e-12);
    }
}
