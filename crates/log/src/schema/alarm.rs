//! The distortion alarm's event on `/emcal/events` (`interfaces.md`, "Additions of the second
//! wave"): `{"kind": "distortion_alarm", "state": "raised" | "cleared", "spec": "fixed:0B",
//! "deviation_mm": x, "deviation_deg": y}`. The types are `Copy` (no heap on the proxy's path).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer, de::Error as _};

use super::handle_hex;

/// What the proxy's distortion monitor watches (`--monitor`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MonitorSpec {
    /// `fixed:0B`: a sensor fixed in the field; its corrected pose should not move.
    Fixed(u8),
    /// `pair:0A:0B`: two sensors on one rigid tool; their relative corrected pose should not move.
    Pair(u8, u8),
}

impl fmt::Display for MonitorSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MonitorSpec::Fixed(h) => write!(f, "fixed:{h:02X}"),
            MonitorSpec::Pair(a, b) => write!(f, "pair:{a:02X}:{b:02X}"),
        }
    }
}

/// Why a `--monitor` text is not a [`MonitorSpec`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BadMonitorSpec(pub String);

impl fmt::Display for BadMonitorSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "bad monitor spec {:?}: expected fixed:HANDLE or pair:HANDLE:HANDLE (two hex digits each, two different handles)",
            self.0
        )
    }
}

impl std::error::Error for BadMonitorSpec {}

fn handle(text: &str) -> Option<u8> {
    handle_hex::parse(&text.to_ascii_uppercase())
}

impl FromStr for MonitorSpec {
    type Err = BadMonitorSpec;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let bad = || BadMonitorSpec(text.to_owned());
        let mut parts = text.split(':');
        let spec = match (parts.next(), parts.next(), parts.next(), parts.next()) {
            (Some("fixed"), Some(h), None, None) => MonitorSpec::Fixed(handle(h).ok_or_else(bad)?),
            (Some("pair"), Some(a), Some(b), None) => {
                let (a, b) = (handle(a).ok_or_else(bad)?, handle(b).ok_or_else(bad)?);
                if a == b {
                    return Err(bad());
                }
                MonitorSpec::Pair(a, b)
            }
            _ => return Err(bad()),
        };
        Ok(spec)
    }
}

impl Serialize for MonitorSpec {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for MonitorSpec {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        text.parse().map_err(D::Error::custom)
    }
}

/// Whether an alarm begins or ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlarmState {
    /// The deviation exceeded the threshold for long enough.
    Raised,
    /// It fell back below the clearing level for long enough.
    Cleared,
}

impl fmt::Display for AlarmState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            AlarmState::Raised => "raised",
            AlarmState::Cleared => "cleared",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_round_trip_and_bad_ones_are_refused() {
        for text in ["fixed:0B", "pair:0A:0B"] {
            let spec: MonitorSpec = text.parse().unwrap();
            assert_eq!(spec.to_string(), text);
            let json = serde_json::to_string(&spec).unwrap();
            assert_eq!(serde_json::from_str::<MonitorSpec>(&json).unwrap(), spec);
        }
        assert_eq!("fixed:0b".parse(), Ok(MonitorSpec::Fixed(0x0B)));
        for bad in [
            "",
            "fixed",
            "fixed:B",
            "fixed:0B:0C",
            "pair:0A",
            "pair:0A:0A",
            "moving:0A",
        ] {
            assert!(bad.parse::<MonitorSpec>().is_err(), "{bad}");
        }
    }
}

#[cfg(test)]
mod event_tests {
    use super::*;
    use crate::Event;

    #[test]
    fn the_event_has_exactly_the_contract_keys() {
        let event = Event::DistortionAlarm {
            state: AlarmState::Raised,
            spec: MonitorSpec::Fixed(0x0B),
            deviation_mm: 1.25,
            deviation_deg: 0.5,
        };
        let json = serde_json::to_value(event).unwrap();
        assert_eq!(
            json,
            serde_json::json!({"kind": "distortion_alarm", "state": "raised", "spec": "fixed:0B",
                "deviation_mm": 1.25, "deviation_deg": 0.5})
        );
        let back = Event::decode("/emcal/events", 0, json.to_string().as_bytes()).unwrap();
        assert_eq!(back, event);
    }
}
