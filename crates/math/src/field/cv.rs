//! Model selection by cross-validation with contiguous time blocks as folds.
//!
//! Samples arrive in time order. They are cut into contiguous time blocks of about
//! [`BLOCK_SAMPLES`] samples (one second at the Aurora's 40 Hz), and block `b` belongs to fold
//! `b mod k` ([`fold_blocks`]): neighbouring (correlated) frames stay together on one side of a
//! fold, except at the block boundaries, while every fold's held-out blocks are spread over the
//! whole session. Each candidate is fitted on the other folds and scored on the held-out blocks by
//! the mean magnitude of the residual error after correction ([`super::residual_after`]): position
//! in mm and orientation in degrees.
//!
//! Why not `k` long blocks ([`fold_ranges`])? A calibration sweep visits one region of the volume
//! at a time, so holding out a fifth of the session leaves a hole the size of a fifth of the
//! volume in the training data, and the score measures extrapolation into that hole, which
//! punishes every flexible model. The validation frames of a later session fall where the whole
//! calibration session was, so the score that predicts them is the one with short held-out
//! blocks. (On simulated sweeps, five long blocks chose a KD-tree with 0.77 mm on the validation
//! session of a ripple field where Bernstein degree 3 reaches 0.64 mm; one-second blocks choose
//! degree 3; on the bump field they choose degree 6 instead of 5.)
//!
//! Bernstein candidates share work: the weighted moments of each fold are accumulated once, at the
//! largest Bernstein degree among the candidates (every lower degree is read from them by degree
//! elevation, `moments.rs`), and the training system of fold `f` is `total − fold f`, so all
//! degrees and `k` folds cost one pass over the data plus `k` Cholesky factorisations per degree;
//! [`choose_smoothing`]'s weights share the same pass. Polynomials are normalised over the box of all
//! samples, so held-out samples are always inside the normalisation range.
//!
//! # Weights
//! Training honours each sample's weight ([`ErrorSample::w`]: the truth's inverse variance, and
//! any robust factor); the scores are *unweighted* means of the held-out residual magnitudes, so
//! they read in the same units as a validation log's error.
//!
//! # Smoothing
//! [`choose_smoothing`] scores one Bernstein degree at each of a few smoothness weights
//! ([`SMOOTHING_CANDIDATES`], 0 included) on the same folds and keeps the best combined score,
//! the larger weight on a tie within [`SELECTION_TOLERANCE`].
//!
//! # Selection rule
//! With `P_i`, `O_i` the candidates' position and orientation scores and `P*`, `O*` their minima,
//! the combined score is `S_i = (P_i/P* + O_i/O*) / 2` (1 for a candidate that is best at both).
//! Among the candidates within [`SELECTION_TOLERANCE`] of the smallest `S`, the one with the fewest
//! fitted parameters wins (the simplest model that is as good as the best: it extrapolates least
//! wildly between samples); ties go to the smaller `S`.

use std::ops::Range;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::bernstein::fit_box;
use super::moments::{AxisReach, BernsteinMoments};
use super::{
    ErrorField, ErrorSample, FitOptions, KdTreeModel, KdTreeOptions, ModelSpec, residual_after,
};
use crate::{Error, Result};

/// Candidates whose combined score is within this fraction of the best count as equally good.
pub const SELECTION_TOLERANCE: f64 = 0.01;

/// The default number of folds.
pub const DEFAULT_FOLDS: usize = 5;

/// One candidate's held-out scores.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CvScore {
    /// The candidate.
    pub spec: ModelSpec,
    /// Mean held-out position error magnitude after correction (mm).
    pub position_mm: f64,
    /// Mean held-out orientation error magnitude after correction (degrees).
    pub orientation_deg: f64,
    /// Fitted parameters per output (mean over folds for KD-trees).
    pub parameters: usize,
}

/// The result of [`cross_validate`]: every candidate's score and the chosen one.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CvReport {
    /// Number of folds.
    pub folds: usize,
    /// Number of samples.
    pub samples: usize,
    /// Mean error magnitude before correction (mm).
    pub uncorrected_position_mm: f64,
    /// Mean orientation error magnitude before correction (degrees).
    pub uncorrected_orientation_deg: f64,
    /// Every candidate that could be fitted, in the order given.
    pub scores: Vec<CvScore>,
    /// The chosen candidate (module docs, "Selection rule").
    pub best: ModelSpec,
}

impl CvReport {
    /// The score of the chosen candidate.
    pub fn best_score(&self) -> Option<&CvScore> {
        self.scores.iter().find(|s| s.spec == self.best)
    }
}

/// The default candidates: Bernstein degrees 1 to 8 and four KD-tree leaf sizes.
pub fn default_candidates() -> Vec<ModelSpec> {
    let mut v: Vec<ModelSpec> = (1..=8)
        .map(|degree| ModelSpec::Bernstein { degree })
        .collect();
    for min_points in [16, 48, 128, 384] {
        v.push(ModelSpec::KdTree(
            KdTreeOptions::default().with_min_points(min_points),
        ));
    }
    v
}

/// Target length of one contiguous held-out block, in samples (module docs).
pub const BLOCK_SAMPLES: usize = 40;

/// The `k` single contiguous folds of `n` samples: `[f·n/k, (f+1)·n/k)` (not used for model
/// selection any more, see the module docs; [`fold_blocks`] is).
pub fn fold_ranges(n: usize, k: usize) -> Vec<Range<usize>> {
    (0..k).map(|f| f * n / k..(f + 1) * n / k).collect()
}

/// The `k` folds of `n` samples as the cross-validation uses them: `B = k·m` contiguous blocks
/// `[b·n/B, (b+1)·n/B)` with `m = max(1, n / (k·BLOCK_SAMPLES))`, block `b` in fold `b mod k`.
/// Every sample is in exactly one fold; each fold's blocks are in time order.
pub fn fold_blocks(n: usize, k: usize) -> Vec<Vec<Range<usize>>> {
    super::spacing::fold_blocks_of(n, k, BLOCK_SAMPLES)
}

/// [`cross_validate_with`] with default [`FitOptions`].
pub fn cross_validate(
    samples: &[ErrorSample],
    specs: &[ModelSpec],
    folds: usize,
) -> Result<CvReport> {
    cross_validate_with(samples, specs, folds, &FitOptions::default())
}

/// Scores every candidate by `folds`-fold cross-validation with contiguous folds over `samples`
/// (in time order) and chooses one (module docs). Candidates whose fit fails are left out of the
/// report; if none can be fitted, the first failure is returned.
pub fn cross_validate_with(
    samples: &[ErrorSample],
    specs: &[ModelSpec],
    folds: usize,
    options: &FitOptions,
) -> Result<CvReport> {
    only_report(cross_validate_each(
        samples,
        specs,
        folds,
        std::slice::from_ref(options),
    )?)
}

/// One body's error samples as each family of model is fitted to them. A 5DOF sample's rotation
/// about its axis is not observed; it is filled for the model the sample is fitted to
/// (`registration::five_dof::FillSpec::of`): position-only models are fitted to `position`,
/// orientation-aware ones to `axis`. The two are the same samples in the same order and differ
/// only in that filled component, which no score measures ([`super::residual_after`]), so
/// candidates of both families are scored alike; without 5DOF samples they are one slice.
#[derive(Clone, Copy, Debug)]
pub struct Filled<'a> {
    /// The samples filled for position-only models.
    pub position: &'a [ErrorSample],
    /// The samples filled for orientation-aware models.
    pub axis: &'a [ErrorSample],
}

impl<'a> Filled<'a> {
    /// One set of samples for both families.
    pub fn one(samples: &'a [ErrorSample]) -> Filled<'a> {
        Filled {
            position: samples,
            axis: samples,
        }
    }

    /// The samples a model of `spec` is fitted to.
    pub fn of(&self, spec: &ModelSpec) -> &'a [ErrorSample] {
        if spec.uses_axis() {
            self.axis
        } else {
            self.position
        }
    }

    /// `run` (a cross-validation) of `specs`, each family on its own samples; the scores in the
    /// order of `specs` and the selection rule's choice among all of them. A family none of whose
    /// candidates could be run is left out when the other's could.
    pub fn by_family(
        &self,
        specs: &[ModelSpec],
        run: impl Fn(&[ErrorSample], &[ModelSpec]) -> Result<CvReport>,
    ) -> Result<CvReport> {
        if std::ptr::eq(self.position, self.axis) {
            return run(self.axis, specs);
        }
        let (axis, position): (Vec<ModelSpec>, Vec<ModelSpec>) =
            specs.iter().partition(|s| s.uses_axis());
        let runs = [(position, self.position), (axis, self.axis)]
            .into_iter()
            .filter(|(family, _)| !family.is_empty())
            .map(|(family, samples)| run(samples, &family));
        let mut merged: Option<CvReport> = None;
        let mut first_error = None;
        for report in runs {
            match (report, merged.as_mut()) {
                (Ok(r), Some(m)) => m.scores.extend(r.scores),
                (Ok(r), None) => merged = Some(r),
                (Err(e), _) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        let Some(mut report) = merged else {
            return Err(first_error.unwrap_or(Error::BadOption {
                what: "cross-validation candidates",
                value: 0.0,
            }));
        };
        report
            .scores
            .sort_by_key(|s| specs.iter().position(|t| *t == s.spec));
        report.best = choose(&report.scores).unwrap_or(report.best);
        Ok(report)
    }
}

/// [`cross_validate_with`] of candidates of both families, each on the samples filled for it
/// ([`Filled::by_family`]).
pub fn cross_validate_filled(
    filled: Filled<'_>,
    specs: &[ModelSpec],
    folds: usize,
    options: &FitOptions,
) -> Result<CvReport> {
    filled.by_family(specs, |samples, family| {
        cross_validate_with(samples, family, folds, options)
    })
}

/// The one report of a cross-validation run under one set of options.
fn only_report(reports: Vec<Result<CvReport>>) -> Result<CvReport> {
    reports.into_iter().next().unwrap_or(Err(Error::BadOption {
        what: "cross-validation options",
        value: 0.0,
    }))
}

/// At least two folds.
fn check_fold_count(folds: usize) -> Result<()> {
    if folds < 2 {
        return Err(Error::BadOption {
            what: "cross-validation folds",
            value: folds as f64,
        });
    }
    Ok(())
}

/// [`cross_validate_with`] under each of `options` (one report each, in order), sharing the work
/// that does not depend on them: the checks, the folds, the box, and every fold's Bernstein moments,
/// accumulated once at the largest Bernstein degree among `specs` (lower degrees are read from them
/// by degree elevation, `moments.rs`), so that eight Bernstein candidates under four smoothings
/// cost one pass over the samples instead of thirty-two.
fn cross_validate_each(
    samples: &[ErrorSample],
    specs: &[ModelSpec],
    folds: usize,
    options: &[FitOptions],
) -> Result<Vec<Result<CvReport>>> {
    check_fold_count(folds)?;
    let need = 4 * folds;
    if samples.len() < need {
        return Err(Error::TooFewSamples {
            what: "cross-validation",
            need,
            got: samples.len(),
        });
    }
    if let Some(i) = samples.iter().position(|s| !s.is_finite()) {
        return Err(Error::NonFiniteSample { index: i });
    }
    let ranges = fold_blocks(samples.len(), folds);
    cross_validate_ranges(samples, specs, &ranges, options)
}

/// [`cross_validate_with`] on folds given as lists of sample ranges (every sample in at most one
/// fold; each fold's ranges in time order), such as [`super::axis_cv::axis_sector_folds`]; the
/// report's `folds` is their number.
pub fn cross_validate_on_folds(
    samples: &[ErrorSample],
    specs: &[ModelSpec],
    folds: &[Vec<Range<usize>>],
    options: &FitOptions,
) -> Result<CvReport> {
    check_fold_count(folds.len())?;
    if let Some(i) = samples.iter().position(|s| !s.is_finite()) {
        return Err(Error::NonFiniteSample { index: i });
    }
    only_report(cross_validate_ranges(
        samples,
        specs,
        folds,
        std::slice::from_ref(options),
    )?)
}

/// The shared part of [`cross_validate_each`] and [`cross_validate_on_folds`] on the folds
/// `ranges`.
fn cross_validate_ranges(
    samples: &[ErrorSample],
    specs: &[ModelSpec],
    ranges: &[Vec<Range<usize>>],
    options: &[FitOptions],
) -> Result<Vec<Result<CvReport>>> {
    for s in specs {
        s.validate()?;
    }
    let folds = ranges.len();
    let bbox = fit_box(samples)?;
    let max_degree = specs
        .iter()
        .filter_map(|s| match s {
            ModelSpec::Bernstein { degree } | ModelSpec::BernsteinAxis { degree, .. } => {
                Some(*degree)
            }
            ModelSpec::KdTree(_) => None,
        })
        .max();
    let reach = AxisReach::of_all(specs.iter().filter_map(|s| match *s {
        ModelSpec::BernsteinAxis {
            degree,
            axis_degree,
        } => Some(super::AxisModelSpec {
            degree,
            axis_degree,
        }),
        _ => None,
    }));
    let moments = match max_degree {
        Some(d) => Some(FoldMoments::accumulate(d, reach, samples, ranges, &bbox)?),
        None => None,
    };
    let shared = Shared {
        samples,
        ranges,
        bbox: &bbox,
        moments: moments.as_ref(),
    };
    Ok(options
        .par_iter()
        .map(|o| shared.report(specs, folds, o))
        .collect())
}

/// What the candidates of [`cross_validate_each`] share.
struct Shared<'a> {
    samples: &'a [ErrorSample],
    ranges: &'a [Vec<Range<usize>>],
    bbox: &'a super::Aabb,
    moments: Option<&'a FoldMoments>,
}

impl Shared<'_> {
    /// The report of every candidate under `options`.
    fn report(&self, specs: &[ModelSpec], folds: usize, options: &FitOptions) -> Result<CvReport> {
        let (samples, ranges, bbox) = (self.samples, self.ranges, self.bbox);
        let n = samples.len() as f64;
        let uncorrected = samples.iter().fold((0.0, 0.0), |acc, s| {
            let (p, o) = residual_after(s, &[0.0; 6]);
            (acc.0 + p, acc.1 + o)
        });
        let no_moments = || Error::InvalidModel {
            reason: "no Bernstein moments for a Bernstein candidate".into(),
        };
        // The KD-tree candidates together (one tree built per fold for all of them).
        let kd_options: Vec<KdTreeOptions> = specs
            .iter()
            .filter_map(|s| match s {
                ModelSpec::KdTree(o) => Some(*o),
                _ => None,
            })
            .collect();
        let kd_scores = score_kdtrees(&kd_options, samples, ranges);
        let kd_score = |o: &KdTreeOptions| match &kd_scores {
            Ok(scored) => kd_options
                .iter()
                .position(|k| k == o)
                .and_then(|i| scored.get(i).cloned())
                .ok_or_else(|| Error::InvalidModel {
                    reason: "a KD-tree candidate without its score".into(),
                }),
            Err(e) => Err(e.clone()),
        };
        // Every other candidate at once (rayon); the report takes them in the order given.
        let results: Vec<Result<Scored>> = specs
            .par_iter()
            .map(|spec| match spec {
                ModelSpec::Bernstein { degree } => match self.moments {
                    Some(m) => score_bernstein(*degree, m, samples, ranges, bbox, options),
                    None => Err(no_moments()),
                },
                ModelSpec::KdTree(o) => kd_score(o),
                ModelSpec::BernsteinAxis {
                    degree,
                    axis_degree,
                } => match self.moments {
                    Some(m) => super::axis_cv::score_axis(
                        super::AxisModelSpec {
                            degree: *degree,
                            axis_degree: *axis_degree,
                        },
                        m,
                        samples,
                        ranges,
                        bbox,
                        options,
                    ),
                    None => Err(no_moments()),
                },
            })
            .collect();
        let mut scores = Vec::new();
        let mut first_error = None;
        for (spec, result) in specs.iter().zip(results) {
            match result {
                Ok(scored) => {
                    let (p, o) = scored.totals();
                    scores.push(CvScore {
                        spec: *spec,
                        position_mm: p / n,
                        orientation_deg: o / n,
                        parameters: scored.parameters,
                    });
                }
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        let best = choose(&scores).ok_or_else(|| {
            first_error.unwrap_or(Error::BadOption {
                what: "cross-validation candidates",
                value: 0.0,
            })
        })?;
        Ok(CvReport {
            folds,
            samples: samples.len(),
            uncorrected_position_mm: uncorrected.0 / n,
            uncorrected_orientation_deg: uncorrected.1 / n,
            scores,
            best,
        })
    }
}

/// Every fold's weighted Bernstein moments (with the axis candidates' axis terms) and their total,
/// at one degree (`moments.rs`).
pub(crate) struct FoldMoments {
    folds: Vec<BernsteinMoments>,
    total: BernsteinMoments,
}

impl FoldMoments {
    /// One pass over the samples: `(2N+1)³ + 6(N+1)³` multiply-adds each, and those of the axis
    /// terms within `axes`. The folds are summed at once (rayon), each block by block in time
    /// order and the total in fold order, so the sums do not depend on the number of threads.
    fn accumulate(
        degree: u32,
        axes: Option<AxisReach>,
        samples: &[ErrorSample],
        folds: &[Vec<Range<usize>>],
        bbox: &super::Aabb,
    ) -> Result<FoldMoments> {
        let zero = || BernsteinMoments::accumulate_with_axes(degree, axes, bbox, &[]);
        let out = folds
            .par_iter()
            .map(|fold| {
                fold.iter().try_fold(zero()?, |m, r| {
                    let block = samples.get(r.clone()).unwrap_or(&[]);
                    m.plus(&BernsteinMoments::accumulate_with_axes(
                        degree, axes, bbox, block,
                    )?)
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let total = out.iter().try_fold(zero()?, |t, m| t.plus(m))?;
        Ok(FoldMoments { folds: out, total })
    }

    /// The training moments of fold `f`: `total − fold f`.
    pub(crate) fn training(&self, f: usize) -> Result<BernsteinMoments> {
        let own = self.folds.get(f).ok_or(Error::InvalidModel {
            reason: "a fold without moments".into(),
        })?;
        self.total.minus(own)
    }
}

/// One candidate's held-out residuals: per held-out block (folds in order, each fold's blocks in
/// order, as [`fold_blocks`] lists them) the sums of the residual magnitudes (position mm,
/// orientation deg) and the block's sample count; and the candidate's parameter count.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct Scored {
    /// `(Σ position, Σ orientation, samples)` of each held-out block.
    pub blocks: Vec<BlockSums>,
    /// Fitted parameters per output.
    pub parameters: usize,
}

impl Scored {
    /// The sums over every block (position, orientation).
    fn totals(&self) -> (f64, f64) {
        self.blocks
            .iter()
            .fold((0.0, 0.0), |acc, b| (acc.0 + b.0, acc.1 + b.1))
    }
}

/// The sums of the residual magnitudes (position mm, orientation deg) and the sample count of each
/// held-out block of `fold`, in order, scored by `eval` (the model's six outputs at a sample).
pub(crate) fn block_sums(
    samples: &[ErrorSample],
    fold: &[Range<usize>],
    eval: impl Fn(&ErrorSample) -> [f64; 6],
) -> Vec<BlockSums> {
    fold.iter()
        .map(|r| {
            let block = samples.get(r.clone()).unwrap_or(&[]);
            let (sp, so) = block.iter().fold((0.0, 0.0), |acc, s| {
                let (p, o) = residual_after(s, &eval(s));
                (acc.0 + p, acc.1 + o)
            });
            (sp, so, block.len())
        })
        .collect()
}

/// One held-out block's `(Σ position mm, Σ orientation deg, samples)` ([`block_sums`]).
pub(crate) type BlockSums = (f64, f64, usize);

/// What one fold of [`score_folds`] returns: its extra and its held-out blocks' sums.
pub(crate) type FoldScore<T> = (T, Vec<BlockSums>);

/// The held-out blocks of every fold (folds in order, each fold's blocks in order, as
/// [`fold_blocks`] lists them), with what each fold's `score` returned beside them. The folds run
/// at once (rayon); each block's sums are taken in sample order within its fold, so the results are
/// the same numbers on any number of threads. The first fold's error (in fold order) is returned.
pub(crate) fn score_folds<T: Send>(
    folds: &[Vec<Range<usize>>],
    score: impl Fn(usize, &[Range<usize>]) -> Result<FoldScore<T>> + Sync,
) -> Result<(Vec<BlockSums>, Vec<T>)> {
    let per_fold: Vec<Result<FoldScore<T>>> = folds
        .par_iter()
        .enumerate()
        .map(|(f, fold)| score(f, fold))
        .collect();
    let mut blocks = Vec::new();
    let mut extra = Vec::with_capacity(per_fold.len());
    for r in per_fold {
        let (t, b) = r?;
        blocks.extend(b);
        extra.push(t);
    }
    Ok((blocks, extra))
}

/// The held-out residuals of Bernstein `degree` ([`Scored`]), each fold's training system from the
/// moments: `total − fold`.
fn score_bernstein(
    degree: u32,
    moments: &FoldMoments,
    samples: &[ErrorSample],
    folds: &[Vec<Range<usize>>],
    bbox: &super::Aabb,
    options: &FitOptions,
) -> Result<Scored> {
    let (blocks, _) = score_folds(folds, |f, fold| {
        let model = moments
            .training(f)?
            .normal_equations(degree)?
            .solve(bbox, options)?;
        Ok((
            (),
            block_sums(samples, fold, |s| model.eval_unbounded(&s.p)),
        ))
    })?;
    Ok(Scored {
        blocks,
        parameters: (degree as usize + 1).pow(3),
    })
}

/// The fold of every one of `n` samples (`usize::MAX` for a sample in no fold).
pub(crate) fn fold_membership(n: usize, folds: &[Vec<Range<usize>>]) -> Vec<usize> {
    let mut in_fold = vec![usize::MAX; n];
    for (f, fold) in folds.iter().enumerate() {
        for r in fold {
            for slot in in_fold.get_mut(r.clone()).unwrap_or(&mut []) {
                *slot = f;
            }
        }
    }
    in_fold
}

/// The held-out residuals of every KD-tree candidate of `options` ([`Scored`], in order): per fold
/// one training copy and one build for all of them ([`KdTreeModel::fit_nested`]).
fn score_kdtrees(
    options: &[KdTreeOptions],
    samples: &[ErrorSample],
    folds: &[Vec<Range<usize>>],
) -> Result<Vec<Scored>> {
    if options.is_empty() {
        return Ok(Vec::new());
    }
    let in_fold = fold_membership(samples.len(), folds);
    let (_, per_fold) = score_folds(folds, |f, fold| {
        let train: Vec<ErrorSample> = samples
            .iter()
            .zip(&in_fold)
            .filter(|&(_, &g)| g != f)
            .map(|(s, _)| *s)
            .collect();
        let models = KdTreeModel::fit_nested(options, &train)?;
        let each: Vec<(usize, Vec<BlockSums>)> = models
            .iter()
            .map(|m| {
                (
                    m.leaf_count(),
                    block_sums(samples, fold, |s| m.eval_unbounded(&s.p)),
                )
            })
            .collect();
        Ok((each, Vec::new()))
    })?;
    Ok((0..options.len())
        .map(|c| {
            let mut blocks = Vec::new();
            let mut params = 0;
            for fold in &per_fold {
                if let Some((leaves, b)) = fold.get(c) {
                    params += 4 * leaves;
                    blocks.extend(b.iter().copied());
                }
            }
            Scored {
                blocks,
                parameters: params / folds.len().max(1),
            }
        })
        .collect())
}

/// The smoothness weights [`choose_smoothing`] tries by default (`FitOptions::smoothing` units).
pub const SMOOTHING_CANDIDATES: [f64; 4] = [0.0, 0.03, 0.3, 3.0];

/// What [`choose_smoothing`] found.
#[derive(Clone, Debug, PartialEq)]
pub struct SmoothingChoice {
    /// The chosen smoothness weight.
    pub smoothing: f64,
    /// Its held-out score.
    pub score: CvScore,
    /// Every weight tried with its score.
    pub scores: Vec<(f64, CvScore)>,
}

/// The held-out scores of Bernstein `degree` at each smoothing of `smoothings` (module docs,
/// "Smoothing") and the chosen one.
pub fn choose_smoothing(
    samples: &[ErrorSample],
    degree: u32,
    folds: usize,
    options: &FitOptions,
    smoothings: &[f64],
) -> Result<SmoothingChoice> {
    let spec = ModelSpec::Bernstein { degree };
    choose_smoothing_of(samples, spec, folds, options, smoothings)
}

/// [`choose_smoothing`] for any candidate whose fit reads `FitOptions::smoothing` (a Bernstein or
/// orientation-aware Bernstein spec).
pub fn choose_smoothing_of(
    samples: &[ErrorSample],
    spec: ModelSpec,
    folds: usize,
    options: &FitOptions,
    smoothings: &[f64],
) -> Result<SmoothingChoice> {
    let mut scored = Vec::new();
    let mut first_error = None;
    let each: Vec<FitOptions> = smoothings
        .iter()
        .map(|&l| options.with_smoothing(l))
        .collect();
    let reports = cross_validate_each(samples, &[spec], folds, &each)?;
    for (&smoothing, report) in smoothings.iter().zip(reports) {
        match report {
            Ok(r) => {
                if let Some(score) = r.best_score() {
                    scored.push((smoothing, *score));
                }
            }
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    let (p_min, o_min) = scored
        .iter()
        .fold((f64::INFINITY, f64::INFINITY), |m, (_, s)| {
            (m.0.min(s.position_mm), m.1.min(s.orientation_deg))
        });
    let combined = |s: &CvScore| {
        (s.position_mm / p_min.max(1e-12) + s.orientation_deg / o_min.max(1e-12)) / 2.0
    };
    let best = scored
        .iter()
        .map(|(_, s)| combined(s))
        .fold(f64::INFINITY, f64::min);
    let chosen = scored
        .iter()
        .filter(|(_, s)| combined(s) <= best * (1.0 + SELECTION_TOLERANCE))
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .copied();
    match chosen {
        Some((smoothing, score)) => Ok(SmoothingChoice {
            smoothing,
            score,
            scores: scored,
        }),
        None => Err(first_error.unwrap_or(Error::BadOption {
            what: "smoothing candidates",
            value: 0.0,
        })),
    }
}

/// The candidate the selection rule of the module docs picks among `scores` (`None` for none).
pub(crate) fn choose(scores: &[CvScore]) -> Option<ModelSpec> {
    let triple = |s: &CvScore| (s.position_mm, s.orientation_deg, s.parameters);
    let all: Vec<(f64, f64, usize)> = scores.iter().map(triple).collect();
    scores.get(choose_index(&all)?).map(|s| s.spec)
}

/// The selection rule of the module docs on `(position_mm, orientation_deg, parameters)` triples:
/// the index of the chosen candidate (`None` for none).
pub(crate) fn choose_index(scores: &[(f64, f64, usize)]) -> Option<usize> {
    let best_p = scores
        .iter()
        .map(|s| s.0)
        .fold(f64::INFINITY, f64::min)
        .max(1e-12);
    let best_o = scores
        .iter()
        .map(|s| s.1)
        .fold(f64::INFINITY, f64::min)
        .max(1e-12);
    let combined = |s: (f64, f64, usize)| 0.5 * (s.0 / best_p + s.1 / best_o);
    let min_c = scores
        .iter()
        .map(|s| combined(*s))
        .fold(f64::INFINITY, f64::min);
    scores
        .iter()
        .copied()
        .enumerate()
        .filter(|&(_, s)| combined(s) <= min_c * (1.0 + SELECTION_TOLERANCE))
        .min_by(|&(_, a), &(_, b)| a.2.cmp(&b.2).then(combined(a).total_cmp(&combined(b))))
        .map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::test_fields::{axis_samples, quadratic, samples, smooth};

    /// 5DOF samples of a position-only field, filled twice: for position-only models with the
    /// field's own component along the axis, for axis models with another (here a wiggle). A
    /// position-only candidate beside an axis candidate is scored on its own fill, exactly as
    /// alone; scored on the axis models' fill it would fit the wiggle and lose orientation.
    #[test]
    fn each_family_is_scored_on_the_samples_filled_for_it() {
        let position: Vec<ErrorSample> = axis_samples(1500, 3, 30.0, 0.02, |p, _| smooth(p))
            .into_iter()
            .map(|s| ErrorSample {
                axis_only: true,
                ..s
            })
            .collect();
        let axis: Vec<ErrorSample> = position
            .iter()
            .enumerate()
            .map(|(i, s)| ErrorSample {
                r: s.r + 0.004 * (0.37 * i as f64).sin() * s.a,
                ..*s
            })
            .collect();
        let simple = ModelSpec::Bernstein { degree: 3 };
        let aware = ModelSpec::BernsteinAxis {
            degree: 2,
            axis_degree: 1,
        };
        let options = FitOptions::default();
        let filled = Filled {
            position: &position,
            axis: &axis,
        };
        let both = cross_validate_filled(filled, &[aware, simple], 5, &options).unwrap();
        assert_eq!(
            both.scores.iter().map(|s| s.spec).collect::<Vec<_>>(),
            [aware, simple]
        );
        let alone = cross_validate_with(&position, &[simple], 5, &options).unwrap();
        assert_eq!(both.scores[1], alone.scores[0]);
        let on_axis_fill = cross_validate_with(&axis, &[simple], 5, &options).unwrap();
        assert!(
            on_axis_fill.scores[0].orientation_deg > 1.1 * alone.scores[0].orientation_deg,
            "{on_axis_fill:?} against {alone:?}"
        );
        assert_eq!(both.best, choose(&both.scores).unwrap());
    }

    #[test]
    fn folds_are_contiguous_and_cover_everything() {
        for (n, k) in [(10, 5), (11, 5), (1003, 5), (7, 3)] {
            let r = fold_ranges(n, k);
            assert_eq!(r.len(), k);
            assert_eq!(r[0].start, 0);
            assert_eq!(r[k - 1].end, n);
            for w in r.windows(2) {
                assert_eq!(w[0].end, w[1].start);
            }
            let sizes: Vec<usize> = r.iter().map(|x| x.len()).collect();
            assert!(
                sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1,
                "{sizes:?}"
            );
        }
    }

    #[test]
    fn fold_blocks_partition_the_samples_in_short_interleaved_blocks() {
        for (n, k) in [(10, 5), (11, 5), (1003, 5), (2000, 5), (20_001, 5), (7, 3)] {
            let folds = fold_blocks(n, k);
            assert_eq!(folds.len(), k);
            let mut seen = vec![0u32; n];
            let mut blocks = 0;
            for fold in &folds {
                for r in fold {
                    assert!(!r.is_empty() && r.end <= n);
                    assert!(
                        r.len() <= 2 * BLOCK_SAMPLES || n < k * BLOCK_SAMPLES,
                        "{r:?}"
                    );
                    for i in r.clone() {
                        seen[i] += 1;
                    }
                    blocks += 1;
                }
                assert!(fold.windows(2).all(|w| w[0].end < w[1].start), "{fold:?}");
            }
            assert!(seen.iter().all(|&c| c == 1), "n {n} k {k}");
            assert_eq!(blocks, k * (n / (k * BLOCK_SAMPLES)).max(1).min(n), "n {n}");
        }
        // 2000 samples: 50 blocks of 40, fold 0 holds blocks 0, 5, 10, ...
        let f = fold_blocks(2000, 5);
        assert_eq!(f[0][0], 0..40);
        assert_eq!(f[0][1], 200..240);
        assert_eq!(f[4].last(), Some(&(1960..2000)));
    }

    #[test]
    fn picks_a_moderate_degree_on_a_noisy_quadratic() {
        let s = samples(1500, 21, 0.05, quadratic);
        let specs: Vec<ModelSpec> = (1..=8)
            .map(|degree| ModelSpec::Bernstein { degree })
            .collect();
        let report = cross_validate(&s, &specs, 5).unwrap();
        assert_eq!(report.scores.len(), 8);
        let ModelSpec::Bernstein { degree } = report.best else {
            panic!("{:?}", report.best)
        };
        assert!(
            (2..8).contains(&degree),
            "chose degree {degree}: {:?}",
            report.scores
        );
        let best = report.best_score().unwrap();
        // Noise of 0.05 mm per axis: held-out error near its magnitude (≈ 0.08 mm), far below the field.
        assert!(best.position_mm < 0.12, "{best:?}");
        assert!(report.uncorrected_position_mm > 1.0, "{report:?}");
        let linear = report.scores[0];
        assert!(
            linear.position_mm > 2.0 * best.position_mm,
            "{linear:?} vs {best:?}"
        );
    }

    #[test]
    fn smoothing_is_chosen_by_held_out_error() {
        // Few noisy samples for a degree-7 polynomial: unpenalised it overfits, so some smoothing
        // wins; the chosen weight scores within the tolerance of the best.
        let s = samples(500, 23, 0.2, quadratic);
        let c = choose_smoothing(&s, 7, 5, &FitOptions::default(), &SMOOTHING_CANDIDATES).unwrap();
        let (chosen, score, all) = (c.smoothing, c.score, c.scores);
        assert_eq!(all.len(), SMOOTHING_CANDIDATES.len());
        let at = |l: f64| all.iter().find(|(x, _)| *x == l).unwrap().1;
        assert!(chosen > 0.0, "{all:?}");
        assert!(score.position_mm < at(0.0).position_mm, "{all:?}");
        let best = all
            .iter()
            .map(|(_, s)| s.position_mm)
            .fold(f64::INFINITY, f64::min);
        assert!(score.position_mm <= best * 1.03, "{all:?}");
        // With much data and little noise, a sharp field prefers little or no smoothing.
        let s = samples(4000, 24, 0.01, smooth);
        let c = choose_smoothing(&s, 6, 5, &FitOptions::default(), &SMOOTHING_CANDIDATES).unwrap();
        let (chosen, all) = (c.smoothing, c.scores);
        assert!(chosen < 3.0, "{all:?}");
    }

    #[test]
    fn kdtree_candidates_are_scored() {
        let s = samples(800, 22, 0.05, quadratic);
        let specs = [
            ModelSpec::KdTree(KdTreeOptions::default()),
            ModelSpec::Bernstein { degree: 2 },
        ];
        let report = cross_validate(&s, &specs, 5).unwrap();
        assert_eq!(report.scores.len(), 2);
        let kd = report.scores[0];
        assert!(kd.position_mm.is_finite() && kd.position_mm < 0.5, "{kd:?}");
        assert!(kd.parameters >= 4, "{kd:?}");
        assert_eq!(report.best, ModelSpec::Bernstein { degree: 2 });
    }

    #[test]
    fn refuses_too_few_samples() {
        let s = samples(10, 23, 0.0, quadratic);
        assert!(matches!(
            cross_validate(&s, &default_candidates(), 5),
            Err(Error::TooFewSamples { .. })
        ));
    }
}
