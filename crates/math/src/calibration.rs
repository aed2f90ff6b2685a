//! The calibration file (`interfaces.md` "Calibration file", documented field by field in
//! `calib/README.md`).
//!
//! emcal-math does no I/O: [`Calibration::to_json`] returns the text (pretty JSON, with the checksum
//! filled in) and [`Calibration::from_json`] parses it strictly; the binary reads and writes files.
//!
//! # Checksum
//! `"sha256"` is the SHA-256 (lower-case hex) of the file's canonical form without that field:
//! the JSON parsed to a value, `"sha256"` removed from the top-level object, and written compactly
//! (no whitespace) with the keys of every object sorted by byte order and numbers written as
//! `serde_json` writes them (shortest round-trip form; floats keep a `.0` or exponent). So
//! reformatting or reordering keys keeps a file valid, any change of content does not.
//!
//! # Strict loading
//! Refused, each with an error naming the problem: JSON that ends early ([`Error::CalibrationTruncated`]),
//! a non-finite number (`1e999`, `NaN`, `Infinity`, or `null` where a number must be:
//! [`Error::CalibrationNonFinite`]), a wrong `"format"` ([`Error::CalibrationFormat`]), an unknown
//! `"version"` ([`Error::CalibrationVersion`]), an unknown or missing field or a coefficient count that
//! does not match the degree ([`Error::CalibrationInvalid`]), a missing or wrong checksum
//! ([`Error::CalibrationMissingChecksum`], [`Error::CalibrationChecksum`]).

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::correction::{Corrector, SafetyBound};
use crate::field::{
    Aabb, CvReport, ErrorField, ErrorSample, ExpectedErrorModel, Model, residual_after,
};
use crate::registration::SensorKind;
use crate::{Error, Pose, PoseJson, Result};

/// The `"format"` string of every calibration file.
pub const FORMAT: &str = "emcal-calibration";
/// The file format version of calibrations with a position-only model (what emcal has always
/// written; such files are written and read exactly as before version 2 existed).
pub const VERSION: u32 = 1;
/// The file format version of calibrations with an orientation-aware model
/// (`"type": "bernstein_axis"`, which stores the cone of fitted sensor axes, `calib/README.md`).
/// Version 1 files never hold such a model.
pub const VERSION_2: u32 = 2;
/// The file format version of calibrations with a 5DOF sensor in `sensors`: their rotation errors
/// are taken in the tracker's frame (`calib/README.md`). Version 2 files with a 5DOF sensor took
/// them in the sensor axis's frame, which corrects differently: they are refused (refit them).
pub const VERSION_3: u32 = 3;
/// The file format version of calibrations whose expected error holds the model's leverage
/// (`"expected_error": {"leverage": ...}`, [`crate::field::Leverage`]: the bound widens by
/// `√(1 + h)` at a pose). Older versions never hold one; they still load and bound as before.
pub const VERSION_4: u32 = 4;

/// A calibration: everything the proxy, `correct` and `eval` need, plus the figures of the fit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Always [`FORMAT`] (written by [`Calibration::to_json`] whatever the field holds).
    pub format: String,
    /// [`VERSION`], or [`VERSION_2`] for an orientation-aware model
    /// ([`Calibration::required_version`], written by [`Calibration::to_json`] whatever the field
    /// holds).
    pub version: u32,
    /// The error field.
    pub model: Model,
    /// The registration the errors were measured through.
    pub registration: RegistrationRecord,
    /// The EM tracker's latency behind the reference (ms, > 0 = EM later).
    pub latency_ms: f64,
    /// Which tools were paired.
    pub pairing: Pairing,
    /// The device the calibration was made for.
    pub device: DeviceInfo,
    /// The largest correction applied.
    pub safety_bound: SafetyBound,
    /// What the fit data looked like.
    pub fit_summary: FitSummary,
    /// The cross-validation table and the chosen model.
    pub cross_validation: CvReport,
    /// Figures on held-out validation data, when there were any.
    #[serde(default)]
    pub validation: Option<ValidationSummary>,
    /// The 95 % bound of the remaining error over the box (absent in files written without it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expected_error: Option<ExpectedErrorModel>,
    /// The EM sensors of the calibration body, each with its kind and `F_B` (issue 9 §2-3):
    /// written only for a 5DOF sensor or several sensors (then the file is version 2); absent, the
    /// body has one 6DOF sensor, `pairing.em_tool` with `registration.f_b`. When present, its first
    /// entry is `pairing.em_tool` and `registration.f_b`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sensors: Vec<SensorRecord>,
    /// The version of emcal that wrote the file.
    pub emcal_version: String,
    /// The checksum (module docs); filled by [`Calibration::to_json`].
    pub sha256: String,
}

/// The registration `F_A`, `F_B` (`interfaces.md` "Transforms in files") and its residual.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistrationRecord {
    /// Maps field-generator coordinates into reference coordinates.
    pub f_a: PoseJson,
    /// Maps EM sensor coordinates into the reference tool's.
    pub f_b: PoseJson,
    /// The residual `E_R` on the registration data (`method.md` [30-31]).
    pub residual: RegistrationResidual,
}

/// One EM sensor of the calibration body (`calib/README.md`, "sensors").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorRecord {
    /// Its handle on `/aurora/frames` (two upper-case hex digits).
    pub em_tool: String,
    /// `"6dof"` or `"5dof"`: a 5DOF sensor's position and axis are corrected, its reported roll
    /// kept.
    pub kind: SensorKind,
    /// Maps this sensor's coordinates into the reference tool's.
    pub f_b: PoseJson,
    /// Whether `f_b`'s rotation about the sensor's axis was determined: false for a 5DOF sensor,
    /// whose `f_b` rotation is by convention the smallest taking `ẑ` to its axis.
    pub f_b_roll_observable: bool,
    /// The registration residual of this sensor's frames.
    pub residual: RegistrationResidual,
}

/// Registration residual statistics (mm, field-generator coordinates).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistrationResidual {
    /// Mean `|E_R|` per axis `[x, y, z]`.
    pub mean_abs_mm: [f64; 3],
    /// RMS of `‖E_R‖`.
    pub rms_mm: f64,
    /// Largest `‖E_R‖`.
    pub max_mm: f64,
    /// Number of pose pairs.
    pub n: usize,
}

/// The tool pairing, port handles as two upper-case hex digits.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pairing {
    /// The EM sensor's handle on `/aurora/frames`.
    pub em_tool: String,
    /// The reference tool's handle on `/reference/frames`.
    pub ref_tool: String,
    /// The reference base body fixed to the field generator, if one was used.
    #[serde(default)]
    pub ref_base: Option<String>,
}

/// The device a calibration was made for.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceInfo {
    /// The system serial number from `VER 0`'s `NDI S/N` line, when known.
    #[serde(default)]
    pub serial: Option<String>,
}

/// Mean, RMS and maximum of a magnitude.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ErrorStats {
    /// Mean.
    pub mean: f64,
    /// Root mean square.
    pub rms: f64,
    /// Maximum.
    pub max: f64,
}

impl ErrorStats {
    /// The statistics of `values` (all zero when empty).
    pub fn of(values: impl IntoIterator<Item = f64>) -> ErrorStats {
        let (mut n, mut sum, mut sq, mut max) = (0usize, 0.0, 0.0, 0.0f64);
        for v in values {
            n += 1;
            sum += v;
            sq += v * v;
            max = max.max(v);
        }
        if n == 0 {
            return ErrorStats {
                mean: 0.0,
                rms: 0.0,
                max: 0.0,
            };
        }
        ErrorStats {
            mean: sum / n as f64,
            rms: (sq / n as f64).sqrt(),
            max,
        }
    }
}

/// The fit data: how many frames, where, how large the errors were, and what the model left.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitSummary {
    /// Frames used for the fit.
    pub frames: usize,
    /// The box of the fit data (mm).
    #[serde(rename = "box")]
    pub bounds: Aabb,
    /// Position error magnitude `‖e‖` before correction (mm).
    pub position_error_mm: ErrorStats,
    /// Orientation error magnitude `‖r‖` before correction (degrees).
    pub orientation_error_deg: ErrorStats,
    /// Position error magnitude after correction by the fitted model, on the fit data (mm).
    pub fitted_position_error_mm: ErrorStats,
    /// Orientation error magnitude after correction, on the fit data (degrees).
    pub fitted_orientation_error_deg: ErrorStats,
}

impl FitSummary {
    /// Summarises the fit data and what `model` leaves of their errors.
    pub fn from_samples(samples: &[ErrorSample], model: &Model) -> FitSummary {
        let after: Vec<(f64, f64)> = samples
            .iter()
            .map(|s| residual_after(s, &model.eval_unbounded_axis(&s.p, &s.a)))
            .collect();
        FitSummary {
            frames: samples.len(),
            bounds: *model.bounds(),
            position_error_mm: ErrorStats::of(samples.iter().map(|s| s.e.norm())),
            orientation_error_deg: ErrorStats::of(
                samples.iter().map(|s| residual_after(s, &[0.0; 6]).1),
            ),
            fitted_position_error_mm: ErrorStats::of(after.iter().map(|a| a.0)),
            fitted_orientation_error_deg: ErrorStats::of(after.iter().map(|a| a.1)),
        }
    }
}

/// Mean error magnitude before and after correction, and `100 · (1 − corrected/original)`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Improvement {
    /// Mean magnitude before correction.
    pub original: f64,
    /// Mean magnitude after correction.
    pub corrected: f64,
    /// `100 · (1 − corrected/original)` (0 when `original` is 0).
    pub improvement_pct: f64,
}

impl Improvement {
    /// Builds the figure, computing the percentage.
    pub fn new(original: f64, corrected: f64) -> Improvement {
        let improvement_pct = if original > 0.0 {
            100.0 * (1.0 - corrected / original)
        } else {
            0.0
        };
        Improvement {
            original,
            corrected,
            improvement_pct,
        }
    }
}

/// Figures on validation frames not used for fitting (`method.md` [34]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidationSummary {
    /// Validation frames.
    pub frames: usize,
    /// Of those, frames left uncorrected (outside the box or bound exceeded).
    pub frames_outside: usize,
    /// Position error (mm).
    pub position_error_mm: Improvement,
    /// Orientation error (degrees).
    pub orientation_error_deg: Improvement,
}

impl Calibration {
    /// The file version this calibration needs: [`VERSION_4`] with an expected error that holds
    /// a leverage, [`VERSION_3`] with a 5DOF sensor, [`VERSION_2`] for an orientation-aware model
    /// or a sensors list, else [`VERSION`].
    pub fn required_version(&self) -> u32 {
        if (self.expected_error.as_ref()).is_some_and(|m| m.leverage.is_some()) {
            VERSION_4
        } else if self.sensors.iter().any(|s| s.kind == SensorKind::FiveDof) {
            VERSION_3
        } else if self.model.axes().is_some() || !self.sensors.is_empty() {
            VERSION_2
        } else {
            VERSION
        }
    }

    /// `F_A` as a pose.
    pub fn f_a(&self) -> Result<Pose> {
        self.registration.f_a.to_pose()
    }

    /// `F_B` as a pose.
    pub fn f_b(&self) -> Result<Pose> {
        self.registration.f_b.to_pose()
    }

    /// The kind of the sensor with this handle (two hex digits): from [`Calibration::sensors`],
    /// or 6DOF for the one sensor of a file without them; `None` for a handle not calibrated.
    pub fn sensor_kind(&self, em_tool: &str) -> Option<SensorKind> {
        if self.sensors.is_empty() {
            return (self.pairing.em_tool == em_tool).then_some(SensorKind::SixDof);
        }
        self.sensors
            .iter()
            .find(|s| s.em_tool == em_tool)
            .map(|s| s.kind)
    }

    /// The corrector of this calibration (passes poses outside the box unchanged).
    pub fn corrector(&self) -> Corrector {
        Corrector::new(self.model.clone(), self.safety_bound)
    }

    /// Checks what the schema cannot: finite numbers, unit quaternions, handle syntax, bounds.
    pub fn validate(&self) -> Result<()> {
        let invalid = |message: String| Error::CalibrationInvalid { message };
        let value = serde_json::to_value(self).map_err(|e| invalid(e.to_string()))?;
        if let Some(path) = find_null_number(&value, "") {
            return Err(Error::CalibrationNonFinite {
                detail: format!("{path} is not a finite number"),
            });
        }
        self.f_a()
            .map_err(|e| invalid(format!("registration.f_a: {e}")))?;
        self.f_b()
            .map_err(|e| invalid(format!("registration.f_b: {e}")))?;
        let handles = [
            ("pairing.em_tool", Some(&self.pairing.em_tool)),
            ("pairing.ref_tool", Some(&self.pairing.ref_tool)),
            ("pairing.ref_base", self.pairing.ref_base.as_ref()),
        ];
        for (what, h) in handles {
            if let Some(h) = h
                && !(h.len() == 2
                    && h.bytes()
                        .all(|b| b.is_ascii_digit() || (b'A'..=b'F').contains(&b)))
            {
                return Err(invalid(format!(
                    "{what} {h:?} is not two upper-case hex digits"
                )));
            }
        }
        let b = &self.safety_bound;
        if !(b.position_mm >= 0.0 && b.orientation_deg >= 0.0) {
            return Err(invalid(format!("safety_bound {b:?} must be ≥ 0")));
        }
        if let Some(m) = &self.expected_error {
            m.validate()
                .map_err(|e| invalid(format!("expected_error: {e}")))?;
        }
        self.validate_sensors()
    }

    /// The checks of [`Calibration::sensors`]: handles, unit quaternions, no handle twice, the
    /// first one the pairing's with the registration's `F_B`, and roll observable for 6DOF only.
    fn validate_sensors(&self) -> Result<()> {
        let invalid = |message: String| Error::CalibrationInvalid { message };
        for (i, s) in self.sensors.iter().enumerate() {
            if !(s.em_tool.len() == 2
                && s.em_tool
                    .bytes()
                    .all(|b| b.is_ascii_digit() || (b'A'..=b'F').contains(&b)))
            {
                return Err(invalid(format!(
                    "sensors[{i}].em_tool {:?} is not two upper-case hex digits",
                    s.em_tool
                )));
            }
            s.f_b
                .to_pose()
                .map_err(|e| invalid(format!("sensors[{i}].f_b: {e}")))?;
            if s.f_b_roll_observable != (s.kind == SensorKind::SixDof) {
                return Err(invalid(format!(
                    "sensors[{i}]: f_b_roll_observable must be {} for a {} sensor",
                    s.kind == SensorKind::SixDof,
                    s.kind
                )));
            }
            if self.sensors[..i].iter().any(|o| o.em_tool == s.em_tool) {
                return Err(invalid(format!("sensors: {} appears twice", s.em_tool)));
            }
        }
        if let Some(first) = self.sensors.first()
            && (first.em_tool != self.pairing.em_tool || first.f_b != self.registration.f_b)
        {
            return Err(invalid(
                "sensors[0] must be pairing.em_tool with registration.f_b".into(),
            ));
        }
        Ok(())
    }

    /// The file text: pretty JSON with `format`, `version` and `sha256` filled in. Call
    /// [`Calibration::validate`] first (or use [`Calibration::try_to_json`]): a non-finite number is
    /// written as `null`, which [`Calibration::from_json`] refuses.
    pub fn to_json(&self) -> String {
        let mut value = serde_json::to_value(self).unwrap_or(Value::Null);
        if let Value::Object(map) = &mut value {
            map.insert("format".into(), Value::from(FORMAT));
            map.insert("version".into(), Value::from(self.required_version()));
            map.remove("sha256");
            let sum = checksum(&Value::Object(map.clone()));
            map.insert("sha256".into(), Value::from(sum));
        }
        serde_json::to_string_pretty(&value).unwrap_or_default() + "\n"
    }

    /// [`Calibration::validate`], then [`Calibration::to_json`].
    pub fn try_to_json(&self) -> Result<String> {
        self.validate()?;
        Ok(self.to_json())
    }

    /// Parses a calibration file strictly (module docs).
    pub fn from_json(text: &str) -> Result<Calibration> {
        let value: Value =
            serde_json::from_str(text).map_err(|e| classify_parse_error(text, &e))?;
        let Value::Object(map) = &value else {
            return Err(Error::CalibrationFormat {
                found: "not a JSON object".into(),
            });
        };
        match map.get("format") {
            Some(Value::String(f)) if f == FORMAT => {}
            Some(v) => {
                return Err(Error::CalibrationFormat {
                    found: v.to_string(),
                });
            }
            None => {
                return Err(Error::CalibrationFormat {
                    found: "missing".into(),
                });
            }
        }
        match map.get("version") {
            Some(v)
                if (u64::from(VERSION)..=u64::from(VERSION_4))
                    .contains(&v.as_u64().unwrap_or(0)) => {}
            Some(v) => {
                return Err(Error::CalibrationVersion {
                    found: v.to_string(),
                    supported: VERSION_4,
                });
            }
            None => {
                return Err(Error::CalibrationVersion {
                    found: "missing".into(),
                    supported: VERSION_4,
                });
            }
        }
        let stored = match map.get("sha256") {
            Some(Value::String(s)) => s.clone(),
            Some(v) => {
                return Err(Error::CalibrationChecksum {
                    stored: v.to_string(),
                    computed: checksum_without(map),
                });
            }
            None => return Err(Error::CalibrationMissingChecksum),
        };
        let calibration: Calibration = serde_json::from_value(value.clone()).map_err(|e| {
            let message = e.to_string();
            if message.contains("invalid type: null") {
                Error::CalibrationNonFinite { detail: message }
            } else {
                Error::CalibrationInvalid { message }
            }
        })?;
        calibration.validate()?;
        if calibration.version == VERSION_2 && calibration.required_version() == VERSION_3 {
            return Err(Error::CalibrationInvalid {
                message: "a version 2 file with a 5DOF sensor took its rotation errors in the \
                          sensor axis's frame; since version 3 they are in the tracker's frame and \
                          correct differently: refit it with this emcal"
                    .into(),
            });
        }
        if calibration.version != calibration.required_version() {
            return Err(Error::CalibrationInvalid {
                message: format!(
                    "a {} model{} is stored in version {} files, this one says version {}",
                    calibration.model.spec(),
                    if calibration.sensors.is_empty() {
                        ""
                    } else {
                        " with a sensors list"
                    },
                    calibration.required_version(),
                    calibration.version
                ),
            });
        }
        let computed = checksum_without(map);
        if stored != computed {
            return Err(Error::CalibrationChecksum { stored, computed });
        }
        Ok(calibration)
    }
}

fn checksum_without(map: &serde_json::Map<String, Value>) -> String {
    let mut m = map.clone();
    m.remove("sha256");
    checksum(&Value::Object(m))
}

/// SHA-256 (lower-case hex) of the canonical form of `value` (module docs).
pub fn checksum(value: &Value) -> String {
    let mut text = String::new();
    canonical(value, &mut text);
    let digest = Sha256::digest(text.as_bytes());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `value` compactly with every object's keys sorted.
pub fn canonical(value: &Value, out: &mut String) {
    match value {
        Value::Object(map) => {
            let mut keys: Vec<&String> = map.keys().collect();
            keys.sort();
            out.push('{');
            for (i, k) in keys.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&Value::String((*k).clone()).to_string());
                out.push(':');
                if let Some(v) = map.get(*k) {
                    canonical(v, out);
                }
            }
            out.push('}');
        }
        Value::Array(items) => {
            out.push('[');
            for (i, v) in items.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                canonical(v, out);
            }
            out.push(']');
        }
        other => out.push_str(&other.to_string()),
    }
}

/// The path of a `null` that stands where the schema has a number (NaN written by serde_json).
/// Only the optional fields may be `null`.
fn find_null_number(value: &Value, path: &str) -> Option<String> {
    const NULLABLE: [&str; 3] = ["validation", "ref_base", "serial"];
    match value {
        Value::Null => Some(path.to_string()),
        Value::Object(map) => map.iter().find_map(|(k, v)| {
            if v.is_null() && NULLABLE.contains(&k.as_str()) {
                None
            } else {
                find_null_number(v, &format!("{path}.{k}"))
            }
        }),
        Value::Array(items) => items
            .iter()
            .enumerate()
            .find_map(|(i, v)| find_null_number(v, &format!("{path}[{i}]"))),
        _ => None,
    }
}

fn classify_parse_error(text: &str, e: &serde_json::Error) -> Error {
    if e.is_eof() {
        return Error::CalibrationTruncated {
            line: e.line(),
            column: e.column(),
        };
    }
    let message = e.to_string();
    if message.contains("number out of range") {
        return Error::CalibrationNonFinite { detail: message };
    }
    // NaN / Infinity are not JSON; say so rather than "expected value".
    let near = text
        .lines()
        .nth(e.line().saturating_sub(1))
        .map(|l| {
            let start = e.column().saturating_sub(3);
            l.char_indices()
                .filter(|(i, _)| *i >= start)
                .map(|(_, c)| c)
                .take(12)
                .collect::<String>()
        })
        .unwrap_or_default();
    if near.contains("NaN") || near.contains("Infinity") || near.contains("inf") {
        return Error::CalibrationNonFinite { detail: message };
    }
    Error::CalibrationInvalid { message }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::test_fields::{quadratic, samples};
    use crate::field::{FitOptions, ModelSpec, cross_validate, fit_model};
    use serde_json::json;

    fn example(spec: &str) -> Calibration {
        let s = samples(300, 41, 0.01, quadratic);
        let spec: ModelSpec = spec.parse().unwrap();
        let model = fit_model(&spec, &s, &FitOptions::default()).unwrap();
        let cv = cross_validate(&s, &[ModelSpec::Bernstein { degree: 1 }, spec], 5).unwrap();
        Calibration {
            format: FORMAT.into(),
            version: VERSION,
            fit_summary: FitSummary::from_samples(&s, &model),
            model,
            registration: RegistrationRecord {
                f_a: PoseJson {
                    q: [0.5, 0.5, -0.5, 0.5],
                    t: [100.25, -3.0, 712.125],
                },
                f_b: PoseJson {
                    q: [1.0, 0.0, 0.0, 0.0],
                    t: [0.1, 20.0, -5.0],
                },
                residual: RegistrationResidual {
                    mean_abs_mm: [0.43, 0.65, 0.84],
                    rms_mm: 1.1,
                    max_mm: 3.2,
                    n: 1500,
                },
            },
            latency_ms: 80.123456789,
            pairing: Pairing {
                em_tool: "0A".into(),
                ref_tool: "01".into(),
                ref_base: None,
            },
            device: DeviceInfo {
                serial: Some("P6-01234".into()),
            },
            safety_bound: SafetyBound::from_samples(&s),
            cross_validation: cv,
            validation: Some(ValidationSummary {
                frames: 1064,
                frames_outside: 3,
                position_error_mm: Improvement::new(2.22, 0.19),
                orientation_error_deg: Improvement::new(0.64, 0.05),
            }),
            expected_error: None,
            sensors: Vec::new(),
            emcal_version: "0.1.0".into(),
            sha256: String::new(),
        }
    }

    fn text_of(v: &Value) -> String {
        serde_json::to_string_pretty(v).unwrap()
    }

    fn value(c: &Calibration) -> Value {
        serde_json::from_str(&c.to_json()).unwrap()
    }

    #[test]
    fn round_trip() {
        for spec in ["bernstein:3", "kdtree:min_points=20"] {
            let c = example(spec);
            let text = c.to_json();
            let back = Calibration::from_json(&text).unwrap();
            let mut expected = c.clone();
            expected.sha256 = back.sha256.clone();
            assert_eq!(back, expected);
            assert_eq!(back.sha256.len(), 64);
            assert_eq!(back.to_json(), text, "writing again gives the same text");
        }
    }

    #[test]
    fn reformatting_keeps_the_checksum_valid() {
        let v = value(&example("bernstein:2"));
        // Compact, and with keys in another order (serde_json's map sorts; write by hand reversed).
        Calibration::from_json(&v.to_string()).unwrap();
        let Value::Object(map) = &v else { panic!() };
        let mut reversed = String::from("{");
        for (i, (k, val)) in map.iter().rev().enumerate() {
            if i > 0 {
                reversed.push(',');
            }
            reversed.push_str(&format!("{}: {}", Value::from(k.as_str()), val));
        }
        reversed.push('}');
        Calibration::from_json(&reversed).unwrap();
    }

    #[test]
    fn refuses_unknown_fields() {
        let mut v = value(&example("bernstein:2"));
        v["extra"] = json!(1);
        let err = Calibration::from_json(&text_of(&v)).unwrap_err();
        assert!(
            matches!(&err, Error::CalibrationInvalid { message } if message.contains("unknown field `extra`")),
            "{err}"
        );
        let mut v = value(&example("bernstein:2"));
        v["pairing"]["em_port"] = json!("0B");
        let err = Calibration::from_json(&text_of(&v))
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown field `em_port`"), "{err}");
    }

    #[test]
    fn refuses_missing_fields() {
        let mut v = value(&example("bernstein:2"));
        v.as_object_mut().unwrap().remove("latency_ms");
        let err = Calibration::from_json(&text_of(&v))
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing field `latency_ms`"), "{err}");
        let mut v = value(&example("bernstein:2"));
        v["model"].as_object_mut().unwrap().remove("rotation");
        let err = Calibration::from_json(&text_of(&v))
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing field `rotation`"), "{err}");
    }

    #[test]
    fn refuses_wrong_coefficient_count() {
        let mut v = value(&example("bernstein:3"));
        v["model"]["position"].as_array_mut().unwrap().pop();
        let err = Calibration::from_json(&text_of(&v))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("degree 3 needs (N+1)³ = 64 position coefficients, found 63"),
            "{err}"
        );
        let mut v = value(&example("bernstein:3"));
        v["model"]["degree"] = json!(4);
        let err = Calibration::from_json(&text_of(&v))
            .unwrap_err()
            .to_string();
        assert!(err.contains("degree 4 needs (N+1)³ = 125"), "{err}");
    }

    #[test]
    fn refuses_non_finite_numbers() {
        let c = example("bernstein:2");
        let text = c.to_json();
        let needle = "\"latency_ms\": 80.123456789";
        assert!(text.contains(needle));
        for bad in ["1e999", "NaN", "Infinity", "-Infinity", "null"] {
            let t = text.replace(needle, &format!("\"latency_ms\": {bad}"));
            let err = Calibration::from_json(&t).unwrap_err();
            assert!(
                matches!(err, Error::CalibrationNonFinite { .. }),
                "{bad}: {err}"
            );
        }
        // A NaN in memory is written as null and refused by validate and on loading.
        let mut c = example("bernstein:2");
        c.safety_bound.position_mm = f64::NAN;
        assert!(matches!(
            c.try_to_json(),
            Err(Error::CalibrationNonFinite { .. })
        ));
        assert!(matches!(
            Calibration::from_json(&c.to_json()),
            Err(Error::CalibrationNonFinite { .. })
        ));
    }

    #[test]
    fn refuses_unknown_version_and_wrong_format() {
        for (version, shown) in [
            (json!(5), "5"),
            (json!(0), "0"),
            (json!("1"), "\"1\""),
            (json!(1.5), "1.5"),
        ] {
            let mut v = value(&example("bernstein:2"));
            v["version"] = version;
            let err = Calibration::from_json(&text_of(&v)).unwrap_err();
            assert!(
                matches!(&err, Error::CalibrationVersion { found, .. } if found == shown),
                "{err}"
            );
        }
        let mut v = value(&example("bernstein:2"));
        v["format"] = json!("emcal-calib");
        let err = Calibration::from_json(&text_of(&v)).unwrap_err();
        assert!(matches!(err, Error::CalibrationFormat { .. }), "{err}");
        assert!(err.to_string().contains("emcal-calib"));
        let mut v = value(&example("bernstein:2"));
        v.as_object_mut().unwrap().remove("format");
        assert!(matches!(
            Calibration::from_json(&text_of(&v)),
            Err(Error::CalibrationFormat { .. })
        ));
    }

    fn axis_example() -> Calibration {
        use crate::field::test_fields::{axis_samples, oriented};
        let s = axis_samples(800, 42, 30.0, 0.01, oriented);
        let spec: ModelSpec = "bernstein:2+axis:1".parse().unwrap();
        let model = fit_model(&spec, &s, &FitOptions::default()).unwrap();
        let cv = cross_validate(&s, &[ModelSpec::Bernstein { degree: 1 }, spec], 5).unwrap();
        Calibration {
            version: VERSION_2,
            fit_summary: FitSummary::from_samples(&s, &model),
            model,
            safety_bound: SafetyBound::from_samples(&s),
            cross_validation: cv,
            ..example("bernstein:1")
        }
    }

    #[test]
    fn sensor_lists_are_version_2_files_version_3_with_a_5dof_sensor_and_are_checked() {
        let plain = example("bernstein:2");
        assert_eq!(plain.sensor_kind("0A"), Some(SensorKind::SixDof));
        assert_eq!(plain.sensor_kind("0B"), None);
        assert!(!plain.to_json().contains("sensors"));
        let mut c = plain.clone();
        let residual = c.registration.residual;
        c.sensors = vec![
            SensorRecord {
                em_tool: "0A".into(),
                kind: SensorKind::FiveDof,
                f_b: c.registration.f_b,
                f_b_roll_observable: false,
                residual,
            },
            SensorRecord {
                em_tool: "0B".into(),
                kind: SensorKind::SixDof,
                f_b: PoseJson {
                    q: [0.0, 1.0, 0.0, 0.0],
                    t: [1.0, 2.0, 3.0],
                },
                f_b_roll_observable: true,
                residual,
            },
        ];
        assert_eq!(c.required_version(), VERSION_3);
        let text = c.to_json();
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["version"], 3);
        // A version 2 file with a 5DOF sensor (its rotation errors in the axis frame) is refused.
        let mut v2 = v.clone();
        v2["version"] = json!(2);
        let err = Calibration::from_json(&text_of(&v2))
            .unwrap_err()
            .to_string();
        assert!(err.contains("refit"), "{err}");
        // 6DOF sensors only: version 2.
        let mut six = c.clone();
        six.sensors[0].kind = SensorKind::SixDof;
        six.sensors[0].f_b_roll_observable = true;
        assert_eq!(six.required_version(), VERSION_2);
        assert_eq!(
            Calibration::from_json(&six.to_json()).unwrap().sensors,
            six.sensors
        );
        assert_eq!(v["sensors"][0]["kind"], "5dof");
        assert_eq!(v["sensors"][1]["kind"], "6dof");
        assert_eq!(v["sensors"][0]["f_b_roll_observable"], false);
        let back = Calibration::from_json(&text).unwrap();
        assert_eq!(back.sensors, c.sensors);
        assert_eq!(back.sensor_kind("0A"), Some(SensorKind::FiveDof));
        assert_eq!(back.sensor_kind("0B"), Some(SensorKind::SixDof));
        assert_eq!(back.sensor_kind("0C"), None);
        // A sensors list in a version 1 file is refused.
        let mut v1 = v.clone();
        v1["version"] = json!(1);
        assert!(Calibration::from_json(&text_of(&v1)).is_err());
        let refused = |f: &dyn Fn(&mut Calibration)| {
            let mut bad = c.clone();
            f(&mut bad);
            assert!(
                matches!(bad.validate(), Err(Error::CalibrationInvalid { .. })),
                "{:?}",
                bad.sensors
            );
        };
        refused(&|b| b.sensors[0].f_b_roll_observable = true);
        refused(&|b| b.sensors[1].em_tool = "0A".into());
        refused(&|b| b.sensors[1].em_tool = "0b".into());
        refused(&|b| b.sensors.swap(0, 1));
        refused(&|b| b.sensors[1].f_b.q = [0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn an_expected_error_with_a_leverage_is_a_version_4_file_and_older_files_bound_as_before() {
        use crate::field::test_fields::{axis_samples, oriented};
        use crate::field::{AxisModelSpec, ErrorField as _, ExpectedErrorModel, Leverage};
        let s = axis_samples(800, 42, 30.0, 0.01, oriented);
        let mut c = axis_example();
        let bounds = *c.model.bounds();
        let positions: Vec<_> = s.iter().map(|x| x.p).collect();
        let axes: Vec<_> = s.iter().map(|x| x.a).collect();
        let res: Vec<f64> = (0..s.len()).map(|i| 0.1 + 0.01 * (i % 7) as f64).collect();
        // Without a leverage (as every file before version 4): version 2, the corners' bound.
        c.expected_error =
            Some(ExpectedErrorModel::fit(&bounds, &positions, &res, &res, 0.95).unwrap());
        assert_eq!(c.required_version(), VERSION_2);
        let back = Calibration::from_json(&c.to_json()).unwrap();
        let old = back.expected_error.unwrap();
        assert!(old.leverage.is_none());
        assert!(!c.to_json().contains("leverage"));
        assert_eq!(old.eval_pose(&s[0].p, &s[0].a), old.eval(&s[0].p));
        // With one: version 4, read back equal, wider at an axis the samples never had.
        let spec = AxisModelSpec {
            degree: 2,
            axis_degree: 1,
        };
        let leverage = Leverage::of_fit(spec, &s, &FitOptions::default()).unwrap();
        let with = ExpectedErrorModel::fit_with_leverage(
            &bounds,
            &positions,
            &axes,
            &res,
            &res,
            0.95,
            Some(leverage),
        )
        .unwrap();
        c.expected_error = Some(with);
        assert_eq!(c.required_version(), VERSION_4);
        let text = c.to_json();
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["version"], 4);
        let back = Calibration::from_json(&text).unwrap();
        assert_eq!(back.expected_error, c.expected_error);
        let m = back.expected_error.unwrap();
        let (near, away) = (
            m.eval_pose(&s[0].p, &s[0].a),
            m.eval_pose(&s[0].p, &-s[0].a),
        );
        assert!(
            away.position_mm > 1.5 * near.position_mm,
            "{near:?} {away:?}"
        );
        // A leverage in a file of an older version is refused.
        let mut v2 = v.clone();
        v2["version"] = json!(2);
        v2["sha256"] = json!(checksum_without(v2.as_object().unwrap()));
        assert!(Calibration::from_json(&text_of(&v2)).is_err());
    }

    #[test]
    fn axis_models_are_version_2_files() {
        let c = axis_example();
        assert_eq!(c.required_version(), VERSION_2);
        let text = c.to_json();
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["version"], 2);
        assert_eq!(v["model"]["type"], "bernstein_axis");
        assert_eq!(v["model"]["axes"]["mean"].as_array().unwrap().len(), 3);
        assert!(v["model"]["axes"]["max_angle_deg"].as_f64().unwrap() > 25.0);
        let back = Calibration::from_json(&text).unwrap();
        assert_eq!(back.model, c.model);
        assert_eq!(back.to_json(), text);
        // Even with the version field of the struct wrong, the file says 2.
        let mut wrong = c.clone();
        wrong.version = VERSION;
        assert_eq!(wrong.to_json(), text);
        // A version 1 file cannot hold an axis model, a version 2 file must.
        let mut v1 = v.clone();
        v1["version"] = json!(1);
        v1["sha256"] = json!(checksum_without(v1.as_object().unwrap()));
        let err = Calibration::from_json(&text_of(&v1)).unwrap_err();
        assert!(err.to_string().contains("version 2"), "{err}");
        let mut p2 = value(&example("bernstein:2"));
        assert_eq!(p2["version"], 1);
        p2["version"] = json!(2);
        p2["sha256"] = json!(checksum_without(p2.as_object().unwrap()));
        let err = Calibration::from_json(&text_of(&p2)).unwrap_err();
        assert!(matches!(err, Error::CalibrationInvalid { .. }), "{err}");
        // The corrector reads the axis: outside the cone, frames pass raw.
        let corrector = back.corrector();
        assert!(corrector.model.axes().is_some());
    }

    #[test]
    fn refuses_bad_or_missing_checksum() {
        let c = example("bernstein:2");
        let text = c.to_json();
        let altered = text.replace(
            "\"latency_ms\": 80.123456789",
            "\"latency_ms\": 80.123456788",
        );
        let err = Calibration::from_json(&altered).unwrap_err();
        assert!(matches!(err, Error::CalibrationChecksum { .. }), "{err}");
        assert!(err.to_string().contains("checksum mismatch"));
        let mut v = value(&c);
        v.as_object_mut().unwrap().remove("sha256");
        assert!(matches!(
            Calibration::from_json(&text_of(&v)),
            Err(Error::CalibrationMissingChecksum)
        ));
        let mut v = value(&c);
        v["sha256"] = json!(12);
        assert!(matches!(
            Calibration::from_json(&text_of(&v)),
            Err(Error::CalibrationChecksum { .. })
        ));
    }

    #[test]
    fn refuses_truncated_json() {
        let text = example("bernstein:2").to_json();
        for cut in [1, text.len() / 3, text.len() - 3] {
            let err = Calibration::from_json(&text[..cut]).unwrap_err();
            assert!(
                matches!(err, Error::CalibrationTruncated { .. }),
                "cut {cut}: {err}"
            );
        }
    }

    #[test]
    fn refuses_bad_handles() {
        let mut c = example("bernstein:2");
        c.pairing.em_tool = "0a".into();
        let err = Calibration::from_json(&c.to_json())
            .unwrap_err()
            .to_string();
        assert!(err.contains("pairing.em_tool"), "{err}");
    }

    #[test]
    fn canonical_form_is_sorted_and_compact() {
        let v = json!({"b": [1, 2.5, "x"], "a": {"d": null, "c": true}});
        let mut s = String::new();
        canonical(&v, &mut s);
        assert_eq!(s, r#"{"a":{"c":true,"d":null},"b":[1,2.5,"x"]}"#);
    }
}
