//! Cross-validation of orientation-aware candidates (`bernstein:N+axis:M` beside the position-only
//! ones in `--model auto`).
//!
//! [`super::cross_validate_with`] scores a [`ModelSpec::BernsteinAxis`] candidate here, on the
//! same time-block folds and by the same held-out residual ([`residual_after`]) as every other
//! candidate, so the selection rule of [`super::cv`] (the fewest parameters within 1 % of the best
//! combined score) decides between them: an axis model has more parameters than the position-only
//! model of its degree, so data without orientation dependence keep a position-only model.
//!
//! As for the Bernstein candidates, the weighted moments of each fold are accumulated once, in the
//! same pass as theirs (`moments.rs`: with the axis terms of every axis candidate), and the
//! training system of fold `f` is `total − fold f`, so `k` folds cost one pass over the data and
//! `k` factorisations. Held-out samples are evaluated with
//! [`AxisBernsteinModel::eval_unbounded`] on the box of all samples (a held-out axis may lie
//! outside a fold's cone, as a held-out position may lie outside a KD-tree fold's cells).

use std::ops::Range;

use super::axis::{AxisBernsteinModel, AxisCone, AxisModelSpec};
use super::cv::{FoldMoments, Scored, block_sums, score_folds};
use super::{Aabb, ErrorSample, FitOptions, ModelSpec};
use crate::{Error, Result};

/// The narrowest cone of fitted axes (half-angle, degrees) for which `auto` tries axis models: the
/// axis terms `a_k g_k(p)` are told apart from `f(p)` only through the variation of `a`, which is
/// of order `sin θ`; below this it is within the ridge's reach and the fit says nothing.
pub const MIN_AXIS_SPREAD_DEG: f64 = 10.0;

/// The smoothness weights tried for an orientation-aware model (`FitOptions::smoothing` units):
/// those of [`super::SMOOTHING_CANDIDATES`] without 0. Unpenalised, the axis terms are held only
/// by what the sweep's axes vary at each position, and the fit extrapolates wildly to the
/// (position, axis) pairs a validation path visits and the sweep did not: against the simulator's
/// truth `bernstein:3+axis:2` validates at 2.2 to 4.1 mm unpenalised, 0.14 to 0.15 mm at 0.03
/// (orientation seeds 5 and 7, `examples/orientation_sources.rs` of emcal-calib), while the
/// held-out blocks of a cross-validation lie on the sweep's own path and do not show it.
pub const AXIS_SMOOTHING_CANDIDATES: [f64; 3] = [0.03, 0.3, 3.0];

/// The orientation-aware candidates of `auto`: `bernstein:3+axis:1`, `bernstein:4+axis:2`,
/// `bernstein:6+axis:2`, when the samples' axes spread over at least [`MIN_AXIS_SPREAD_DEG`];
/// none otherwise.
pub fn axis_candidates(samples: &[ErrorSample]) -> Vec<ModelSpec> {
    let wide = AxisCone::from_axes(samples.iter().map(|s| &s.a))
        .is_some_and(|c| c.max_angle_deg >= MIN_AXIS_SPREAD_DEG);
    if !wide {
        return Vec::new();
    }
    [(3, 1), (4, 2), (6, 2)]
        .into_iter()
        .map(|(degree, axis_degree)| ModelSpec::BernsteinAxis {
            degree,
            axis_degree,
        })
        .collect()
}

/// The held-out residuals of one orientation-aware candidate over `folds`, per block, and its
/// parameter count (module docs); each fold's training system from the moments (`moments`,
/// accumulated with the axis terms of `spec`): `total − fold`.
pub(crate) fn score_axis(
    spec: AxisModelSpec,
    moments: &FoldMoments,
    samples: &[ErrorSample],
    folds: &[Vec<Range<usize>>],
    bbox: &Aabb,
    options: &FitOptions,
) -> Result<Scored> {
    spec.validate()?;
    if let Some(i) = samples.iter().position(|s| !super::axis::is_axis_sample(s)) {
        return Err(Error::NonFiniteSample { index: i });
    }
    let cone = AxisCone::from_axes(samples.iter().map(|s| &s.a)).ok_or(Error::TooFewSamples {
        what: "axis model",
        need: 1,
        got: 0,
    })?;
    let (blocks, _) = score_folds(folds, |f, fold| {
        let coef = moments
            .training(f)?
            .axis_normal_equations(spec)?
            .solve(options)?;
        let model = AxisBernsteinModel::from_parts(spec, *bbox, cone, coef)?;
        Ok((
            (),
            block_sums(samples, fold, |s| model.eval_unbounded(&s.p, &s.a)),
        ))
    })?;
    Ok(Scored {
        blocks,
        parameters: spec.parameter_count(),
    })
}
