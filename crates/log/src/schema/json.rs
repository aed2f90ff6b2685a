//! The serde form of a tracker frame's JSON message body ([`TrackerFrame`], [`ToolRecord`]),
//! used on the logger thread and when reading logs back.

use serde::{Deserialize, Serialize};

use super::*;

/// Serde helpers for a port handle written as two upper-case hex digits.
pub mod handle_hex {
    use serde::{Deserialize, Deserializer, Serializer, de::Error as _};

    /// Formats `handle` as `"0A"`.
    pub fn serialize<S: Serializer>(handle: &u8, s: S) -> Result<S::Ok, S::Error> {
        let digits = [hex_digit(handle >> 4), hex_digit(handle & 0x0F)];
        // Both bytes are ASCII hex digits.
        let text = std::str::from_utf8(&digits).map_err(serde::ser::Error::custom)?;
        s.serialize_str(text)
    }

    /// Parses `"0A"`; anything but exactly two upper-case hex digits is an error.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<u8, D::Error> {
        let text = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        parse(&text).ok_or_else(|| {
            D::Error::custom(format!(
                "bad handle {text:?}: expected two upper-case hex digits"
            ))
        })
    }

    /// Parses exactly two upper-case hex digits.
    pub fn parse(text: &str) -> Option<u8> {
        let &[hi, lo] = text.as_bytes() else {
            return None;
        };
        Some(digit_value(hi)? << 4 | digit_value(lo)?)
    }

    fn digit_value(c: u8) -> Option<u8> {
        match c {
            b'0'..=b'9' => Some(c - b'0'),
            b'A'..=b'F' => Some(c - b'A' + 10),
            _ => None,
        }
    }

    fn hex_digit(v: u8) -> u8 {
        b"0123456789ABCDEF"[usize::from(v & 0x0F)]
    }
}

/// One tool in the JSON message body (`interfaces.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ToolRecord {
    /// Port handle, written as two upper-case hex digits.
    #[serde(with = "handle_hex")]
    pub handle: u8,
    /// Status.
    pub status: ToolStatus,
    /// Quaternion `[w, x, y, z]`, present exactly when `ok`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q: Option<[f64; 4]>,
    /// Position mm, present exactly when `ok`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t: Option<[f64; 3]>,
    /// RMS mm, present exactly when `ok`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rms: Option<f64>,
    /// Port status, present unless disabled / unoccupied.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub port_status: Option<u32>,
    /// Frame number, present unless disabled / unoccupied.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<u32>,
    /// Port status bit 0x40 (absent reads as false).
    #[serde(default)]
    pub out_of_volume: bool,
    /// Port status bit 0x80 (absent reads as false).
    #[serde(default)]
    pub partially_out_of_volume: bool,
    /// Only on `/aurora/corrected`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub corrected: Option<bool>,
    /// Only on `/aurora/corrected`, when not corrected.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<Reason>,
    /// Only on `/aurora/corrected`, on a corrected tool: `true` when the correction was only
    /// partly applied (the edge taper); absent reads as false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub tapered: bool,
    /// Only on `/aurora/corrected`, on a corrected tool, when the calibration has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expected_error: Option<ExpectedError>,
}

impl ToolRecord {
    /// The JSON form of `sample`; `with_correction` keeps `corrected` / `reason`
    /// (`/aurora/corrected` only). Fields that the contract omits for the status are dropped.
    pub fn from_sample(sample: &ToolSample, with_correction: bool) -> Self {
        let ok = sample.status == ToolStatus::Ok;
        let counted = matches!(sample.status, ToolStatus::Ok | ToolStatus::Missing);
        let corrected = if with_correction {
            sample.corrected
        } else {
            None
        };
        ToolRecord {
            handle: sample.handle,
            status: sample.status,
            q: ok.then_some(sample.q),
            t: ok.then_some(sample.t),
            rms: ok.then_some(sample.rms),
            port_status: if counted { sample.port_status } else { None },
            frame: if counted { sample.frame } else { None },
            out_of_volume: sample.out_of_volume,
            partially_out_of_volume: sample.partially_out_of_volume,
            corrected,
            reason: match corrected {
                Some(false) => sample.reason,
                _ => None,
            },
            tapered: corrected == Some(true) && sample.tapered,
            expected_error: if corrected == Some(true) {
                sample.expected_error
            } else {
                None
            },
        }
    }

    /// The fixed-size form (pose fields zero when not `ok`).
    pub fn to_sample(&self) -> ToolSample {
        ToolSample {
            handle: self.handle,
            status: self.status,
            q: self.q.unwrap_or_default(),
            t: self.t.unwrap_or_default(),
            rms: self.rms.unwrap_or_default(),
            port_status: self.port_status,
            frame: self.frame,
            out_of_volume: self.out_of_volume,
            partially_out_of_volume: self.partially_out_of_volume,
            corrected: self.corrected,
            // A log of emcal before `"tapered"` wrote the taper as this reason.
            reason: match self.reason {
                Some(Reason::EdgeTaper) => None,
                r => r,
            },
            tapered: self.tapered || self.reason == Some(Reason::EdgeTaper),
            expected_error: self.expected_error,
        }
    }

    /// Checks the contract's rules for one tool; `with_correction` for `/aurora/corrected`.
    /// The message says what is wrong, naming the handle.
    pub fn validate(&self, with_correction: bool) -> std::result::Result<(), String> {
        let h = self.handle;
        let ok = self.status == ToolStatus::Ok;
        let fields = [
            ("q", self.q.is_some()),
            ("t", self.t.is_some()),
            ("rms", self.rms.is_some()),
        ];
        for (name, present) in fields {
            if ok && !present {
                return Err(format!("tool {h:02X} is ok but has no \"{name}\""));
            }
            if !ok && present {
                return Err(format!(
                    "tool {h:02X} is {:?} but carries \"{name}\" (only ok tools have a pose)",
                    self.status
                ));
            }
        }
        if matches!(self.status, ToolStatus::Ok | ToolStatus::Missing) {
            if self.port_status.is_none() {
                return Err(format!("tool {h:02X} has no \"port_status\""));
            }
            if self.frame.is_none() {
                return Err(format!("tool {h:02X} has no \"frame\""));
            }
        }
        let numbers = self
            .q
            .iter()
            .flatten()
            .chain(self.t.iter().flatten())
            .chain(self.rms.iter())
            .chain(
                self.expected_error
                    .iter()
                    .flat_map(|x| [&x.pos_mm, &x.rot_deg]),
            );
        for v in numbers {
            if !v.is_finite() {
                return Err(format!("tool {h:02X} has a non-finite number {v}"));
            }
        }
        if with_correction {
            match (self.corrected, self.reason) {
                (None, _) => return Err(format!("tool {h:02X} has no \"corrected\" flag")),
                (Some(false), None) => {
                    return Err(format!(
                        "tool {h:02X} is not corrected but has no \"reason\""
                    ));
                }
                (Some(true), Some(r)) if r != Reason::EdgeTaper => {
                    return Err(format!(
                        "tool {h:02X} is corrected but carries a \"reason\""
                    ));
                }
                (Some(false), _) if self.tapered => {
                    return Err(format!("tool {h:02X} is \"tapered\" but not corrected"));
                }
                _ => {}
            }
        }
        Ok(())
    }
}

/// The JSON message body of every tracker frame topic.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct TrackerFrame {
    /// The tools of the reply, in reply order.
    pub tools: Vec<ToolRecord>,
}

impl TrackerFrame {
    /// The JSON form of `frame`; `with_correction` for `/aurora/corrected`.
    pub fn from_record(frame: &FrameRecord, with_correction: bool) -> Self {
        TrackerFrame {
            tools: frame
                .tools()
                .iter()
                .map(|s| ToolRecord::from_sample(s, with_correction))
                .collect(),
        }
    }

    /// The fixed-size form; an error if there are more than [`MAX_TOOLS`] tools.
    pub fn to_record(&self, log_time: u64) -> crate::Result<FrameRecord> {
        if self.tools.len() > MAX_TOOLS {
            return Err(crate::Error::TooManyTools {
                count: self.tools.len(),
                max: MAX_TOOLS,
            });
        }
        let mut frame = FrameRecord::new(log_time);
        for tool in &self.tools {
            frame.push(tool.to_sample())?;
        }
        Ok(frame)
    }

    /// Checks every tool ([`ToolRecord::validate`]).
    pub fn validate(&self, with_correction: bool) -> std::result::Result<(), String> {
        self.tools
            .iter()
            .try_for_each(|tool| tool.validate(with_correction))
    }

    /// Decodes and validates a message body of `topic` at `log_time`; errors name both.
    pub fn decode(topic: &str, log_time: u64, data: &[u8]) -> crate::Result<TrackerFrame> {
        let malformed = |reason: String| crate::Error::Malformed {
            topic: topic.to_owned(),
            log_time,
            reason,
        };
        let frame: TrackerFrame =
            serde_json::from_slice(data).map_err(|e| malformed(format!("bad JSON: {e}")))?;
        let with_correction = topic == AURORA_CORRECTED;
        frame.validate(with_correction).map_err(malformed)?;
        Ok(frame)
    }

    /// Encodes the message body of `topic` at `log_time` into `out` (cleared first), after
    /// checking the contract's rules.
    pub fn encode_record(
        topic: FrameTopic,
        frame: &FrameRecord,
        out: &mut Vec<u8>,
    ) -> crate::Result<()> {
        let body = TrackerFrame::from_record(frame, topic.carries_correction());
        body.validate(topic.carries_correction())
            .map_err(|reason| crate::Error::InvalidRecord {
                topic: topic.name().to_owned(),
                log_time: frame.log_time,
                reason,
            })?;
        out.clear();
        serde_json::to_writer(&mut *out, &body).map_err(|e| crate::Error::InvalidRecord {
            topic: topic.name().to_owned(),
            log_time: frame.log_time,
            reason: e.to_string(),
        })
    }
}
