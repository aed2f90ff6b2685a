//! The numbers of the HTML report that the summary does not hold: the latency curve, the
//! registration residuals, the error distributions before and after correction (held out), and
//! slices of the fitted field.

use emcal_math::LatencyEstimate;
use emcal_math::field::{Aabb, AxisCone, ErrorField as _, ErrorSample, Model};
use emcal_math::registration;
use nalgebra::{Point3, Vector3};

use super::steps::{ChosenModel, Inputs, State, magnitudes};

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
    /// Each fit frame's measured sensor axis: its angle from the frames' mean axis (degrees), in
    /// the order of the error magnitudes (empty when there are no axes).
    pub axis_angle_deg: Vec<f64>,
    /// Each log's arrival delays above its devices' clocks (empty under `--timing host`).
    pub arrival_delays: Vec<crate::clock::LogDelays>,
}

pub(super) fn plots(
    inputs: &Inputs,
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
        axis_angle_deg: axis_angles(&state.samples),
        arrival_delays: Vec::new(),
    }
}

/// Each sample's axis angle from the samples' mean axis (degrees; empty without axes).
fn axis_angles(samples: &[ErrorSample]) -> Vec<f64> {
    let Some(cone) = AxisCone::from_axes(samples.iter().map(|s| &s.a)) else {
        return Vec::new();
    };
    let mean = Vector3::from(cone.mean);
    samples
        .iter()
        .map(|s| s.a.angle(&mean).to_degrees())
        .collect()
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
