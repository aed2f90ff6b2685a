//! The EM system's serial number: from the session metadata of a log, or scraped from `VER 0`
//! text (`NDI S/N: D4-04652`).

use std::path::Path;

use emcal_log::{LogReader, LogRecord};

use crate::Result;

/// Extracts the system serial number from `VER 0`-style text (`NDI S/N: D4-04652`).
pub fn serial_from_text(text: &str) -> Option<String> {
    let at = text.find("S/N")?;
    let rest = text.get(at + 3..)?.trim_start_matches([':', ' ', '\t']);
    let serial: String = rest
        .chars()
        .take_while(|c| !c.is_whitespace() && !c.is_control())
        .collect();
    (!serial.is_empty()).then_some(serial)
}

/// The serial number in a log's metadata: `device_serial` of `emcal.session`, else an `NDI S/N`
/// line in any metadata value (a `VER 0` reply).
pub fn read_serial(path: &Path) -> Result<Option<String>> {
    let mut reader = LogReader::open(path)?;
    let mut from_text = None;
    while let Some(record) = reader.next_record() {
        if let LogRecord::Metadata { map, .. } = record? {
            if let Some(s) = map.get("device_serial").filter(|s| !s.trim().is_empty()) {
                return Ok(Some(s.trim().to_string()));
            }
            if from_text.is_none() {
                from_text = map.values().find_map(|v| serial_from_text(v));
            }
        }
    }
    Ok(from_text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serial_from_ver_reply() {
        let ver = "Aurora Control Firmware\nNDI S/N: D4-04652\nCharacterization Date: 2016-12-21\n";
        assert_eq!(serial_from_text(ver).as_deref(), Some("D4-04652"));
        assert_eq!(serial_from_text("no serial here"), None);
        assert_eq!(serial_from_text("NDI S/N: \n"), None);
    }
}
