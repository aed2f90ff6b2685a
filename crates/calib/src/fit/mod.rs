//! The fit: latency, registration and error field from recorded logs, and the calibration file's
//! content (`interfaces.md`, "emcal fit" and "Calibration file"). No printing, no file writing.
//!
//! 1. every log is one session ([`crate::tracks`]); the tools are paired once over all logs;
//! 2. one latency over every log (estimated, or fixed by [`FitOptions::latency_ms`]);
//! 3. the registration `F_A`, `F_B` on the registration logs with that latency;
//! 4. the error samples of every calibration frame against its truth `F_A⁻¹·F_OT·F_B` at
//!    `t − latency` (`method.md` [35], [23-24]);
//! 5. (beyond the paper) rounds of alternating refinement: fit the field, correct the frames,
//!    re-estimate latency and registration on the corrected frames of every log (or of the
//!    registration logs only, [`RefineOn::Registration`]), re-measure the errors; for an
//!    orientation-aware model, then rounds of the field fitted jointly with the registration's
//!    errors it could imitate (every sensor's `F_B` translation, the first one's across its coil
//!    only, a 5DOF sensor's coil axis, `F_A`'s rotation; `emcal_math::field::axis_joint`), the
//!    registration corrected by what they find;
//! 6. the model: the one asked for (orientation-aware `bernstein:N+axis:M` included), or the best
//!    of 5-fold time-block cross-validation (orientation-aware candidates beside the position-only
//!    ones when the axes spread; an orientation-aware choice is kept only where it also wins on
//!    folds that leave out sectors of axes, `emcal_math::field::confirm_axis_choice`);
//! 7. the safety bound and the calibration file.
//!
//! The options are in `options`, the steps in `steps`, the report's extra numbers (slices,
//! held-out errors) in [`plots`], the calibration file's assembly in `seal`.

mod expected;
mod options;
pub mod plots;
mod seal;
mod steps;

use emcal_math::calibration::{self, Calibration};
use emcal_math::correction::SafetyBound;
use emcal_math::field::{self, Aabb, ErrorField as _};
use emcal_math::registration::five_dof::FillSpec;
use serde::Serialize;

use crate::Result;
use crate::clock::{DeviceClocks, Retimed};
use crate::logs::LogData;
use emcal_math::clock::ClockSummary;
pub use options::{
    FitOptions, ModelChoice, ORIENTATION_WEIGHT_MM_PER_RAD, REFINE_LATENCY_SPAN_MS, REFINE_ROUNDS,
    RefineOn,
};
pub use plots::{FitPlots, LatencyCurve, Slice};
use steps::{ChosenModel, Inputs, State};

/// Mean error magnitudes before correction.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ErrorBefore {
    /// Position (mm).
    pub position_mm: f64,
    /// Orientation (degrees).
    pub orientation_deg: f64,
}

/// Frames that went into the fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct FramesUsed {
    /// Registration pose pairs.
    pub registration: usize,
    /// Calibration error samples.
    pub fit: usize,
}

/// One cross-validation candidate.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CvEntry {
    /// The model in `--model` syntax.
    pub model: String,
    /// Mean held-out position error (mm).
    pub position_mm: f64,
    /// Mean held-out orientation error (degrees).
    pub orientation_deg: f64,
    /// Fitted parameters per output.
    pub parameters: usize,
    /// Whether this is the model written to the calibration file (not in the JSON).
    #[serde(skip)]
    pub chosen: bool,
}

/// The result of the fit (the `--json` object of `emcal fit` without `out` and `report`,
/// `interfaces.md`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FitReport {
    /// The latency used (ms; > 0: EM frames arrive later).
    pub latency_ms: f64,
    /// Whether it was estimated (else fixed by the caller).
    pub latency_estimated: bool,
    /// Mean |registration residual| per axis (mm, Table 1).
    pub registration_residual_mm: [f64; 3],
    /// Registration residual RMS (mm).
    pub registration_rms_mm: f64,
    /// Largest registration residual (mm).
    pub registration_max_mm: f64,
    /// The chosen model (`--model` syntax).
    pub model: String,
    /// Its mean held-out position error (mm).
    pub cv_position_error_mm: f64,
    /// Its mean held-out orientation error (degrees).
    pub cv_orientation_error_deg: f64,
    /// Mean errors of the fit frames before correction.
    pub fit_error_before: ErrorBefore,
    /// Frames used.
    pub frames_used: FramesUsed,
    /// Refinement rounds asked for.
    pub refine_rounds: usize,
    /// The logs the refinement rounds registered on.
    pub refine_on: RefineOn,
    /// The tool pairing.
    pub pairing: calibration::Pairing,
    /// The safety bound of the correction.
    pub safety_bound: SafetyBound,
    /// The calibrated box.
    #[serde(rename = "box")]
    pub bounds: Aabb,
    /// Every cross-validation candidate.
    pub cross_validation: Vec<CvEntry>,
    /// The calibration's checksum.
    pub sha256: String,
    /// Each device's clock (`null` under `--timing host`).
    pub clock: Option<DeviceClocks>,
    /// The Bernstein smoothness weight of the chosen model (`--smoothing`, or chosen by
    /// cross-validation; `null` for a KD-tree).
    pub smoothing: Option<f64>,
    /// The calibration body's sensors as the calibration file lists them (kind, `F_B`, whether its
    /// roll was observable, residual); in the JSON only for a 5DOF sensor or several sensors.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub sensors: Vec<calibration::SensorRecord>,
    /// Whether `F_B`'s rotation about the (first) sensor's axis was determined by the data: false
    /// for a 5DOF sensor (its roll is the convention's, `calib/README.md`); in the JSON only with
    /// `sensors`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub f_b_roll_observable: Option<bool>,
}

/// Everything the fit produced.
#[derive(Debug)]
pub struct FitOutcome {
    /// The calibration file's content (sealed: its checksum is filled in).
    pub calibration: Calibration,
    /// The summary.
    pub report: FitReport,
    /// The report's numbers, when [`FitOptions::plots`] asked for them.
    pub plots: Option<FitPlots>,
}

/// Runs the whole fit on loaded logs (`registration` empty: the calibration logs serve for the
/// registration too). The logs are taken, to be re-timed in place ([`crate::clock::retime`]).
pub fn fit(
    calibration: Vec<LogData>,
    registration: Vec<LogData>,
    options: &FitOptions,
) -> Result<FitOutcome> {
    fit_with_progress(calibration, registration, options, &mut |_| {})
}

/// [`fit`], telling `progress` what it is doing before each step that may take a while.
pub fn fit_with_progress(
    mut calibration: Vec<LogData>,
    mut registration: Vec<LogData>,
    options: &FitOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<FitOutcome> {
    let cal_timed = crate::clock::retime(&mut calibration, options.timing);
    let reg_timed = crate::clock::retime(&mut registration, options.timing);
    let inputs = Inputs::new(calibration, registration, &options.pairing, options.timing)?;
    let latency = steps::initial_latency(&inputs, options.latency_ms, progress)?;
    progress("registering");
    // The samples' fill (five_dof::FillSpec::of) is the model's; in auto the axis models' fill
    // serves the rounds and the choice, and a position-only choice is refitted on its own below.
    let first_fill = match options.model {
        ModelChoice::Spec(spec) => FillSpec::of(&spec),
        ModelChoice::Auto => FillSpec::AXIS,
    };
    let mut state = State::first(&inputs, latency.latency_ms, first_fill)?;
    // Auto: the refinement rounds run with the best position-only model, which pins all of
    // `F_B`; orientation-aware candidates join only the final cross-validation. (Refined with an
    // axis model, a registration error of `F_B` along the coil is never corrected — no data tell
    // it from the field's isotropic axis term — and the cross-validation, blind to it, then
    // prefers axis models on data without orientation dependence: other_lab's strong-field lab
    // validated at 0.48 mm against a 0.13 mm floor.)
    let (first_candidates, candidates) = match options.model {
        ModelChoice::Spec(spec) => (vec![spec], vec![spec]),
        ModelChoice::Auto => {
            let position = field::default_candidates();
            let mut all = position.clone();
            all.extend(field::axis_candidates(&state.samples));
            (position, all)
        }
    };
    progress("cross-validating the error models");
    let first = steps::cross_validate(state.filled(), &first_candidates)?;
    steps::refine(&inputs, options, &mut state, &first.best, progress)?;
    let prior = options.f_b_prior.as_ref();
    steps::joint_registration(&inputs, &mut state, &first.best, prior);
    // The held-out residuals always: the expected error (fit/expected.rs) is fitted on them.
    // Several sensors: their samples of the same second held out together (steps::HeldOut).
    let held_out = |state: &steps::State| {
        if inputs.more.is_empty() {
            steps::HeldOut::BySensor(vec![state.samples.len()])
        } else {
            steps::HeldOut::BySensor(inputs.sensor_lengths(
                &state.reg,
                &state.more_regs,
                state.latency_ms,
            ))
        }
    };
    // The time-block cross-validation of every candidate. When it prefers an axis model after a
    // position-only refinement, that model's joint rounds run first, and every candidate is then
    // scored again on the samples they re-measured: the position-only ones too, through the joint
    // registration (on dynamic.toml seed 1 the position-only rounds still moved `F_B` 0.2 mm in
    // their third round; the joint rounds then moved it 0.43 mm). The choice itself
    // (steps::choose_model) keeps an axis model only where it also wins on axis-sector folds.
    progress("cross-validating the error models");
    let mut time_blocks = steps::cross_validate(state.filled(), &candidates)?;
    if time_blocks.best.uses_axis() && !first.best.uses_axis() {
        steps::joint_registration(&inputs, &mut state, &time_blocks.best, prior);
        time_blocks = steps::cross_validate(state.filled(), &candidates)?;
    }
    let axis_rounds = time_blocks.best.uses_axis() && !first.best.uses_axis();
    let mut chosen = steps::choose_model(
        state.filled(),
        &candidates,
        Some(time_blocks),
        held_out(&state),
        options.smoothing,
        progress,
    )?;
    if axis_rounds && !chosen.spec.uses_axis() && options.refine_on == RefineOn::All {
        // The axis model's joint rounds set `F_B` across the coil; the position-only model that
        // replaced it determines the offset along the coil too: its refinement rounds again,
        // from that registration, and the choice among the position-only candidates. (Rounds
        // that register on the registration logs alone would throw the joint registration away
        // for that of a few poses: with `--refine-on registration` the joint one stays.)
        steps::refine(&inputs, options, &mut state, &chosen.spec, progress)?;
        chosen = steps::choose_model(
            state.filled(),
            &first_candidates,
            None,
            held_out(&state),
            options.smoothing,
            progress,
        )?;
    }
    // A 5DOF sensor's samples are filled for the family of the model fitted to them
    // (five_dof::FillSpec::of). In auto the rounds and the choice ran on the axis models' fill:
    // a position-only choice was fitted on the position-only copy already (`State::filled`),
    // which becomes the samples; an axis model whose own fill differs is fitted again on it.
    if state.fill_for(&inputs, &chosen.spec) == steps::Refill::Measured {
        chosen = steps::choose_model(
            state.filled(),
            &[chosen.spec],
            None,
            held_out(&state),
            options.smoothing,
            progress,
        )?;
    }
    state.final_residual(&inputs);
    let bound = SafetyBound::from_samples(&state.samples);
    let calibration = seal::calibration(&inputs, &state, &chosen, bound)?;
    let estimated = latency.estimate.is_some();
    let mut report = summary(
        &inputs,
        options,
        &state,
        &chosen,
        &calibration,
        bound,
        estimated,
    );
    report.clock = clocks(&reg_timed, &cal_timed);
    let plots = options.plots.then(|| {
        let mut p = plots::plots(&inputs, &state, &chosen, latency.estimate.as_ref());
        p.arrival_delays = reg_timed
            .delays
            .iter()
            .chain(&cal_timed.delays)
            .cloned()
            .collect();
        p
    });
    Ok(FitOutcome {
        calibration,
        report,
        plots,
    })
}

fn summary(
    inputs: &Inputs,
    options: &FitOptions,
    state: &State,
    chosen: &ChosenModel,
    calibration: &Calibration,
    bound: SafetyBound,
    latency_estimated: bool,
) -> FitReport {
    let r = &state.reg.residual;
    let (before_pos, before_rot) = steps::magnitudes(&state.samples);
    FitReport {
        latency_ms: state.latency_ms,
        latency_estimated,
        registration_residual_mm: r.mean_abs_mm,
        registration_rms_mm: r.rms_mm,
        registration_max_mm: r.max_mm,
        model: chosen.spec.to_string(),
        cv_position_error_mm: chosen.best.position_mm,
        cv_orientation_error_deg: chosen.best.orientation_deg,
        fit_error_before: ErrorBefore {
            position_mm: steps::mean(&before_pos),
            orientation_deg: steps::mean(&before_rot),
        },
        frames_used: FramesUsed {
            registration: state.reg_input.len(),
            fit: state.samples.len(),
        },
        refine_rounds: options.refine_rounds,
        refine_on: options.refine_on,
        pairing: inputs.pairing.to_record(),
        safety_bound: bound,
        bounds: *chosen.model.bounds(),
        cross_validation: chosen
            .cv
            .scores
            .iter()
            .map(|s| CvEntry {
                model: s.spec.to_string(),
                position_mm: s.position_mm,
                orientation_deg: s.orientation_deg,
                parameters: s.parameters,
                chosen: s.spec == chosen.spec,
            })
            .collect(),
        sha256: calibration.sha256.clone(),
        clock: None,
        smoothing: chosen.smoothing,
        sensors: calibration.sensors.clone(),
        f_b_roll_observable: (!calibration.sensors.is_empty())
            .then(|| state.reg.f_b_roll_observable()),
    }
}

/// Each device's clock over the registration and calibration logs.
fn clocks(registration: &Retimed, calibration: &Retimed) -> Option<DeviceClocks> {
    let all: Vec<DeviceClocks> = [registration, calibration]
        .iter()
        .filter_map(|r| r.clocks)
        .collect();
    if all.is_empty() {
        return None;
    }
    let merge = |f: fn(&DeviceClocks) -> Option<ClockSummary>| {
        ClockSummary::merge(&all.iter().filter_map(f).collect::<Vec<_>>())
    };
    Some(DeviceClocks {
        em: merge(|c| c.em),
        reference: merge(|c| c.reference),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The keys of `emcal fit --json` (`interfaces.md`), less `out` and `report` (added by the CLI).
    #[test]
    fn the_report_serializes_to_the_contract_keys() {
        let report = FitReport {
            latency_ms: 80.0,
            latency_estimated: true,
            registration_residual_mm: [0.1, 0.2, 0.3],
            registration_rms_mm: 0.4,
            registration_max_mm: 1.0,
            model: "bernstein:3".into(),
            cv_position_error_mm: 0.2,
            cv_orientation_error_deg: 0.05,
            fit_error_before: ErrorBefore {
                position_mm: f64::NAN,
                orientation_deg: 0.5,
            },
            frames_used: FramesUsed {
                registration: 10,
                fit: 100,
            },
            refine_rounds: 3,
            refine_on: RefineOn::Registration,
            pairing: calibration::Pairing {
                em_tool: "0A".into(),
                ref_tool: "01".into(),
                ref_base: None,
            },
            safety_bound: SafetyBound {
                position_mm: 3.0,
                orientation_deg: 1.0,
            },
            bounds: Aabb {
                min: [-1.0; 3],
                max: [1.0; 3],
            },
            cross_validation: vec![CvEntry {
                model: "bernstein:3".into(),
                position_mm: 0.2,
                orientation_deg: 0.05,
                parameters: 20,
                chosen: true,
            }],
            sha256: "ab".into(),
            clock: None,
            smoothing: Some(0.3),
            sensors: Vec::new(),
            f_b_roll_observable: None,
        };
        let v = serde_json::to_value(&report).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            [
                "box",
                "clock",
                "cross_validation",
                "cv_orientation_error_deg",
                "cv_position_error_mm",
                "fit_error_before",
                "frames_used",
                "latency_estimated",
                "latency_ms",
                "model",
                "pairing",
                "refine_on",
                "refine_rounds",
                "registration_max_mm",
                "registration_residual_mm",
                "registration_rms_mm",
                "safety_bound",
                "sha256",
                "smoothing",
            ]
        );
        assert_eq!(v["smoothing"], 0.3);
        assert_eq!(v["refine_on"], "registration");
        assert!(
            v["fit_error_before"]["position_mm"].is_null(),
            "NaN is null"
        );
        assert_eq!(v["pairing"]["ref_base"], serde_json::Value::Null);
        assert_eq!(
            v["cross_validation"][0],
            serde_json::json!({"model": "bernstein:3", "position_mm": 0.2,
                "orientation_deg": 0.05, "parameters": 20})
        );
        assert_eq!(
            v["box"],
            serde_json::json!({"min": [-1.0, -1.0, -1.0], "max": [1.0, 1.0, 1.0]})
        );
    }
}
