//! What the fit is asked to do.

use std::str::FromStr;

use emcal_math::field::ModelSpec;
use serde::Serialize;

use crate::clock::Timing;
use crate::pairing::PairingChoice;

/// Rounds of alternating registration / field refinement by default.
pub const REFINE_ROUNDS: usize = 3;
/// Half-width of the latency search in the refinement rounds (ms).
pub const REFINE_LATENCY_SPAN_MS: f64 = 10.0;
/// Weight of the orientation residual in the registration (mm per radian): large, so that the
/// orientations determine `R_A`. The linear part of a position distortion is indistinguishable
/// from a rotation of `F_A` in the positions (the position field would absorb either), but not in
/// the orientations: an `R_A` taken from positions leaves an orientation error `R*ᵀ·δ·R*` that
/// depends on the sensor's orientation, which no field of position can represent. (On the default
/// simulated lab: `R_A` error 0.52° with balanced weights, 0.05° with this weight.)
pub const ORIENTATION_WEIGHT_MM_PER_RAD: f64 = 1000.0;

/// Which logs' corrected frames the refinement rounds register on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RefineOn {
    /// The registration and the calibration logs.
    #[default]
    All,
    /// The registration logs only (the calibration logs when there is no registration log).
    Registration,
}

/// The error model to fit: one, or the best of the cross-validation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum ModelChoice {
    /// Cross-validation over the default candidates.
    #[default]
    Auto,
    /// This model.
    Spec(ModelSpec),
}

impl FromStr for ModelChoice {
    type Err = String;

    /// `auto` or a model in `--model` syntax (`bernstein:N`, `kdtree`, `kdtree:key=value,...`).
    fn from_str(s: &str) -> Result<ModelChoice, String> {
        if s == "auto" {
            return Ok(ModelChoice::Auto);
        }
        s.parse::<ModelSpec>()
            .map(ModelChoice::Spec)
            .map_err(|e| format!("{e} (or auto)"))
    }
}

/// What the fit is asked to do.
#[derive(Clone, Debug)]
pub struct FitOptions {
    /// The model.
    pub model: ModelChoice,
    /// Fixed latency (ms), or estimate it.
    pub latency_ms: Option<f64>,
    /// Explicit tool handles (the others are auto-paired).
    pub pairing: PairingChoice,
    /// Whether to compute the report's numbers ([`FitPlots`]: slices, held-out errors).
    pub plots: bool,
    /// Rounds of alternating registration / field refinement (0: the paper's one pass).
    pub refine_rounds: usize,
    /// The logs the refinement rounds register on.
    pub refine_on: RefineOn,
    /// Frame times from the devices' clocks or the host's arrivals.
    pub timing: Timing,
    /// The Bernstein smoothness weight (`FitOptions::smoothing` of emcal-math), or `None`: chosen
    /// by cross-validation among `emcal_math::field::SMOOTHING_CANDIDATES`.
    pub smoothing: Option<f64>,
    /// `F_B` of an earlier registration of the same body in a field without orientation-dependent
    /// errors (`--f-b-from`), or `None`. An orientation-aware model takes `F_B`'s offset along the
    /// coil from it: no data of a field whose error depends on the sensor axis determine that
    /// offset (`emcal_math::field::axis_joint`), and the registration in such a field biases it.
    pub f_b_prior: Option<emcal_math::Pose>,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            model: ModelChoice::Auto,
            latency_ms: None,
            pairing: PairingChoice::default(),
            plots: false,
            refine_rounds: REFINE_ROUNDS,
            refine_on: RefineOn::All,
            timing: Timing::Device,
            smoothing: None,
            f_b_prior: None,
        }
    }
}
