//! Calibration files on disk: strict loading with errors that name the file and the problem, and
//! atomic saving (a crash never leaves half a calibration where a good one was). The format and
//! its checks are `emcal_math::calibration` (`interfaces.md`, "Calibration file").

use std::io::Write as _;
use std::path::Path;

use anyhow::{Context as _, bail};
use emcal_math::Pose;
use emcal_math::calibration::Calibration;
use emcal_math::correction::Corrector;

use crate::data::{Pairing, parse_handle};

/// Reads and checks a calibration file.
pub fn load(path: &Path) -> anyhow::Result<Calibration> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the calibration file {}", path.display()))?;
    let calibration = Calibration::from_json(&text)
        .with_context(|| format!("calibration file {}", path.display()))?;
    // Fail here, not per frame, if the stored handles or transforms are unusable.
    pairing(&calibration).with_context(|| format!("calibration file {}", path.display()))?;
    registration(&calibration).with_context(|| format!("calibration file {}", path.display()))?;
    Ok(calibration)
}

/// The file text of a calibration (validated, checksum filled in).
pub fn to_text(calibration: &Calibration) -> anyhow::Result<String> {
    calibration
        .try_to_json()
        .context("the calibration cannot be written")
}

/// Writes a calibration file atomically: a temporary file beside it, then a rename.
pub fn save(path: &Path, calibration: &Calibration) -> anyhow::Result<()> {
    let text = to_text(calibration)?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .with_context(|| format!("{} is not a file name", path.display()))?;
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
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        anyhow::anyhow!("writing the calibration file {}: {e}", path.display())
    })
}

/// The corrector of a calibration (`clamp`: outside the box, correct at the nearest point).
pub fn corrector(calibration: &Calibration, clamp: bool) -> anyhow::Result<Corrector> {
    Ok(calibration.corrector().with_clamp_outside(clamp))
}

/// `(F_A, F_B)` of a calibration.
pub fn registration(calibration: &Calibration) -> anyhow::Result<(Pose, Pose)> {
    let f_a = calibration.f_a().context("registration.f_a")?;
    let f_b = calibration.f_b().context("registration.f_b")?;
    Ok((f_a, f_b))
}

/// The stored tool pairing.
pub fn pairing(calibration: &Calibration) -> anyhow::Result<Pairing> {
    let p = &calibration.pairing;
    let handle = |what: &str, s: &str| -> anyhow::Result<u8> {
        match parse_handle(s) {
            Ok(h) => Ok(h),
            Err(e) => bail!("pairing.{what}: {e}"),
        }
    };
    Ok(Pairing {
        em_tool: handle("em_tool", &p.em_tool)?,
        ref_tool: handle("ref_tool", &p.ref_tool)?,
        ref_base: p
            .ref_base
            .as_deref()
            .map(|s| handle("ref_base", s))
            .transpose()?,
    })
}
