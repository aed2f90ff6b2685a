//! Step 7: the calibration file's content, sealed (checksum filled in, read back through the
//! strict loader so that what is written is what loads).

use emcal_math::PoseJson;
use emcal_math::calibration::{
    self, Calibration, DeviceInfo, FitSummary, RegistrationRecord, RegistrationResidual,
    SensorRecord,
};
use emcal_math::correction::SafetyBound;
use emcal_math::registration::{Registration, SensorKind};

use super::steps::{ChosenModel, Inputs, State};
use crate::logs::LogData;
use crate::{Error, Result};

/// The serial number found in the logs (the first one; a different one in another log is a warning).
pub(super) fn device_serial<'a>(logs: impl Iterator<Item = &'a LogData>) -> Option<String> {
    let mut found: Option<String> = None;
    for log in logs {
        if let Some(s) = &log.serial {
            match &found {
                None => found = Some(s.clone()),
                Some(f) if f != s => tracing::warn!(
                    "{} was recorded on device {s}, another log on {f}",
                    log.path.display()
                ),
                Some(_) => {}
            }
        }
    }
    found
}

/// The calibration body's sensors as the file lists them: none for one 6DOF sensor (the file as it
/// always was), else each with its kind and `F_B`.
pub(super) fn sensors(inputs: &Inputs, state: &State) -> Vec<SensorRecord> {
    if inputs.pairing.em_kind == SensorKind::SixDof && inputs.more.is_empty() {
        return Vec::new();
    }
    let record = |pairing: &crate::pairing::Pairing, reg: &Registration| {
        let r = &reg.residual;
        SensorRecord {
            em_tool: crate::handle::Handle(pairing.em_tool).to_string(),
            kind: pairing.em_kind,
            f_b: PoseJson::from(&reg.f_b),
            f_b_roll_observable: reg.f_b_roll_observable(),
            residual: RegistrationResidual {
                mean_abs_mm: r.mean_abs_mm,
                rms_mm: r.rms_mm,
                max_mm: r.max_mm,
                n: r.n,
            },
        }
    };
    std::iter::once(record(&inputs.pairing, &state.reg))
        .chain(
            inputs
                .more
                .iter()
                .zip(&state.more_regs)
                .map(|(s, reg)| record(&s.pairing, reg)),
        )
        .collect()
}

/// Assembles the calibration file's content and seals it.
pub(super) fn calibration(
    inputs: &Inputs,
    state: &State,
    chosen: &ChosenModel,
    bound: SafetyBound,
) -> Result<Calibration> {
    let ceiling = crate::calibfile::MAX_SAFETY_BOUND;
    if !(bound.position_mm <= ceiling.position_mm
        && bound.orientation_deg <= ceiling.orientation_deg)
    {
        return Err(crate::Error::FitBoundTooLarge {
            position_mm: bound.position_mm,
            orientation_deg: bound.orientation_deg,
        });
    }
    let r = &state.reg.residual;
    let mut draft = Calibration {
        format: calibration::FORMAT.to_string(),
        version: calibration::VERSION,
        model: chosen.model.clone(),
        registration: RegistrationRecord {
            f_a: PoseJson::from(&state.reg.f_a),
            f_b: PoseJson::from(&state.reg.f_b),
            residual: RegistrationResidual {
                mean_abs_mm: r.mean_abs_mm,
                rms_mm: r.rms_mm,
                max_mm: r.max_mm,
                n: r.n,
            },
        },
        latency_ms: state.latency_ms,
        pairing: inputs.pairing.to_record(),
        device: DeviceInfo {
            serial: inputs.serial.clone(),
        },
        safety_bound: bound,
        fit_summary: FitSummary::from_samples(&state.samples, &chosen.model),
        cross_validation: chosen.cv.clone(),
        validation: None,
        expected_error: super::expected::model(&state.samples, chosen),
        sensors: sensors(inputs, state),
        emcal_version: env!("CARGO_PKG_VERSION").to_string(),
        sha256: String::new(),
    };
    draft.version = draft.required_version();
    let text = crate::calibfile::to_text(&draft)?;
    Calibration::from_json(&text).map_err(Error::CalibrationReload)
}
