//! Calibration files on disk: strict loading with errors that name the file and the problem, and
//! atomic saving (a crash never leaves half a calibration where a good one was). The format and
//! its checks are `emcal_math::calibration` (`interfaces.md`, "Calibration file").

use std::io::Write as _;
use std::path::Path;

use emcal_math::Pose;
use emcal_math::calibration::Calibration;
use emcal_math::correction::{Corrector, SafetyBound};
use emcal_proxy::policy::Selection;

use crate::pairing::Pairing;
use crate::{Error, Result};

/// Reads and checks a calibration file: the format, and that its handles and transforms are usable
/// (so that nothing fails later per frame).
pub fn load(path: &Path) -> Result<Calibration> {
    load_with_text(path).map(|(c, _)| c)
}

/// The largest `safety_bound` a file may carry. An Aurora's distortion near metal reaches some
/// 10 mm and a few degrees; a fit's bound is 1.5× the largest error seen plus a margin. A bound
/// past 50 mm or 30° would let the proxy move a pose by more than any honest calibration measures:
/// it means a corrupted or hand-edited file, refused at load.
pub const MAX_SAFETY_BOUND: SafetyBound = SafetyBound {
    position_mm: 50.0,
    orientation_deg: 30.0,
};

/// [`load`], returning the exact text it checked too: the file is read once, so what a caller
/// logs is what it uses.
pub fn load_with_text(path: &Path) -> Result<(Calibration, String)> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::ReadCalibration {
        path: path.to_path_buf(),
        source,
    })?;
    let calibration = load_text(path, &text)?;
    Ok((calibration, text))
}

/// The checks of [`load`] on a text already read from `path` (named in the errors).
pub fn load_text(path: &Path, text: &str) -> Result<Calibration> {
    let in_file = |source: Error| Error::CalibrationFile {
        path: path.to_path_buf(),
        source: Box::new(source),
    };
    let calibration = Calibration::from_json(text).map_err(|e| in_file(e.into()))?;
    pairing(&calibration).map_err(in_file)?;
    registration(&calibration).map_err(in_file)?;
    let b = calibration.safety_bound;
    if b.position_mm > MAX_SAFETY_BOUND.position_mm
        || b.orientation_deg > MAX_SAFETY_BOUND.orientation_deg
    {
        return Err(in_file(Error::SafetyBoundTooLarge {
            position_mm: b.position_mm,
            orientation_deg: b.orientation_deg,
        }));
    }
    Ok(calibration)
}

/// The file text of a calibration (validated, checksum filled in).
pub fn to_text(calibration: &Calibration) -> Result<String> {
    calibration
        .try_to_json()
        .map_err(Error::CalibrationUnwritable)
}

/// Writes a calibration file atomically: a temporary file beside it, then a rename.
pub fn save(path: &Path, calibration: &Calibration) -> Result<()> {
    let text = to_text(calibration)?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path.file_name().ok_or_else(|| Error::NotAFileName {
        path: path.to_path_buf(),
    })?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(text.as_bytes())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    };
    write().map_err(|source| {
        let _ = std::fs::remove_file(&tmp);
        Error::WriteCalibration {
            path: path.to_path_buf(),
            source,
        }
    })
}

/// The corrector of a calibration (`clamp`: outside the box, correct at the nearest point).
pub fn corrector(calibration: &Calibration, clamp: bool) -> Corrector {
    calibration.corrector().with_clamp_outside(clamp)
}

/// `(F_A, F_B)` of a calibration.
pub fn registration(calibration: &Calibration) -> Result<(Pose, Pose)> {
    let field = |field: &'static str| move |source| Error::CalibrationField { field, source };
    let f_a = calibration.f_a().map_err(field("registration.f_a"))?;
    let f_b = calibration.f_b().map_err(field("registration.f_b"))?;
    Ok((f_a, f_b))
}

/// `F_B` of the EM sensor with this handle: its entry in the calibration's `sensors`, or the
/// registration's `F_B` for a handle not listed (the one sensor of a file without the list; other
/// sensors in the same field are corrected with the same model, and evaluated through it).
pub fn f_b_of(calibration: &Calibration, em_tool: u8) -> Result<Pose> {
    let handle = crate::handle::Handle(em_tool).to_string();
    match calibration.sensors.iter().find(|s| s.em_tool == handle) {
        Some(s) => s.f_b.to_pose().map_err(|source| Error::CalibrationField {
            field: "sensors.f_b",
            source,
        }),
        None => registration(calibration).map(|(_, f_b)| f_b),
    }
}

/// Which tools to correct (`tools`; empty: every ok tool) and the sensor kinds `calibration` knows
/// (the one [`Selection`] of the proxy and `emcal correct`): its 5DOF sensors are corrected by
/// position and axis, their reported roll kept; its 6DOF ones by the whole pose; any other handle
/// by its indicator value ([`Selection::kind`]), with its axis corrected only when every sensor
/// the calibration names is 5DOF (then its rotation errors are in the tracker's frame).
pub fn selection(calibration: Option<&Calibration>, tools: Vec<u8>) -> Selection {
    use emcal_math::registration::SensorKind;
    let selection = Selection::new(tools);
    match calibration {
        Some(c) => {
            let six = sensor_handles(c, SensorKind::SixDof);
            selection
                .with_axis_for_unnamed(six.is_empty())
                .with_five_dof(sensor_handles(c, SensorKind::FiveDof))
                .with_six_dof(six)
        }
        None => selection,
    }
}

/// The handles a calibration lists as sensors of `kind`; a file without `sensors` (version 1) has
/// one 6DOF sensor, the pairing's EM tool.
fn sensor_handles(
    calibration: &Calibration,
    kind: emcal_math::registration::SensorKind,
) -> Vec<u8> {
    let parse = |h: &str| crate::handle::parse_handle(h).ok();
    if calibration.sensors.is_empty() {
        let six = kind == emcal_math::registration::SensorKind::SixDof;
        return six
            .then(|| parse(&calibration.pairing.em_tool))
            .flatten()
            .into_iter()
            .collect();
    }
    calibration
        .sensors
        .iter()
        .filter(|s| s.kind == kind)
        .filter_map(|s| parse(&s.em_tool))
        .collect()
}

/// The stored tool pairing.
pub fn pairing(calibration: &Calibration) -> Result<Pairing> {
    Pairing::from_record(&calibration.pairing)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> Calibration {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../calib/example-default-seed1.json"
        );
        load(Path::new(path)).expect("the example calibration loads")
    }

    /// Finding 10 of the reliability issue: a bound past the ceiling is refused at load.
    #[test]
    fn a_safety_bound_past_the_ceiling_is_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        for (mm, deg) in [(1e6, 1.0), (1.0, 90.0)] {
            let mut c = example();
            c.safety_bound = SafetyBound {
                position_mm: mm,
                orientation_deg: deg,
            };
            let path = dir.path().join("big.json");
            save(&path, &c).expect("the format itself allows it");
            let err = load(&path).expect_err("refused");
            let Error::CalibrationFile { source, .. } = err else {
                panic!("{err:?}");
            };
            assert!(
                matches!(*source, Error::SafetyBoundTooLarge { .. }),
                "{source:?}"
            );
        }
    }

    /// Finding 10: the text returned is the text checked (one read), byte for byte.
    #[test]
    fn load_with_text_returns_the_file_read() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("c.json");
        save(&path, &example()).expect("save");
        let (c, text) = load_with_text(&path).expect("load");
        assert_eq!(text.as_bytes(), std::fs::read(&path).expect("read"));
        assert_eq!(
            c.sha256,
            Calibration::from_json(&text).expect("parse").sha256
        );
    }
}
