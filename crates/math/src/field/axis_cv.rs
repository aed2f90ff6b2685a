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
use nalgebra::Vector3;

use super::cv::{FoldMoments, Scored, block_sums, score_folds};
use super::{Aabb, CvReport, CvScore, ErrorSample, Filled, FitOptions, ModelSpec};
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

/// Folds that leave out regions of axis space, `k` of them: within each group of samples (`groups`:
/// the lengths of consecutive runs, one per sensor of the body; their sum is the sample count, a
/// remainder is one more group), the one-second blocks of [`super::fold_blocks`]'s length are
/// ordered by the azimuth of their mean axis about the group's mean axis, and the `k` sectors of
/// equal block count are the folds (fold `f` holds sector `f` of every group; each fold's blocks
/// in sample order).
///
/// The time-block folds of [`super::cross_validate`] hold out blocks that lie on the calibration
/// path, between training blocks that pass the same positions with the same axes, so they cannot
/// see how an orientation-aware model extrapolates to the (position, axis) pairs a later path
/// visits and the sweep did not; a held-out sector of axes, at the positions the sweep visited
/// with them, is such a pair (the model must carry what it learnt of the axis terms elsewhere).
pub fn axis_sector_folds(
    samples: &[ErrorSample],
    groups: &[usize],
    k: usize,
) -> Vec<Vec<Range<usize>>> {
    let mut folds = vec![Vec::new(); k];
    if k == 0 {
        return folds;
    }
    let n = samples.len();
    let mut start = 0;
    let ends = groups
        .iter()
        .scan(0usize, |acc, &g| {
            *acc = (*acc + g).min(n);
            Some(*acc)
        })
        .chain(std::iter::once(n));
    for end in ends {
        if end <= start {
            continue;
        }
        let group = &samples[start..end];
        for (f, blocks) in sectors_of(group, k).into_iter().enumerate() {
            folds[f].extend(blocks.into_iter().map(|r| r.start + start..r.end + start));
        }
        start = end;
    }
    for f in &mut folds {
        f.sort_by_key(|r| r.start);
    }
    folds
}

/// [`axis_sector_folds`] of one group: its blocks (ranges into `group`) per sector.
fn sectors_of(group: &[ErrorSample], k: usize) -> Vec<Vec<Range<usize>>> {
    let n = group.len();
    let blocks = (n / super::cv::BLOCK_SAMPLES).max(1);
    let mean = group.iter().fold(Vector3::zeros(), |acc, s| acc + s.a);
    let m = mean.try_normalize(1e-12).unwrap_or_else(Vector3::<f64>::z);
    // Any unit vector across `m`, and the third of the right-handed frame.
    let helper = if m.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = m.cross(&helper).normalize();
    let e2 = m.cross(&e1);
    let mut azimuths: Vec<(f64, Range<usize>)> = (0..blocks)
        .map(|b| {
            let r = b * n / blocks..(b + 1) * n / blocks;
            let a = group[r.clone()]
                .iter()
                .fold(Vector3::zeros(), |acc, s| acc + s.a);
            (a.dot(&e2).atan2(a.dot(&e1)), r)
        })
        .collect();
    azimuths.sort_by(|x, y| x.0.total_cmp(&y.0));
    let mut sectors = vec![Vec::new(); k];
    for (rank, (_, r)) in azimuths.into_iter().enumerate() {
        sectors[rank * k / blocks].push(r);
    }
    sectors
}

/// What [`confirm_axis_choice`] decided.
#[derive(Clone, Debug, PartialEq)]
pub struct AxisChoice {
    /// The model to use: the time-block choice, or the position-only one it replaced.
    pub spec: ModelSpec,
    /// The cross-validation on [`axis_sector_folds`] of the time-block choice and the best
    /// position-only candidate (`None` when the time-block choice was position-only, or no
    /// position-only candidate was scored, or the sectors could not be scored).
    pub sectors: Option<CvReport>,
}

/// An orientation-aware model chosen by the time-block cross-validation `report` is kept only if,
/// scored beside the position-only candidate the rule picks among the position-only scores of
/// `report` on `k` [`axis_sector_folds`] of the samples (`groups` as there; each candidate on the
/// samples filled for it, [`Filled`]), it is chosen again by
/// the same selection rule and is no worse than that candidate in either output (within the
/// rule's tolerance): an axis model must beat the simpler model where it has to carry its axis
/// terms to axes it was not fitted on, as on a validation path. Otherwise that position-only
/// candidate is used. A position-only choice is kept as it is.
pub fn confirm_axis_choice(
    filled: Filled<'_>,
    report: &CvReport,
    groups: &[usize],
    k: usize,
    options: &FitOptions,
) -> AxisChoice {
    let keep = AxisChoice {
        spec: report.best,
        sectors: None,
    };
    if !report.best.uses_axis() {
        return keep;
    }
    let position: Vec<CvScore> = report
        .scores
        .iter()
        .filter(|s| !s.spec.uses_axis())
        .copied()
        .collect();
    let Some(simple) = super::cv::choose(&position) else {
        return keep;
    };
    let folds = axis_sector_folds(filled.axis, groups, k);
    if folds.iter().any(Vec::is_empty) {
        return keep;
    }
    let sectors = filled.by_family(&[simple, report.best], |samples, specs| {
        super::cross_validate_on_folds(samples, specs, &folds, options)
    });
    match sectors {
        Ok(sectors) => {
            let spec = match sectors.scores.as_slice() {
                [p, a] if a.spec == report.best && not_worse_in_either(a, p) => sectors.best,
                _ => simple,
            };
            AxisChoice {
                spec,
                sectors: Some(sectors),
            }
        }
        Err(_) => keep,
    }
}

/// Whether `a` scores no worse than `p` in position and in orientation alike, within the selection
/// rule's tolerance ([`super::cv::SELECTION_TOLERANCE`]): an axis model's terms enter both outputs,
/// and where they do not carry to held-out axes in one of them they are not the data's.
fn not_worse_in_either(a: &CvScore, p: &CvScore) -> bool {
    let margin = 1.0 + super::cv::SELECTION_TOLERANCE;
    a.position_mm <= p.position_mm * margin && a.orientation_deg <= p.orientation_deg * margin
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::cv::fold_membership;
    use crate::field::test_fields::{axis_samples, oriented, smooth};

    /// The azimuth of a block's mean axis about its group's mean axis, as [`sectors_of`] takes it.
    fn azimuths(group: &[ErrorSample], blocks: &[Range<usize>]) -> Vec<f64> {
        let m = group
            .iter()
            .fold(Vector3::zeros(), |acc, s| acc + s.a)
            .normalize();
        let e1 = m.cross(&Vector3::x()).normalize();
        let e2 = m.cross(&e1);
        blocks
            .iter()
            .map(|r| {
                let a = group[r.clone()]
                    .iter()
                    .fold(Vector3::zeros(), |acc, s| acc + s.a);
                a.dot(&e2).atan2(a.dot(&e1))
            })
            .collect()
    }

    #[test]
    fn axis_sector_folds_hold_every_sample_once_and_split_each_group_by_azimuth() {
        let samples = axis_samples(2000, 3, 30.0, 0.05, |p, _| smooth(p));
        let groups = [1200, 800];
        let folds = axis_sector_folds(&samples, &groups, 5);
        assert_eq!(folds.len(), 5);
        let member = fold_membership(samples.len(), &folds);
        assert!(member.iter().all(|&f| f < 5), "every sample in a fold");
        let held: usize = folds.iter().flatten().map(|r| r.len()).sum();
        assert_eq!(held, samples.len(), "and in one only");
        for f in &folds {
            assert!(!f.is_empty());
            assert!(
                f.windows(2).all(|w| w[0].end <= w[1].start),
                "in sample order"
            );
            assert!(f.iter().all(|r| r.len() >= BLOCK_SAMPLES_MIN));
        }
        // Within a group, fold f's azimuths all lie below fold f+1's.
        for (start, end) in [(0, 1200), (1200, 2000)] {
            let group = &samples[start..end];
            let ranges: Vec<Vec<Range<usize>>> = folds
                .iter()
                .map(|f| {
                    f.iter()
                        .filter(|r| r.start >= start && r.end <= end)
                        .map(|r| r.start - start..r.end - start)
                        .collect()
                })
                .collect();
            let spans: Vec<(f64, f64)> = ranges
                .iter()
                .map(|b| {
                    let az = azimuths(group, b);
                    let lo = az.iter().copied().fold(f64::INFINITY, f64::min);
                    let hi = az.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    (lo, hi)
                })
                .collect();
            for w in spans.windows(2) {
                assert!(w[0].1 <= w[1].0, "sectors overlap: {spans:?}");
            }
        }
    }

    /// Blocks are one second of samples; a group's last block may be up to twice as long.
    const BLOCK_SAMPLES_MIN: usize = super::super::cv::BLOCK_SAMPLES;

    /// `n` samples at random positions whose axis turns slowly about a centre, `tilt_deg` off it
    /// (three turns over the samples, as a sweep's axis moves), errors from `field` plus noise.
    fn turning(
        n: usize,
        tilt_deg: f64,
        field: impl Fn(&nalgebra::Point3<f64>, &Vector3<f64>) -> [f64; 6],
    ) -> Vec<ErrorSample> {
        let centre = Vector3::new(0.2, -0.3, 1.0).normalize();
        let perp = nalgebra::Unit::new_normalize(centre.cross(&Vector3::x()));
        let tilted =
            nalgebra::UnitQuaternion::from_axis_angle(&perp, tilt_deg.to_radians()) * centre;
        let spin = nalgebra::Unit::new_normalize(centre);
        axis_samples(n, 17, 1.0, 0.05, |_, _| [0.0; 6])
            .into_iter()
            .enumerate()
            .map(|(i, s)| {
                let turn = std::f64::consts::TAU * 3.0 * i as f64 / n as f64;
                let a = nalgebra::UnitQuaternion::from_axis_angle(&spin, turn) * tilted;
                let f = field(&s.p, &a);
                ErrorSample {
                    a,
                    ..ErrorSample::new(
                        s.p,
                        s.e + Vector3::new(f[0], f[1], f[2]),
                        Vector3::new(f[3], f[4], f[5]),
                    )
                }
            })
            .collect()
    }

    /// A time-block choice of an axis model, taken as given, against the axis-sector folds.
    fn confirmed(samples: &[ErrorSample]) -> AxisChoice {
        let simple = ModelSpec::Bernstein { degree: 3 };
        let axis = ModelSpec::BernsteinAxis {
            degree: 3,
            axis_degree: 1,
        };
        let mut report =
            super::super::cross_validate(samples, &[simple, axis], 5).expect("time blocks");
        report.best = axis;
        confirm_axis_choice(
            Filled::one(samples),
            &report,
            &[samples.len()],
            5,
            &FitOptions::default(),
        )
    }

    #[test]
    fn an_axis_model_is_kept_where_the_error_depends_on_the_axis_and_replaced_where_not() {
        let with_axis = turning(3000, 30.0, oriented);
        let c = confirmed(&with_axis);
        assert!(c.spec.uses_axis(), "axis-dependent field: {c:?}");
        let sectors = c.sectors.expect("scored on sectors");
        assert_eq!(sectors.scores.len(), 2);
        assert!(sectors.scores[0].position_mm > 2.0 * sectors.scores[1].position_mm);

        let without = turning(3000, 30.0, |p, _| smooth(p));
        let c = confirmed(&without);
        assert_eq!(c.spec, ModelSpec::Bernstein { degree: 3 }, "{c:?}");
        assert!(c.sectors.is_some());
    }

    #[test]
    fn a_position_only_choice_is_kept_without_scoring_sectors() {
        let samples = axis_samples(1000, 5, 30.0, 0.05, oriented);
        let report =
            super::super::cross_validate(&samples, &[ModelSpec::Bernstein { degree: 2 }], 5)
                .expect("cv");
        let c = confirm_axis_choice(
            Filled::one(&samples),
            &report,
            &[samples.len()],
            5,
            &FitOptions::default(),
        );
        assert_eq!(c.spec, ModelSpec::Bernstein { degree: 2 });
        assert_eq!(c.sectors, None);
    }
}
