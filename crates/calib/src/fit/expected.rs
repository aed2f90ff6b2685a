//! Step 7 (beyond the paper): the expected error of the calibration file, fitted on the chosen
//! model's held-out residuals ([`super::steps::bound_residuals`]: the cross-validation's folds,
//! with shorter blocks where the samples are a robot grid) over the model's box
//! ([`emcal_math::field::expected`]), with an orientation-aware model's leverage
//! ([`emcal_math::field::Leverage`]: the bound widens by `√(1 + h)` where the fit is less sure).

use emcal_math::field::expected::DEFAULT_COVERAGE;
use emcal_math::field::{ErrorField as _, ErrorSample, ExpectedErrorModel, residual_after};
use nalgebra::{Point3, Vector3};

use super::steps::ChosenModel;

/// The 95 % bound of the remaining error, or `None` (with a warning) when it cannot be fitted
/// (too few held-out residuals): the calibration is then written without it.
pub(super) fn model(samples: &[ErrorSample], chosen: &ChosenModel) -> Option<ExpectedErrorModel> {
    let positions: Vec<Point3<f64>> = samples.iter().map(|s| s.p).collect();
    let axes: Vec<Vector3<f64>> = samples.iter().map(|s| s.a).collect();
    let (pos, rot) = &chosen.held_out;
    if tracing::enabled!(tracing::Level::DEBUG) {
        log_sources(samples, chosen);
    }
    match ExpectedErrorModel::fit_with_leverage(
        chosen.model.bounds(),
        &positions,
        &axes,
        pos,
        rot,
        DEFAULT_COVERAGE,
        chosen.leverage.clone(),
    ) {
        Ok(m) => Some(m),
        Err(e) => {
            tracing::warn!("no expected error in the calibration: {e}");
            None
        }
    }
}

/// The 95th percentile of the finite values (NaN when there are none).
fn p95(v: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = v.filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n => v[(0.95 * (n - 1) as f64).round() as usize],
    }
}

/// What the bound is made of, for diagnosing its coverage (`RUST_LOG=emcal_calib=debug`,
/// docs/expected-error.md): the 95th percentiles of the held-out residuals, of the chosen model's
/// in-sample residuals, and of the held-out ones of the samples in the box's outer tenth (on some
/// axis within 10 % of the half-width of a face) and inside it.
fn log_sources(samples: &[ErrorSample], chosen: &ChosenModel) {
    let (pos, rot) = &chosen.held_out;
    let b = chosen.model.bounds();
    let outer: Vec<bool> = samples
        .iter()
        .map(|s| {
            (0..3).any(|k| {
                let half = 0.5 * (b.max[k] - b.min[k]);
                let centre = 0.5 * (b.max[k] + b.min[k]);
                half > 0.0 && (s.p[k] - centre).abs() > 0.9 * half
            })
        })
        .collect();
    let in_sample: Vec<(f64, f64)> = samples
        .iter()
        .map(|s| residual_after(s, &chosen.model.eval_unbounded_axis(&s.p, &s.a)))
        .collect();
    let part = |v: &[f64], want: bool| {
        p95(v
            .iter()
            .zip(&outer)
            .filter(move |(_, o)| **o == want)
            .map(|(x, _)| *x))
    };
    tracing::debug!(
        samples = samples.len(),
        outer = outer.iter().filter(|o| **o).count(),
        held_out_p95_mm = p95(pos.iter().copied()),
        held_out_p95_deg = p95(rot.iter().copied()),
        in_sample_p95_mm = p95(in_sample.iter().map(|r| r.0)),
        in_sample_p95_deg = p95(in_sample.iter().map(|r| r.1)),
        held_out_outer_p95_mm = part(pos, true),
        held_out_inner_p95_mm = part(pos, false),
        held_out_outer_p95_deg = part(rot, true),
        held_out_inner_p95_deg = part(rot, false),
        "expected error: where its residuals come from"
    );
}
