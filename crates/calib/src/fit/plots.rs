//! The numbers of the HTML report that the summary does not hold: the latency curve, the
//! registration residuals, the error distributions before and after correction (held out), and
//! slices of the fitted field.

use emcal_math::LatencyEstimate;
use emcal_math::field::{
    self, Aabb, ErrorField as _, ErrorSample, FitOptions, Model, ModelSpec, fit_model,
};
use emcal_math::registration;
use nalgebra::Point3;

use super::steps::{ChosenModel, Inputs, State, magnitudes};
use crate::{Error, Result};

/// The residual-vs-delay curve of the latency search.
#[derive(Clone, Debug, Default)]
pub struct LatencyCurve {
    /// `(delay ms, residual mm)`, sorted by delay.
    pub points: Vec<(f64, f64)>,
    /// The minimum of `points` (ms).
    pub raw_minimum_ms: f64,
    /// The chosen latency (ms).
    pub chosen_ms: f64,
    /// A finer scan near the chosen latency on corrected frames (empty when there is none).
    pub near: Vec<(f64, f64)>,
}

/// One slice of the volume for the error-magnitude heat maps.
#[derive(Clone, Debug, Default)]
pub struct Slice {
    /// Heading, e.g. `"z = -250.0 mm"`.
    pub title: String,
    /// Horizontal axis label with unit.
    pub x_label: String,
    /// Vertical axis label with unit.
    pub y_label: String,
    /// Horizontal data range (mm).
    pub x_range: (f64, f64),
    /// Vertical data range (mm).
    pub y_range: (f64, f64),
    /// Row-major values `values[iy * nx + ix]` (mm); `None` where the model has no value.
    pub values: Vec<Option<f64>>,
    /// Cells per row.
    pub nx: usize,
    /// Sample points near the slice, projected onto it.
    pub points: Vec<(f64, f64)>,
}

/// The report's numbers beside the [`super::FitReport`].
#[derive(Clone, Debug, Default)]
pub struct FitPlots {
    /// The logs of the fit (calibration, then registration).
    pub logs: Vec<String>,
    /// The latency search, when the latency was estimated.
    pub latency: Option<LatencyCurve>,
    /// Per-sample registration residuals `E_R(k)` `[x, y, z]` in field-generator coordinates (mm).
    pub registration_residuals: Vec<[f64; 3]>,
    /// Position error magnitudes before correction (mm), one per fit frame.
    pub position_before_mm: Vec<f64>,
    /// Held-out position error magnitudes after correction (mm).
    pub position_after_mm: Vec<f64>,
    /// Orientation error magnitudes before correction (degrees).
    pub orientation_before_deg: Vec<f64>,
    /// Held-out orientation error magnitudes after correction (degrees).
    pub orientation_after_deg: Vec<f64>,
    /// Heat maps of the fitted error magnitude.
    pub slices: Vec<Slice>,
}

pub(super) fn plots(
    inputs: &Inputs<'_>,
    state: &State,
    chosen: &ChosenModel,
    estimate: Option<&LatencyEstimate>,
) -> FitPlots {
    let reg = &state.reg;
    let registration_residuals = state
        .reg_input
        .iter()
        .map(|p| {
            let truth = registration::truth_pose(&reg.f_a, &reg.f_b, &p.reference);
            let e = p.em.translation.vector - truth.translation.vector;
            [e.x, e.y, e.z]
        })
        .collect();
    let (position_before_mm, orientation_before_deg) = magnitudes(&state.samples);
    FitPlots {
        logs: inputs.paths(),
        latency: estimate.map(|e| {
            // The coarse scan plus the refinement's evaluations, as one curve.
            let mut points: Vec<(f64, f64)> =
                e.curve.iter().chain(e.refinement.iter()).copied().collect();
            points.sort_by(|a, b| a.0.total_cmp(&b.0));
            points.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-9);
            LatencyCurve {
                points,
                raw_minimum_ms: e.latency_ms,
                chosen_ms: state.latency_ms,
                near: state.latency_near.clone(),
            }
        }),
        registration_residuals,
        position_before_mm,
        position_after_mm: chosen.held_out.0.clone(),
        orientation_before_deg,
        orientation_after_deg: chosen.held_out.1.clone(),
        slices: slices(&chosen.model, &state.samples),
    }
}

/// The held-out residual magnitudes of `spec` under the cross-validation's own folds
/// ([`field::fold_blocks`]: interleaved one-second blocks): each sample corrected by a model fitted
/// without its fold, in sample order. Samples a fold's model cannot evaluate (outside its box) are
/// evaluated on the model's formula, as [`field::cross_validate`] scores them, so the report's
/// histogram shows the distribution whose mean is the chosen candidate's CV figure. (A Bernstein
/// fold model here takes its training data's box where the cross-validation keeps the whole data's
/// box; with interleaved folds the two boxes differ by a fraction of a millimetre.)
pub fn held_out_residuals(
    spec: &ModelSpec,
    samples: &[ErrorSample],
    folds: usize,
    options: &FitOptions,
) -> Result<(Vec<f64>, Vec<f64>)> {
    let mut pos = vec![f64::NAN; samples.len()];
    let mut rot = vec![f64::NAN; samples.len()];
    for fold in field::fold_blocks(samples.len(), folds) {
        let mut held = vec![false; samples.len()];
        for range in &fold {
            for h in held.get_mut(range.clone()).unwrap_or(&mut []) {
                *h = true;
            }
        }
        let train: Vec<ErrorSample> = samples
            .iter()
            .zip(&held)
            .filter(|&(_, &h)| !h)
            .map(|(s, _)| *s)
            .collect();
        let model = fit_model(spec, &train, options)
            .map_err(|e| Error::model_fit(spec, " for the held-out errors", e))?;
        let slots = pos.iter_mut().zip(rot.iter_mut());
        for ((s, _), (p, r)) in samples
            .iter()
            .zip(&held)
            .zip(slots)
            .filter(|((_, h), _)| **h)
        {
            (*p, *r) = field::residual_after(s, &model.eval_unbounded(&s.p));
        }
    }
    Ok((pos, rot))
}

/// Heat-map slices of the fitted position-error magnitude through the centre of the box.
fn slices(model: &Model, samples: &[ErrorSample]) -> Vec<Slice> {
    const N: usize = 40;
    let b: &Aabb = model.bounds();
    let c = [
        0.5 * (b.min[0] + b.max[0]),
        0.5 * (b.min[1] + b.max[1]),
        0.5 * (b.min[2] + b.max[2]),
    ];
    let w = b.widths();
    let names = ["x", "y", "z"];
    // (fixed axis, horizontal axis, vertical axis)
    [(2usize, 0usize, 1usize), (1, 0, 2), (0, 1, 2)]
        .iter()
        .map(|&(fixed, u, v)| {
            let mut values = Vec::with_capacity(N * N);
            for iv in 0..N {
                for iu in 0..N {
                    let mut p = Point3::from(c);
                    p[u] = b.min[u] + (iu as f64 + 0.5) / N as f64 * w[u];
                    p[v] = b.min[v] + (iv as f64 + 0.5) / N as f64 * w[v];
                    values.push(
                        model
                            .eval(&p)
                            .map(|e| (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt()),
                    );
                }
            }
            let slab = w[fixed] / 6.0;
            let points = samples
                .iter()
                .filter(|s| (s.p[fixed] - c[fixed]).abs() <= slab)
                .map(|s| (s.p[u], s.p[v]))
                .collect();
            Slice {
                title: format!(
                    "{} = {:.1} mm (±{:.0} mm slab)",
                    names[fixed], c[fixed], slab
                ),
                x_label: format!("{} (mm)", names[u]),
                y_label: format!("{} (mm)", names[v]),
                x_range: (b.min[u], b.max[u]),
                y_range: (b.min[v], b.max[v]),
                values,
                nx: N,
                points,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CV_FOLDS;
    use crate::fit::steps::mean;
    use emcal_math::field::{KdTreeOptions, cross_validate_with};
    use nalgebra::Vector3;

    /// A sweep-like time series: a slow path through a box with a smooth error and a
    /// deterministic pseudo-noise, so that neighbouring samples are correlated as in a log.
    fn sweep(n: usize) -> Vec<ErrorSample> {
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.025;
                let p = Point3::new(
                    90.0 * (0.21 * t).sin(),
                    80.0 * (0.13 * t + 1.0).sin(),
                    -250.0 + 90.0 * (0.17 * t + 2.0).sin(),
                );
                let (x, y, z) = (p.x / 100.0, p.y / 100.0, (p.z + 250.0) / 100.0);
                let wiggle = 0.05 * ((i * 7919 % 101) as f64 / 50.0 - 1.0);
                ErrorSample {
                    p,
                    e: Vector3::new(
                        1.0 + 0.5 * x * y - 0.3 * z * z + wiggle,
                        -0.4 * x + 0.2 * y * z,
                        0.6 * x * x - 0.2 * z + wiggle,
                    ),
                    r: Vector3::new(
                        0.004 * x + 0.01 * wiggle,
                        -0.003 * y * z,
                        0.002 * z + 0.001 * x * y - 0.01 * wiggle,
                    ),
                }
            })
            .collect()
    }

    #[test]
    fn held_out_residuals_are_the_cross_validation_figures() {
        let samples = sweep(1200);
        let options = FitOptions::default();
        let kd = ModelSpec::KdTree(KdTreeOptions::default().with_min_points(48));
        let specs = [ModelSpec::Bernstein { degree: 3 }, kd];
        let cv = cross_validate_with(&samples, &specs, CV_FOLDS, &options).unwrap();
        for spec in specs {
            let (pos, rot) = held_out_residuals(&spec, &samples, CV_FOLDS, &options).unwrap();
            assert_eq!(pos.len(), samples.len());
            assert!(pos.iter().chain(&rot).all(|v| v.is_finite() && *v >= 0.0));
            let score = cv.scores.iter().find(|s| s.spec == spec).unwrap();
            // The KD-tree folds are fitted exactly as the cross-validation fits them; a Bernstein
            // fold model takes its training box instead of the whole box (doc comment).
            let tol = if matches!(spec, ModelSpec::KdTree(_)) {
                1e-9
            } else {
                0.005
            };
            let (mp, mr) = (mean(&pos), mean(&rot));
            assert!(
                (mp - score.position_mm).abs() <= tol * score.position_mm,
                "{spec}: {mp} vs {}",
                score.position_mm
            );
            assert!(
                (mr - score.orientation_deg).abs() <= tol * score.orientation_deg,
                "{spec}: {mr} vs {}",
                score.orientation_deg
            );
        }
        // The old single long blocks score extrapolation into the sweep's holes: a different,
        // larger figure for the same candidate — so the folds matter for the comparison above.
        let bern = ModelSpec::Bernstein { degree: 3 };
        let long: Vec<f64> = field::fold_ranges(samples.len(), CV_FOLDS)
            .into_iter()
            .flat_map(|r| {
                let train: Vec<ErrorSample> = samples[..r.start]
                    .iter()
                    .chain(&samples[r.end..])
                    .copied()
                    .collect();
                let m = fit_model(&bern, &train, &options).unwrap();
                samples[r]
                    .iter()
                    .map(|s| field::residual_after(s, &m.eval_unbounded(&s.p)).0)
                    .collect::<Vec<_>>()
            })
            .collect();
        let (pos, _) = held_out_residuals(&bern, &samples, CV_FOLDS, &options).unwrap();
        assert!(
            mean(&long) > 1.5 * mean(&pos),
            "{} vs {}",
            mean(&long),
            mean(&pos)
        );
    }
}
