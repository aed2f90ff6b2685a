//! The expected error at a pose: a bound, at a chosen coverage (95 %), of the error that remains
//! after correction, as a function of the measured position.
//!
//! What remains after correction is noise plus what the model missed, and its size varies over
//! the volume (larger near the field generator's edges, where the distortion is strong). The model
//! here is that variation, low-degree and positive: the magnitude of the held-out residuals
//! (cross-validation: each sample corrected by a model fitted without it) is fitted by least
//! squares with a degree-1 tensor-product Bernstein polynomial over the calibrated box (eight
//! coefficients, one per corner, so the fit is trilinear between the corners), each coefficient
//! floored at a fraction of the mean residual so the scale is positive everywhere. The residual
//! divided by that scale then has about the same distribution everywhere, and the scale times the
//! chosen quantile of that ratio is the bound. The same for position (mm) and orientation
//! (degrees). [`ExpectedErrorModel::eval`] is eight products per output and allocates nothing.
//!
//! With an orientation-aware model the bound also knows the model's variance at each pose
//! ([`Leverage`]: `h(x)`, how much of a prediction's variance comes from the fit): the held-out
//! residuals are divided by `√(1 + h)` at their samples before the scale and quantile are fitted
//! ([`ExpectedErrorModel::fit_with_leverage`]), and the bound at a pose is the corners' value times
//! `√(1 + h(x))` ([`ExpectedErrorModel::eval_pose`]): a prediction interval, wider at a position
//! and axis the calibration path did not combine. Without a leverage (position-only models, files
//! written before it) `h = 0` and the bound is the corners' alone.

use nalgebra::{Point3, Quaternion, SMatrix, SVector, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::{Aabb, Leverage};
use crate::{Error, Result};

/// The coverage the bound is made for, unless asked otherwise.
pub const DEFAULT_COVERAGE: f64 = 0.95;

/// The fewest residuals a model is fitted on.
pub const MIN_RESIDUALS: usize = 40;

/// Each corner's scale is at least this fraction of the mean residual, so that a corner the data
/// hardly reach cannot drive the bound to zero (or below).
const FLOOR: f64 = 0.25;

/// A 95 % (or other) bound of the remaining error over the calibrated box (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpectedErrorModel {
    /// The fraction of frames the bound is meant to cover (`0.95`).
    pub coverage: f64,
    /// The box the corners span (mm); positions outside are clamped onto it.
    #[serde(rename = "box")]
    pub bounds: Aabb,
    /// The position bound at the box's corners (mm), corner `i` at the upper side of axis `k`
    /// when bit `k` of `i` is set.
    pub position_mm: [f64; 8],
    /// The orientation bound at the corners (degrees), in the same order.
    pub orientation_deg: [f64; 8],
    /// The chosen model's leverage (orientation-aware models; module docs): the corners are then
    /// the bound at `h = 0`, scaled by `√(1 + h(x))` at a pose. Absent, the bound is the corners'.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub leverage: Option<Leverage>,
}

/// The bound at one position: position (mm) and orientation (degrees).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpectedError {
    /// The bound of the position error (mm).
    pub position_mm: f64,
    /// The bound of the orientation error (degrees).
    pub orientation_deg: f64,
}

/// The eight corner weights of `p` in `bounds` (trilinear; `p` clamped onto the box first).
fn corner_weights(bounds: &Aabb, p: &Point3<f64>) -> [f64; 8] {
    let q = bounds.clamp(p);
    let w = bounds.widths();
    let u: [f64; 3] = [0, 1, 2].map(|k| {
        if w[k] > 0.0 {
            (q[k] - bounds.min[k]) / w[k]
        } else {
            0.5
        }
    });
    let mut out = [1.0; 8];
    for (i, o) in out.iter_mut().enumerate() {
        for (k, uk) in u.iter().enumerate() {
            *o *= if i >> k & 1 == 1 { *uk } else { 1.0 - uk };
        }
    }
    out
}

fn dot(a: &[f64; 8], b: &[f64; 8]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The `q`-quantile (0..=1) of finite values, by linear interpolation between order statistics.
fn quantile(mut v: Vec<f64>, q: f64) -> Option<f64> {
    v.retain(|x| x.is_finite());
    v.sort_by(f64::total_cmp);
    let last = v.len().checked_sub(1)?;
    let pos = q.clamp(0.0, 1.0) * last as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let u = pos - lo as f64;
    Some(v.get(lo)? * (1.0 - u) + v.get(hi)? * u)
}

/// One output's corner values: the least-squares scale, floored, times the ratio's quantile.
fn fit_corners(weights: &[[f64; 8]], values: &[f64], coverage: f64) -> Result<[f64; 8]> {
    let mut ata = SMatrix::<f64, 8, 8>::zeros();
    let mut atb = SVector::<f64, 8>::zeros();
    let mut sum = 0.0;
    for (w, &v) in weights.iter().zip(values) {
        let wv = SVector::<f64, 8>::from_row_slice(w);
        ata += wv * wv.transpose();
        atb += wv * v;
        sum += v;
    }
    let mean = sum / values.len().max(1) as f64;
    // A little ridge towards the mean keeps corners the data do not reach near the mean.
    let ridge = 1e-3 * ata.trace() / 8.0;
    for i in 0..8 {
        ata[(i, i)] += ridge;
        atb[i] += ridge * mean;
    }
    let solved = ata
        .cholesky()
        .ok_or(Error::Singular {
            what: "the expected-error scale",
        })?
        .solve(&atb);
    let floor = FLOOR * mean;
    let corners: [f64; 8] = std::array::from_fn(|i| solved[i].max(floor));
    let ratios: Vec<f64> = weights
        .iter()
        .zip(values)
        .map(|(w, v)| v / dot(w, &corners))
        .collect();
    let scale = quantile(ratios, coverage).unwrap_or(f64::NAN);
    let out = corners.map(|c| c * scale);
    if out.iter().all(|c| c.is_finite() && *c > 0.0) {
        Ok(out)
    } else {
        Err(Error::InvalidModel {
            reason: format!("expected-error corners {out:?} are not finite and positive"),
        })
    }
}

impl ExpectedErrorModel {
    /// Fits the bound at `coverage` to residual magnitudes at measured positions: `position_mm[i]`
    /// and `orientation_deg[i]` at `positions[i]` (non-finite entries are skipped).
    pub fn fit(
        bounds: &Aabb,
        positions: &[Point3<f64>],
        position_mm: &[f64],
        orientation_deg: &[f64],
        coverage: f64,
    ) -> Result<ExpectedErrorModel> {
        if positions.len() != position_mm.len() || positions.len() != orientation_deg.len() {
            return Err(Error::LengthMismatch {
                what: "expected-error residuals",
                left: positions.len(),
                right: position_mm.len().min(orientation_deg.len()),
            });
        }
        if !(coverage > 0.0 && coverage < 1.0) {
            return Err(Error::BadOption {
                what: "expected-error coverage (must lie in (0, 1))",
                value: coverage,
            });
        }
        if !bounds.is_valid() {
            return Err(Error::InvalidModel {
                reason: format!("expected-error box {bounds:?} is not valid"),
            });
        }
        let (mut weights, mut pos, mut rot) = (Vec::new(), Vec::new(), Vec::new());
        for ((p, &e), &r) in positions.iter().zip(position_mm).zip(orientation_deg) {
            if p.iter().all(|x| x.is_finite()) && e.is_finite() && r.is_finite() {
                weights.push(corner_weights(bounds, p));
                pos.push(e.abs());
                rot.push(r.abs());
            }
        }
        if weights.len() < MIN_RESIDUALS {
            return Err(Error::TooFewSamples {
                what: "the expected error",
                need: MIN_RESIDUALS,
                got: weights.len(),
            });
        }
        Ok(ExpectedErrorModel {
            coverage,
            bounds: *bounds,
            position_mm: fit_corners(&weights, &pos, coverage)?,
            orientation_deg: fit_corners(&weights, &rot, coverage)?,
            leverage: None,
        })
    }

    /// [`ExpectedErrorModel::fit`] with the model's leverage (module docs): each residual, at
    /// `positions[i]` with sensor axis `axes[i]`, divided by `√(1 + h)` there, and the leverage
    /// kept for [`ExpectedErrorModel::eval_pose`]. `None` is [`ExpectedErrorModel::fit`].
    pub fn fit_with_leverage(
        bounds: &Aabb,
        positions: &[Point3<f64>],
        axes: &[Vector3<f64>],
        position_mm: &[f64],
        orientation_deg: &[f64],
        coverage: f64,
        leverage: Option<Leverage>,
    ) -> Result<ExpectedErrorModel> {
        let Some(leverage) = leverage else {
            return Self::fit(bounds, positions, position_mm, orientation_deg, coverage);
        };
        if axes.len() != positions.len() {
            return Err(Error::LengthMismatch {
                what: "expected-error axes",
                left: positions.len(),
                right: axes.len(),
            });
        }
        let inflation: Vec<f64> = positions
            .iter()
            .zip(axes)
            .map(|(p, a)| (1.0 + leverage.at(p, a)).sqrt())
            .collect();
        let scaled =
            |v: &[f64]| -> Vec<f64> { v.iter().zip(&inflation).map(|(x, f)| x / f).collect() };
        let mut out = Self::fit(
            bounds,
            positions,
            &scaled(position_mm),
            &scaled(orientation_deg),
            coverage,
        )?;
        out.leverage = Some(leverage);
        Ok(out)
    }

    /// The bound at the measured position `p` (clamped onto the box). No allocation.
    pub fn eval(&self, p: &Point3<f64>) -> ExpectedError {
        let w = corner_weights(&self.bounds, p);
        ExpectedError {
            position_mm: dot(&w, &self.position_mm),
            orientation_deg: dot(&w, &self.orientation_deg),
        }
    }

    /// [`ExpectedErrorModel::eval`] at `[x, y, z]` (mm), as log records hold positions.
    pub fn eval_at(&self, p: [f64; 3]) -> ExpectedError {
        self.eval(&Point3::from(p))
    }

    /// The bound at the measured position `p` and sensor axis `a` (`R · ẑ`): [`Self::eval`]
    /// times `√(1 + h(p, a))` with the leverage, [`Self::eval`] without. No allocation.
    pub fn eval_pose(&self, p: &Point3<f64>, a: &Vector3<f64>) -> ExpectedError {
        let x = self.eval(p);
        match &self.leverage {
            Some(l) => {
                let f = (1.0 + l.at(p, a).max(0.0)).sqrt();
                ExpectedError {
                    position_mm: x.position_mm * f,
                    orientation_deg: x.orientation_deg * f,
                }
            }
            None => x,
        }
    }

    /// [`ExpectedErrorModel::eval_pose`] at `[x, y, z]` (mm) and the unit quaternion
    /// `[w, x, y, z]` of the measured rotation, as log records hold poses. No allocation.
    pub fn eval_pose_at(&self, t: [f64; 3], q: [f64; 4]) -> ExpectedError {
        let [w, i, j, k] = q;
        let r = UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, k));
        self.eval_pose(&Point3::from(t), &super::sensor_axis(&r))
    }

    /// Whether the model is usable: coverage in (0, 1), a valid box, finite positive corners.
    pub fn validate(&self) -> Result<()> {
        let corners_ok = self
            .position_mm
            .iter()
            .chain(&self.orientation_deg)
            .all(|c| c.is_finite() && *c > 0.0);
        if let Some(l) = &self.leverage {
            l.validate()?;
        }
        if self.coverage > 0.0 && self.coverage < 1.0 && self.bounds.is_valid() && corners_ok {
            Ok(())
        } else {
            Err(Error::InvalidModel {
                reason: format!(
                    "expected_error {self:?}: need coverage in (0, 1), a valid box and positive corners"
                ),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic uniform in [0, 1) (SplitMix64).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            (z ^ (z >> 31)) as f64 / 2f64.powi(64)
        }
        /// The magnitude of a 3-D Gaussian of standard deviation `s` per axis.
        fn maxwell(&mut self, s: f64) -> f64 {
            let mut g = || {
                let (u, v) = (self.next().max(1e-300), self.next());
                (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
            };
            s * (g().powi(2) + g().powi(2) + g().powi(2)).sqrt()
        }
    }

    const BOX: Aabb = Aabb {
        min: [-100.0, -100.0, -300.0],
        max: [100.0, 100.0, -100.0],
    };

    /// The noise scale grows towards x+ and z+: 0.1 mm at one corner, 0.4 mm at the other.
    fn sigma(p: &Point3<f64>) -> f64 {
        0.1 + 0.15 * (p.x + 100.0) / 200.0 + 0.15 * (p.z + 300.0) / 200.0
    }

    fn draw(rng: &mut Rng, n: usize) -> (Vec<Point3<f64>>, Vec<f64>, Vec<f64>) {
        let pts: Vec<Point3<f64>> = (0..n)
            .map(|_| {
                Point3::new(
                    -100.0 + 200.0 * rng.next(),
                    -100.0 + 200.0 * rng.next(),
                    -300.0 + 200.0 * rng.next(),
                )
            })
            .collect();
        let pos = pts.iter().map(|p| rng.maxwell(sigma(p))).collect();
        let rot = pts.iter().map(|p| rng.maxwell(0.2 * sigma(p))).collect();
        (pts, pos, rot)
    }

    fn covered(m: &ExpectedErrorModel, pts: &[Point3<f64>], pos: &[f64], rot: &[f64]) -> [f64; 2] {
        let n = pts.len() as f64;
        let (mut a, mut b) = (0.0, 0.0);
        for ((p, e), r) in pts.iter().zip(pos).zip(rot) {
            let x = m.eval(p);
            a += f64::from(u8::from(*e <= x.position_mm));
            b += f64::from(u8::from(*r <= x.orientation_deg));
        }
        [a / n, b / n]
    }

    #[test]
    fn the_bound_covers_fresh_draws_at_its_coverage_everywhere() {
        let mut rng = Rng(7);
        let (pts, pos, rot) = draw(&mut rng, 4000);
        let m = ExpectedErrorModel::fit(&BOX, &pts, &pos, &rot, DEFAULT_COVERAGE).unwrap();
        m.validate().unwrap();
        let (fp, fpos, frot) = draw(&mut rng, 20_000);
        let [cp, cr] = covered(&m, &fp, &fpos, &frot);
        assert!((cp - 0.95).abs() < 0.01, "position coverage {cp}");
        assert!((cr - 0.95).abs() < 0.01, "orientation coverage {cr}");
        // It follows the scale: the true 95 % point of a Maxwell magnitude is 2.796 σ.
        for p in [
            Point3::new(-90.0, 0.0, -290.0),
            Point3::new(90.0, 0.0, -110.0),
        ] {
            let want = 2.796 * sigma(&p);
            let got = m.eval(&p).position_mm;
            assert!((got / want - 1.0).abs() < 0.15, "{p}: {got} vs {want}");
        }
        // And per octant, not only overall.
        for octant in 0..8usize {
            let inside = |p: &Point3<f64>| {
                (0..3).all(|k| (p[k] >= [0.0, 0.0, -200.0][k]) == (octant >> k & 1 == 1))
            };
            let (mut n, mut hit) = (0usize, 0usize);
            for (p, e) in fp.iter().zip(&fpos).filter(|(p, _)| inside(p)) {
                n += 1;
                hit += usize::from(*e <= m.eval(p).position_mm);
            }
            let c = hit as f64 / n as f64;
            assert!((0.92..=0.98).contains(&c), "octant {octant}: {c} of {n}");
        }
    }

    #[test]
    fn a_constant_scale_gives_a_constant_bound_and_outside_is_clamped() {
        let mut rng = Rng(11);
        let pts: Vec<Point3<f64>> = (0..2000)
            .map(|_| Point3::new(200.0 * rng.next() - 100.0, 0.0, -200.0))
            .collect();
        let pos: Vec<f64> = pts.iter().map(|_| rng.maxwell(0.2)).collect();
        let m = ExpectedErrorModel::fit(&BOX, &pts, &pos, &pos, 0.9).unwrap();
        let inside = m.eval(&Point3::new(100.0, 0.0, -200.0));
        let outside = m.eval(&Point3::new(500.0, 0.0, -200.0));
        assert_eq!(inside, outside);
        let nan = m.eval(&Point3::new(f64::NAN, 0.0, -200.0));
        assert!(nan.position_mm.is_finite() && nan.position_mm > 0.0);
        // 90 % point of a Maxwell magnitude: 2.500 σ.
        assert!((inside.position_mm / 0.5 - 1.0).abs() < 0.1, "{inside:?}");
    }

    #[test]
    fn refuses_too_few_or_mismatched_residuals_and_bad_coverage() {
        let p = vec![Point3::new(0.0, 0.0, -200.0); 10];
        let v = vec![0.1; 10];
        assert!(matches!(
            ExpectedErrorModel::fit(&BOX, &p, &v, &v, 0.95),
            Err(Error::TooFewSamples { got: 10, .. })
        ));
        assert!(matches!(
            ExpectedErrorModel::fit(&BOX, &p, &v[..3], &v, 0.95),
            Err(Error::LengthMismatch { .. })
        ));
        assert!(matches!(
            ExpectedErrorModel::fit(&BOX, &p, &v, &v, 1.0),
            Err(Error::BadOption { .. })
        ));
        let mut rng = Rng(3);
        let (pts, pos, rot) = draw(&mut rng, 100);
        let mut m = ExpectedErrorModel::fit(&BOX, &pts, &pos, &rot, 0.95).unwrap();
        m.position_mm[3] = -1.0;
        assert!(m.validate().is_err());
    }
}
