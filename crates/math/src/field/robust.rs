//! Robust fits of any model kind by iteratively reweighted least squares (issue 8): a few rounds of
//! fit → residuals → weights, over [`fit_model`], so every model that honours
//! [`ErrorSample::w`] gets it without code of its own.
//!
//! Each sample's residual after correction (position mm, orientation degrees,
//! [`residual_after`]) is standardised by its scale, `1.4826 · median` of that residual over the
//! samples (the MAD of a residual magnitude about zero), and the two are combined as
//! `d = √((d_pos² + d_ori²) / 2)`. A [`Loss`] turns `d` into a factor that multiplies the sample's
//! own weight (its truth's inverse variance) in the next round.

use rayon::prelude::*;

use super::{
    ErrorField as _, ErrorSample, FitOptions, Model, ModelSpec, fit_model, residual_after,
};
use crate::{Error, Result};

/// The robust loss of the reweighting.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Loss {
    /// Huber: weight `1` for `d ≤ k`, `k / d` beyond.
    Huber,
    /// Cauchy: weight `1 / (1 + (d / k)²)`.
    Cauchy,
}

/// Options of [`fit_robust`] / [`robust_samples`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobustOptions {
    /// The loss. Huber.
    pub loss: Loss,
    /// Its threshold in units of the standardised residual `d`. 3.
    pub k: f64,
    /// Reweighting rounds after the first fit. 3.
    pub rounds: usize,
}

impl Default for RobustOptions {
    fn default() -> Self {
        RobustOptions {
            loss: Loss::Huber,
            k: 3.0,
            rounds: 3,
        }
    }
}

impl RobustOptions {
    /// The factor of a standardised residual `d`.
    pub fn factor(&self, d: f64) -> f64 {
        if !d.is_finite() {
            return 0.0;
        }
        match self.loss {
            Loss::Huber if d <= self.k => 1.0,
            Loss::Huber => self.k / d,
            Loss::Cauchy => 1.0 / (1.0 + (d / self.k).powi(2)),
        }
    }

    fn validate(&self) -> Result<()> {
        if !(self.k.is_finite() && self.k > 0.0) {
            return Err(Error::BadOption {
                what: "robust k",
                value: self.k,
            });
        }
        Ok(())
    }
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let k = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(k, f64::total_cmp);
    *m
}

/// The robust factors of `samples` under `model` (one per sample, in `(0, 1]`).
pub fn robust_factors(model: &Model, samples: &[ErrorSample], robust: &RobustOptions) -> Vec<f64> {
    // Every sample at once (rayon; in order, so the same numbers on any number of threads).
    let res: Vec<(f64, f64)> = samples
        .par_iter()
        .map(|s| residual_after(s, &model.eval_clamped(&s.p)))
        .collect();
    let (mut pos, mut ori): (Vec<f64>, Vec<f64>) = res.iter().copied().unzip();
    let sp = (1.4826 * median(&mut pos)).max(1e-9);
    let so = (1.4826 * median(&mut ori)).max(1e-12);
    res.iter()
        .map(|&(p, o)| {
            let d = (((p / sp).powi(2) + (o / so).powi(2)) / 2.0).sqrt();
            robust.factor(d).max(1e-6)
        })
        .collect()
}

/// `samples` with each weight multiplied by its robust factor after `robust.rounds` rounds of
/// reweighting from an ordinary fit of `spec` (each round refits on the original weights times
/// the latest factors). The weights are renormalised to mean 1.
pub fn robust_samples(
    spec: &ModelSpec,
    samples: &[ErrorSample],
    options: &FitOptions,
    robust: &RobustOptions,
) -> Result<Vec<ErrorSample>> {
    robust.validate()?;
    let mut current = samples.to_vec();
    for _ in 0..robust.rounds {
        let model = fit_model(spec, &current, options)?;
        let factors = robust_factors(&model, samples, robust);
        current = samples
            .iter()
            .zip(&factors)
            .map(|(s, f)| s.with_weight(s.w * f))
            .collect();
        let mean = current.iter().map(|s| s.w).sum::<f64>() / current.len().max(1) as f64;
        if mean > 0.0 && mean.is_finite() {
            for s in &mut current {
                s.w /= mean;
            }
        }
    }
    Ok(current)
}

/// A robust fit of `spec`: [`fit_model`] on [`robust_samples`].
pub fn fit_robust(
    spec: &ModelSpec,
    samples: &[ErrorSample],
    options: &FitOptions,
    robust: &RobustOptions,
) -> Result<Model> {
    fit_model(
        spec,
        &robust_samples(spec, samples, options, robust)?,
        options,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::test_fields::{samples, smooth};
    use nalgebra::Vector3;

    fn mean_error(m: &Model, s: &[ErrorSample]) -> f64 {
        s.iter()
            .map(|s| {
                let (e, t) = (m.eval(&s.p).unwrap_or([0.0; 6]), smooth(&s.p));
                Vector3::new(e[0] - t[0], e[1] - t[1], e[2] - t[2]).norm()
            })
            .sum::<f64>()
            / s.len() as f64
    }

    #[test]
    fn gross_outliers_lose_their_pull_in_every_model_kind() {
        let clean = samples(2000, 5, 0.05, smooth);
        // 3 % of the frames 5 mm off (a bad truth), at full weight.
        let bad: Vec<ErrorSample> = clean
            .iter()
            .enumerate()
            .map(|(i, s)| {
                if i % 33 == 0 {
                    ErrorSample::new(s.p, s.e + Vector3::new(0.0, 5.0, 0.0), s.r)
                } else {
                    *s
                }
            })
            .collect();
        let opts = FitOptions::default();
        for loss in [Loss::Huber, Loss::Cauchy] {
            let robust = RobustOptions {
                loss,
                ..RobustOptions::default()
            };
            for spec in ["bernstein:3", "kdtree"] {
                let spec: ModelSpec = spec.parse().unwrap();
                let plain = mean_error(&fit_model(&spec, &bad, &opts).unwrap(), &clean);
                let rob = mean_error(&fit_robust(&spec, &bad, &opts, &robust).unwrap(), &clean);
                let ideal = mean_error(&fit_model(&spec, &clean, &opts).unwrap(), &clean);
                assert!(
                    rob < 0.5 * plain && rob < ideal + 0.5 * (plain - ideal),
                    "{loss:?} {spec}: robust {rob}, plain {plain}, clean {ideal}"
                );
            }
        }
        // The outliers end with small weights, the rest near 1.
        let spec: ModelSpec = "bernstein:3".parse().unwrap();
        let w = robust_samples(&spec, &bad, &opts, &RobustOptions::default()).unwrap();
        let outlier = w.iter().step_by(33).map(|s| s.w).fold(0.0, f64::max);
        assert!(outlier < 0.2, "largest outlier weight {outlier}");
    }

    #[test]
    fn clean_data_keep_nearly_equal_weights() {
        let clean = samples(1000, 6, 0.05, smooth);
        let spec: ModelSpec = "bernstein:3".parse().unwrap();
        let w = robust_samples(
            &spec,
            &clean,
            &FitOptions::default(),
            &RobustOptions::default(),
        )
        .unwrap();
        let below = w.iter().filter(|s| s.w < 0.9).count();
        assert!(below < 20, "{below} of 1000 clean samples down-weighted");
        let bad = RobustOptions {
            k: 0.0,
            ..RobustOptions::default()
        };
        assert!(robust_samples(&spec, &clean, &FitOptions::default(), &bad).is_err());
    }
}
