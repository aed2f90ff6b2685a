//! Model selection between position-only and orientation-aware candidates (`--model auto`).
//!
//! The position-only candidates are scored by [`cross_validate_with`] exactly as before; the
//! orientation-aware ones ([`AxisModelSpec`]) on the same folds ([`fold_blocks`]) by the same
//! held-out residual ([`residual_after`]), each fitted per fold on the other folds' samples and
//! evaluated with [`AxisBernsteinModel::eval_unbounded`] (a held-out sample may lie outside a
//! fold's box or cone, as with the KD-tree's scoring). The choice among all of them follows the
//! rule of [`super::cv`]: the fewest parameters within 1 % of the best combined score, so data
//! without orientation dependence keep a position-only model.

use std::fmt;

use serde::Serialize;

use super::axis::{AxisBernsteinModel, AxisModelSpec, AxisSample};
use super::cv::{choose_index, fold_membership};
use super::{
    CvReport, ErrorSample, FitOptions, ModelSpec, cross_validate_with, fold_blocks, residual_after,
};
use crate::Result;

/// A candidate of either kind.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Candidate {
    /// A position-only model.
    Position(ModelSpec),
    /// An orientation-aware model.
    Axis(AxisModelSpec),
}

impl fmt::Display for Candidate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Candidate::Position(s) => s.fmt(f),
            Candidate::Axis(s) => s.fmt(f),
        }
    }
}

impl Serialize for Candidate {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// One candidate's held-out scores.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct AxisCvScore {
    /// The candidate.
    pub spec: Candidate,
    /// Mean held-out position error magnitude after correction (mm).
    pub position_mm: f64,
    /// Mean held-out orientation error magnitude after correction (degrees).
    pub orientation_deg: f64,
    /// Fitted parameters per output.
    pub parameters: usize,
}

/// The result of [`cross_validate_with_axes`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AxisCvReport {
    /// The position-only cross-validation, as [`cross_validate_with`] reports it.
    pub position: CvReport,
    /// Every candidate that could be fitted: the position-only ones first, then the
    /// orientation-aware ones in the order given.
    pub scores: Vec<AxisCvScore>,
    /// The chosen candidate.
    pub best: Candidate,
}

impl AxisCvReport {
    /// The score of the chosen candidate.
    pub fn best_score(&self) -> Option<&AxisCvScore> {
        self.scores.iter().find(|s| s.spec == self.best)
    }
}

/// Scores position-only candidates `position` and orientation-aware candidates `axis` on the same
/// `folds` time-block folds of `samples` (in time order) and chooses one (module docs).
/// Orientation-aware candidates whose fit fails are left out; errors of the position-only
/// cross-validation are returned.
pub fn cross_validate_with_axes(
    samples: &[AxisSample],
    position: &[ModelSpec],
    axis: &[AxisModelSpec],
    folds: usize,
    options: &FitOptions,
) -> Result<AxisCvReport> {
    let plain: Vec<ErrorSample> = samples.iter().map(|s| s.sample).collect();
    let report = cross_validate_with(&plain, position, folds, options)?;
    let ranges = fold_blocks(samples.len(), folds);
    let n = samples.len() as f64;
    let mut scores: Vec<AxisCvScore> = report
        .scores
        .iter()
        .map(|s| AxisCvScore {
            spec: Candidate::Position(s.spec),
            position_mm: s.position_mm,
            orientation_deg: s.orientation_deg,
            parameters: s.parameters,
        })
        .collect();
    for spec in axis {
        if let Ok((p, o)) = score_axis(*spec, samples, &ranges, options) {
            scores.push(AxisCvScore {
                spec: Candidate::Axis(*spec),
                position_mm: p / n,
                orientation_deg: o / n,
                parameters: spec.parameter_count(),
            });
        }
    }
    let triples: Vec<(f64, f64, usize)> = scores
        .iter()
        .map(|s| (s.position_mm, s.orientation_deg, s.parameters))
        .collect();
    let best = choose_index(&triples)
        .and_then(|i| scores.get(i))
        .map_or(Candidate::Position(report.best), |s| s.spec);
    Ok(AxisCvReport {
        position: report,
        scores,
        best,
    })
}

/// Sums of held-out residuals (position mm, orientation deg) of one orientation-aware candidate.
fn score_axis(
    spec: AxisModelSpec,
    samples: &[AxisSample],
    folds: &[Vec<std::ops::Range<usize>>],
    options: &FitOptions,
) -> Result<(f64, f64)> {
    let in_fold = fold_membership(samples.len(), folds);
    let (mut sp, mut so) = (0.0, 0.0);
    for f in 0..folds.len() {
        let train: Vec<AxisSample> = samples
            .iter()
            .zip(&in_fold)
            .filter(|&(_, &g)| g != f)
            .map(|(s, _)| *s)
            .collect();
        let model = AxisBernsteinModel::fit(spec, &train, options)?;
        for (s, _) in samples.iter().zip(&in_fold).filter(|&(_, &g)| g == f) {
            let (p, o) = residual_after(&s.sample, &model.eval_unbounded(&s.sample.p, &s.axis));
            sp += p;
            so += o;
        }
    }
    Ok((sp, so))
}
