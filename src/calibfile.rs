//! Calibration files for the commands outside the calibration pipeline (`cmd/proxy.rs`): the
//! library's loader (`emcal_calib::calibfile`) with `anyhow` results, until those commands call
//! the library directly.

use std::path::Path;

use emcal_math::calibration::Calibration;
use emcal_math::correction::Corrector;

/// Reads and checks a calibration file ([`emcal_calib::calibfile::load`]).
pub fn load(path: &Path) -> anyhow::Result<Calibration> {
    Ok(emcal_calib::calibfile::load(path)?)
}

/// The corrector of a calibration ([`emcal_calib::calibfile::corrector`]).
pub fn corrector(calibration: &Calibration, clamp: bool) -> anyhow::Result<Corrector> {
    Ok(emcal_calib::calibfile::corrector(calibration, clamp))
}
