//! The leverage of an orientation-aware model at a pose: how much of a prediction's variance comes
//! from the fit, relative to one sample's noise.
//!
//! A linear least-squares fit `c = G⁻¹ Aᵀ W y` with `G = AᵀWA` plus its smoothness penalty and
//! ridge (the fit's own regularised normal matrix, [`super::axis`]) predicts at a pose `x` with
//! design row `φ(x)` the value `φ(x)ᵀ c`, whose variance is `σ² · φ(x)ᵀ G⁻¹ φ(x)` for samples of
//! noise `σ²/w`. Relative to a frame of the mean weight `w̄`, the leverage is
//! `h(x) = w̄ · φ(x)ᵀ G⁻¹ φ(x)`, and the error of the correction at `x` has variance
//! `σ² (1 + h(x))`: near the calibration's samples `h` is small (the fit averages many), at a
//! position and axis the calibration path did not combine it grows. [`Leverage`] stores the
//! Cholesky factor `L` of `G / w̄` (lower triangle, packed by rows) so that `h(x) = |L⁻¹ φ(x)|²`,
//! one forward substitution: about `m²/2` products for `m` coefficients, no allocation.
//!
//! Only orientation-aware models (`bernstein:N+axis:M`) carry one in the calibration
//! ([`super::ExpectedErrorModel`]): a position-only model's design is the box the calibration
//! sweeps, and a degree-7 model's factor would be 131 000 numbers.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::axis::design_row;
use super::bernstein::{MAX_BASIS, fit_box};
use super::moments::{AxisReach, BernsteinMoments};
use super::{Aabb, AxisModelSpec, ErrorSample, FitOptions};
use crate::{Error, Result};

/// The most coefficients of any `bernstein:N+axis:M` (`N = 8`, `M = 4`): `9³ + 3·5³`.
const MAX_PARAMETERS: usize = MAX_BASIS * MAX_BASIS * MAX_BASIS + 3 * 125;

/// The leverage `h(x)` of a fitted orientation-aware model (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "LeverageFile", into = "LeverageFile")]
pub struct Leverage {
    spec: AxisModelSpec,
    bounds: Aabb,
    /// `L` of `G / w̄`, row `i` holding `L[i][0..=i]`, rows concatenated.
    factor: Vec<f64>,
}

/// The calibration file's form of a [`Leverage`].
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LeverageFile {
    /// The model whose design it is (`bernstein:N+axis:M`).
    model: AxisModelSpec,
    /// The model's box (mm).
    #[serde(rename = "box")]
    bounds: Aabb,
    /// The packed lower Cholesky factor.
    factor: Vec<f64>,
}

/// `Σ a_i b_i` over the shorter length in eight independent partial sums (so the forward
/// substitution is not bound by one chain of dependent additions), summed pairwise at the end.
/// Deterministic: the same inputs give the same bits on every call.
fn dot_lanes(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let quads = [
        acc[0] + acc[4],
        acc[1] + acc[5],
        acc[2] + acc[6],
        acc[3] + acc[7],
    ];
    (quads[0] + quads[2]) + (quads[1] + quads[3]) + tail
}

impl TryFrom<LeverageFile> for Leverage {
    type Error = Error;

    fn try_from(f: LeverageFile) -> Result<Self> {
        let l = Leverage {
            spec: f.model,
            bounds: f.bounds,
            factor: f.factor,
        };
        l.validate()?;
        Ok(l)
    }
}

impl From<Leverage> for LeverageFile {
    fn from(l: Leverage) -> Self {
        LeverageFile {
            model: l.spec,
            bounds: l.bounds,
            factor: l.factor,
        }
    }
}

impl Leverage {
    /// The leverage of `spec` fitted to `samples` with `options`: the same box, normal equations,
    /// penalty and ridge as [`super::AxisBernsteinModel::fit`].
    pub fn of_fit(
        spec: AxisModelSpec,
        samples: &[ErrorSample],
        options: &FitOptions,
    ) -> Result<Leverage> {
        spec.validate()?;
        let bounds = fit_box(samples)?;
        let llt = BernsteinMoments::accumulate_with_axes(
            spec.degree,
            Some(AxisReach::of(spec)),
            &bounds,
            samples,
        )?
        .axis_normal_equations(spec)?
        .regularised(options)?;
        let mean_w = samples.iter().map(|s| s.w).sum::<f64>() / samples.len().max(1) as f64;
        if !(mean_w > 0.0 && mean_w.is_finite()) {
            return Err(Error::BadOption {
                what: "the samples' mean weight",
                value: mean_w,
            });
        }
        let l = llt.L();
        let scale = mean_w.sqrt().recip();
        let m = spec.parameter_count();
        let factor = (0..m)
            .flat_map(|i| (0..=i).map(move |j| (i, j)))
            .map(|(i, j)| l[(i, j)] * scale)
            .collect();
        let out = Leverage {
            spec,
            bounds,
            factor,
        };
        out.validate()?;
        Ok(out)
    }

    /// The model it is the leverage of.
    pub fn spec(&self) -> AxisModelSpec {
        self.spec
    }

    /// `h` at the measured position `p` (clamped onto the box) and sensor axis `a` (module docs).
    /// No allocation.
    pub fn at(&self, p: &Point3<f64>, a: &Vector3<f64>) -> f64 {
        let q = self.bounds.clamp(p);
        let mut z = [0.0; MAX_PARAMETERS];
        design_row(&self.spec, &self.bounds, &q, a).for_each(|i, v| {
            if let Some(zi) = z.get_mut(i) {
                *zi = v;
            }
        });
        let m = self.spec.parameter_count().min(MAX_PARAMETERS);
        let (mut h, mut start) = (0.0, 0);
        for i in 0..m {
            let Some(row) = self.factor.get(start..start + i + 1) else {
                return f64::NAN;
            };
            let s = dot_lanes(&row[..i], &z[..i]);
            let zi = (z[i] - s) / row[i];
            z[i] = zi;
            h += zi * zi;
            start += i + 1;
        }
        h
    }

    /// Whether it is usable: a valid spec and box, a factor of the spec's size with finite
    /// entries and a positive diagonal.
    pub fn validate(&self) -> Result<()> {
        self.spec.validate()?;
        let m = self.spec.parameter_count();
        let bad = |reason: String| Err(Error::InvalidModel { reason });
        if !self.bounds.is_valid() {
            return bad(format!("leverage box {:?} is not valid", self.bounds));
        }
        if self.factor.len() != m * (m + 1) / 2 {
            return bad(format!(
                "the leverage of {} needs {} factor entries, found {}",
                self.spec,
                m * (m + 1) / 2,
                self.factor.len()
            ));
        }
        let diagonal_ok = (0..m).all(|i| self.factor[i * (i + 1) / 2 + i] > 0.0);
        if !diagonal_ok || self.factor.iter().any(|v| !v.is_finite()) {
            return bad(format!(
                "the leverage factor of {} is not finite with a positive diagonal",
                self.spec
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::test_fields::{axis_samples, oriented};

    #[test]
    fn eight_lane_dot_equals_the_plain_sum() {
        for n in 0..40 {
            let a: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin() + 1.5).collect();
            let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.11).cos() - 0.2).collect();
            let plain: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            let lanes = dot_lanes(&a, &b);
            assert!(
                (lanes - plain).abs() <= 1e-12 * (1.0 + plain.abs()),
                "{n}: {lanes} {plain}"
            );
        }
        // The shorter length counts.
        assert_eq!(dot_lanes(&[1.0, 2.0, 3.0], &[4.0, 5.0]), 14.0);
    }

    #[test]
    fn the_mean_leverage_at_the_samples_is_the_effective_parameter_count_over_n() {
        // Without penalty or ridge, Σ w_i h_i / w̄ = trace of the hat matrix = m.
        let spec = AxisModelSpec {
            degree: 2,
            axis_degree: 1,
        };
        let samples = axis_samples(600, 3, 40.0, 0.05, oriented);
        let opts = FitOptions::default().with_smoothing(0.0).with_ridge(0.0);
        let l = Leverage::of_fit(spec, &samples, &opts).unwrap();
        let sum: f64 = samples.iter().map(|s| l.at(&s.p, &s.a)).sum();
        let m = spec.parameter_count() as f64;
        assert!((sum / m - 1.0).abs() < 1e-6, "{sum} vs {m}");
        // Smoothing lowers it; an axis the samples never point along raises it.
        let smooth = Leverage::of_fit(spec, &samples, &FitOptions::default()).unwrap();
        let s2: f64 = samples.iter().map(|s| smooth.at(&s.p, &s.a)).sum();
        assert!(s2 < sum, "{s2} vs {sum}");
        let p = samples[0].p;
        let away = -samples[0].a;
        assert!(smooth.at(&p, &away) > 2.0 * smooth.at(&p, &samples[0].a));
    }

    #[test]
    fn round_trips_and_refuses_a_bad_factor() {
        let spec = AxisModelSpec {
            degree: 2,
            axis_degree: 0,
        };
        let samples = axis_samples(300, 4, 40.0, 0.05, oriented);
        let l = Leverage::of_fit(spec, &samples, &FitOptions::default()).unwrap();
        let json = serde_json::to_string(&l).unwrap();
        let back: Leverage = serde_json::from_str(&json).unwrap();
        assert_eq!(back, l);
        let mut short = l.clone();
        short.factor.pop();
        assert!(short.validate().is_err());
        let mut negative = l;
        negative.factor[0] = -1.0;
        assert!(negative.validate().is_err());
        let text = json.replacen("\"factor\":[", "\"factor\":[-1.0,", 1);
        assert!(serde_json::from_str::<Leverage>(&text).is_err());
    }
}
