//! Calibration files on disk: strict loading with errors that name the file and the problem, and
//! atomic saving (a crash never leaves half a calibration where a good one was). The format and
//! its checks are `emcal_math::calibration` (`interfaces.md`, "Calibration file").

use std::io::Write as _;
use std::path::Path;

use emcal_math::Pose;
use emcal_math::calibration::Calibration;
use emcal_math::correction::Corrector;

use crate::pairing::Pairing;
use crate::{Error, Result};

/// Reads and checks a calibration file: the format, and that its handles and transforms are usable
/// (so that nothing fails later per frame).
pub fn load(path: &Path) -> Result<Calibration> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::ReadCalibration {
        path: path.to_path_buf(),
        source,
    })?;
    let in_file = |source: Error| Error::CalibrationFile {
        path: path.to_path_buf(),
        source: Box::new(source),
    };
    let calibration = Calibration::from_json(&text).map_err(|e| in_file(e.into()))?;
    pairing(&calibration).map_err(in_file)?;
    registration(&calibration).map_err(in_file)?;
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

/// The stored tool pairing.
pub fn pairing(calibration: &Calibration) -> Result<Pairing> {
    Pairing::from_record(&calibration.pairing)
}
