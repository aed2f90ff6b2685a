//! Step 7 (beyond the paper): the expected error of the calibration file, fitted on the chosen
//! model's held-out residuals ([`super::steps::held_out_residuals`], the cross-validation's own
//! folds) over the model's box ([`emcal_math::field::expected`]).

use emcal_math::field::expected::DEFAULT_COVERAGE;
use emcal_math::field::{ErrorField as _, ErrorSample, ExpectedErrorModel};
use nalgebra::Point3;

use super::steps::ChosenModel;

/// The 95 % bound of the remaining error, or `None` (with a warning) when it cannot be fitted
/// (too few held-out residuals): the calibration is then written without it.
pub(super) fn model(samples: &[ErrorSample], chosen: &ChosenModel) -> Option<ExpectedErrorModel> {
    let positions: Vec<Point3<f64>> = samples.iter().map(|s| s.p).collect();
    let (pos, rot) = &chosen.held_out;
    match ExpectedErrorModel::fit(
        chosen.model.bounds(),
        &positions,
        pos,
        rot,
        DEFAULT_COVERAGE,
    ) {
        Ok(m) => Some(m),
        Err(e) => {
            tracing::warn!("no expected error in the calibration: {e}");
            None
        }
    }
}
