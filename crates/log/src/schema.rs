//! The message contract: topics, schemas, tool and frame types, JSON encoding and validation.
//!
//! Everything here follows `interfaces.md` ("MCAP logs"). Two representations of a tracker frame
//! exist on purpose:
//! - [`FrameRecord`] / [`ToolSample`]: fixed size, `Copy`, no heap. The real-time path (proxy,
//!   recorder) fills these and hands them to the logger thread without allocating.
//! - [`TrackerFrame`] / [`ToolRecord`]: the serde form of the JSON message body, used when
//!   encoding on the logger thread and when reading logs back.

use serde::{Deserialize, Serialize};

/// EM tracker frames as the device sent them (raw).
pub const AURORA_FRAMES: &str = "/aurora/frames";
/// The same EM frames after correction: one message per raw message, same `log_time`, same tools.
pub const AURORA_CORRECTED: &str = "/aurora/corrected";
/// The optical reference tracker's frames.
pub const REFERENCE_FRAMES: &str = "/reference/frames";
/// A simulator's true EM sensor poses (same `log_time` as `/aurora/frames`).
pub const TRUTH_AURORA: &str = "/truth/aurora";
/// A simulator's true reference body poses.
pub const TRUTH_REFERENCE: &str = "/truth/reference";
/// `foxglove.FrameTransforms` of the raw EM frames (metres).
pub const FOXGLOVE_RAW: &str = "/foxglove/raw";
/// `foxglove.FrameTransforms` of the corrected EM frames (metres).
pub const FOXGLOVE_CORRECTED: &str = "/foxglove/corrected";
/// Raw serial bytes (commands and replies) as seen by emcal, schema [`SERIAL_SCHEMA`].
pub const SERIAL: &str = "/emcal/serial";
/// Session events (device gaps, reconnects, resets, dropped log records), schema [`EVENT_SCHEMA`].
pub const EVENTS: &str = "/emcal/events";

/// Message encoding of every emcal channel.
pub const MESSAGE_ENCODING: &str = "json";
/// Schema encoding of every emcal schema.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// Schema name of the tracker frame topics.
pub const TRACKER_FRAME_SCHEMA: &str = "emcal.TrackerFrame";
/// Schema name of the Foxglove topics.
pub const FRAME_TRANSFORMS_SCHEMA: &str = "foxglove.FrameTransforms";
/// Schema name of [`SERIAL`].
pub const SERIAL_SCHEMA: &str = "emcal.SerialBytes";
/// Schema name of [`EVENTS`].
pub const EVENT_SCHEMA: &str = "emcal.Event";
/// Parent frame id of every Foxglove transform.
pub const FOXGLOVE_PARENT_FRAME: &str = "aurora";

/// Most tools one [`FrameRecord`] holds (the Aurora reports at most 16 port handles in practice).
pub const MAX_TOOLS: usize = 16;

/// JSON Schema of the `emcal.TrackerFrame` message body.
pub const TRACKER_FRAME_JSON_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "emcal.TrackerFrame",
  "description": "One tracker reply (BX or TX) with every tool it reported. Positions in mm, quaternions [w,x,y,z].",
  "type": "object",
  "required": ["tools"],
  "properties": {
    "tools": {
      "type": "array",
      "items": {
        "type": "object",
        "required": ["handle", "status"],
        "properties": {
          "handle": {"type": "string", "pattern": "^[0-9A-F]{2}$", "description": "port handle, two upper-case hex digits"},
          "status": {"enum": ["ok", "missing", "disabled", "unoccupied"]},
          "q": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4, "description": "unit quaternion [w,x,y,z]; present exactly when status is ok"},
          "t": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3, "description": "position [x,y,z] in mm; present exactly when status is ok"},
          "rms": {"type": "number", "description": "device RMS error in mm; present exactly when status is ok"},
          "port_status": {"type": "integer", "minimum": 0, "maximum": 4294967295, "description": "present unless disabled or unoccupied"},
          "frame": {"type": "integer", "minimum": 0, "maximum": 4294967295, "description": "device frame number; present unless disabled or unoccupied"},
          "out_of_volume": {"type": "boolean", "description": "port status bit 0x40; absent reads as false"},
          "partially_out_of_volume": {"type": "boolean", "description": "port status bit 0x80; absent reads as false"},
          "corrected": {"type": "boolean", "description": "only on /aurora/corrected"},
          "reason": {"enum": ["outside_box", "bound_exceeded", "not_ok", "not_selected"], "description": "only on /aurora/corrected when corrected is false"}
        },
        "allOf": [
          {"if": {"properties": {"status": {"const": "ok"}}}, "then": {"required": ["q", "t", "rms", "port_status", "frame"]}},
          {"if": {"properties": {"status": {"const": "missing"}}}, "then": {"required": ["port_status", "frame"]}}
        ]
      }
    }
  }
}"##;

/// JSON Schema of `foxglove.FrameTransforms` (the subset emcal writes).
pub const FRAME_TRANSFORMS_JSON_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "foxglove.FrameTransforms",
  "description": "An array of FrameTransform messages",
  "type": "object",
  "properties": {
    "transforms": {
      "type": "array",
      "items": {
        "title": "foxglove.FrameTransform",
        "type": "object",
        "properties": {
          "timestamp": {"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
          "parent_frame_id": {"type": "string"},
          "child_frame_id": {"type": "string"},
          "translation": {"type": "object", "title": "foxglove.Vector3", "description": "metres", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}},
          "rotation": {"type": "object", "title": "foxglove.Quaternion", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}}
        }
      }
    }
  }
}"##;

/// JSON Schema of `emcal.SerialBytes`.
pub const SERIAL_JSON_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "emcal.SerialBytes",
  "description": "A run of raw serial bytes. Long runs are split over several messages with the same log_time.",
  "type": "object",
  "required": ["direction", "hex"],
  "properties": {
    "direction": {"enum": ["from_client", "to_client", "to_device", "from_device", "to_reference", "from_reference"]},
    "hex": {"type": "string", "pattern": "^([0-9a-f]{2})*$", "description": "the bytes, two lower-case hex digits each"}
  }
}"##;

/// JSON Schema of `emcal.Event`.
pub const EVENT_JSON_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "emcal.Event",
  "type": "object",
  "required": ["kind"],
  "properties": {
    "kind": {"enum": ["session_started", "session_stopped", "device_lost", "device_reconnected", "device_reset", "client_connected", "client_disconnected", "baud_changed", "frame_gap", "records_dropped"]},
    "port": {"enum": ["aurora", "reference", "client"]},
    "gap_ns": {"type": "integer", "minimum": 0},
    "baud": {"type": "integer", "minimum": 0},
    "handle": {"type": "string", "pattern": "^[0-9A-F]{2}$"},
    "last_frame": {"type": "integer", "minimum": 0},
    "next_frame": {"type": "integer", "minimum": 0},
    "count": {"type": "integer", "minimum": 0}
  }
}"##;

/// A topic that carries `emcal.TrackerFrame` messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FrameTopic {
    /// [`AURORA_FRAMES`]
    AuroraFrames,
    /// [`AURORA_CORRECTED`]
    AuroraCorrected,
    /// [`REFERENCE_FRAMES`]
    ReferenceFrames,
    /// [`TRUTH_AURORA`]
    TruthAurora,
    /// [`TRUTH_REFERENCE`]
    TruthReference,
}

impl FrameTopic {
    /// Every frame topic.
    pub const ALL: [FrameTopic; 5] = [
        FrameTopic::AuroraFrames,
        FrameTopic::AuroraCorrected,
        FrameTopic::ReferenceFrames,
        FrameTopic::TruthAurora,
        FrameTopic::TruthReference,
    ];

    /// The topic name.
    pub fn name(self) -> &'static str {
        match self {
            FrameTopic::AuroraFrames => AURORA_FRAMES,
            FrameTopic::AuroraCorrected => AURORA_CORRECTED,
            FrameTopic::ReferenceFrames => REFERENCE_FRAMES,
            FrameTopic::TruthAurora => TRUTH_AURORA,
            FrameTopic::TruthReference => TRUTH_REFERENCE,
        }
    }

    /// The frame topic of this name, if it is one.
    pub fn from_name(name: &str) -> Option<FrameTopic> {
        FrameTopic::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Whether tools on this topic carry `corrected` / `reason` (only `/aurora/corrected`).
    pub fn carries_correction(self) -> bool {
        self == FrameTopic::AuroraCorrected
    }

    /// The Foxglove topic that mirrors this one, if any.
    pub fn foxglove_mirror(self) -> Option<FoxgloveTopic> {
        match self {
            FrameTopic::AuroraFrames => Some(FoxgloveTopic::Raw),
            FrameTopic::AuroraCorrected => Some(FoxgloveTopic::Corrected),
            _ => None,
        }
    }
}

/// A topic that carries `foxglove.FrameTransforms` messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FoxgloveTopic {
    /// [`FOXGLOVE_RAW`]
    Raw,
    /// [`FOXGLOVE_CORRECTED`]
    Corrected,
}

impl FoxgloveTopic {
    /// The topic name.
    pub fn name(self) -> &'static str {
        match self {
            FoxgloveTopic::Raw => FOXGLOVE_RAW,
            FoxgloveTopic::Corrected => FOXGLOVE_CORRECTED,
        }
    }
}

/// A tool's status in one frame.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, Default,
)]
#[serde(rename_all = "snake_case")]
pub enum ToolStatus {
    /// A valid pose.
    Ok,
    /// The tool is enabled but not seen in this frame.
    #[default]
    Missing,
    /// The port handle is disabled.
    Disabled,
    /// The port handle is not occupied.
    Unoccupied,
}

/// Why a tool on `/aurora/corrected` was not corrected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    /// Outside the calibrated volume.
    OutsideBox,
    /// The model asked for more than its safety bound.
    BoundExceeded,
    /// The tool was not `ok` (missing, disabled...).
    NotOk,
    /// The user restricted correction to other tools.
    NotSelected,
}

/// One tool of one frame, fixed size and `Copy` for the real-time path.
///
/// `q`, `t` and `rms` are meaningful only when `status` is [`ToolStatus::Ok`] (they are not
/// written otherwise). `port_status` and `frame` must be `Some` for `ok` and `missing` tools.
/// `corrected` / `reason` are written only on `/aurora/corrected`, where `corrected` is required.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ToolSample {
    /// Port handle.
    pub handle: u8,
    /// Status.
    pub status: ToolStatus,
    /// Quaternion `[w, x, y, z]`.
    pub q: [f64; 4],
    /// Position `[x, y, z]`, mm.
    pub t: [f64; 3],
    /// Device RMS error, mm.
    pub rms: f64,
    /// Port status word.
    pub port_status: Option<u32>,
    /// Device frame number.
    pub frame: Option<u32>,
    /// Port status bit 0x40.
    pub out_of_volume: bool,
    /// Port status bit 0x80.
    pub partially_out_of_volume: bool,
    /// Whether the correction was applied (only on `/aurora/corrected`).
    pub corrected: Option<bool>,
    /// Why not, when `corrected` is `Some(false)`.
    pub reason: Option<Reason>,
}

impl ToolSample {
    /// An `ok` tool with its pose; the volume flags are taken from `port_status` bits 0x40/0x80.
    pub fn ok(
        handle: u8,
        q: [f64; 4],
        t: [f64; 3],
        rms: f64,
        port_status: u32,
        frame: u32,
    ) -> Self {
        ToolSample {
            handle,
            status: ToolStatus::Ok,
            q,
            t,
            rms,
            port_status: Some(port_status),
            frame: Some(frame),
            out_of_volume: port_status & 0x40 != 0,
            partially_out_of_volume: port_status & 0x80 != 0,
            corrected: None,
            reason: None,
        }
    }

    /// A `missing` tool; the volume flags are taken from `port_status` bits 0x40/0x80.
    pub fn missing(handle: u8, port_status: u32, frame: u32) -> Self {
        ToolSample {
            handle,
            status: ToolStatus::Missing,
            port_status: Some(port_status),
            frame: Some(frame),
            out_of_volume: port_status & 0x40 != 0,
            partially_out_of_volume: port_status & 0x80 != 0,
            ..ToolSample::default()
        }
    }

    /// A `disabled` tool.
    pub fn disabled(handle: u8) -> Self {
        ToolSample {
            handle,
            status: ToolStatus::Disabled,
            ..ToolSample::default()
        }
    }

    /// An `unoccupied` port handle.
    pub fn unoccupied(handle: u8) -> Self {
        ToolSample {
            handle,
            status: ToolStatus::Unoccupied,
            ..ToolSample::default()
        }
    }

    /// The same sample with the correction outcome set (for `/aurora/corrected`).
    pub fn with_correction(mut self, corrected: bool, reason: Option<Reason>) -> Self {
        self.corrected = Some(corrected);
        self.reason = if corrected { None } else { reason };
        self
    }
}

/// One device reply (BX or TX): up to [`MAX_TOOLS`] tools, fixed size and `Copy`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRecord {
    /// Host wall-clock ns (Unix epoch) at the arrival of the reply's last byte.
    pub log_time: u64,
    len: u8,
    tools: [ToolSample; MAX_TOOLS],
}

impl FrameRecord {
    /// An empty frame at `log_time`.
    pub fn new(log_time: u64) -> Self {
        FrameRecord {
            log_time,
            len: 0,
            tools: [ToolSample::default(); MAX_TOOLS],
        }
    }

    /// A frame holding `tools`; an error if there are more than [`MAX_TOOLS`].
    pub fn from_tools(log_time: u64, tools: &[ToolSample]) -> crate::Result<Self> {
        let mut frame = FrameRecord::new(log_time);
        for tool in tools {
            frame.push(*tool)?;
        }
        Ok(frame)
    }

    /// Appends a tool; an error (and no change) when the record is full.
    pub fn push(&mut self, tool: ToolSample) -> crate::Result<()> {
        let slot = self
            .tools
            .get_mut(usize::from(self.len))
            .ok_or(crate::Error::TooManyTools {
                count: usize::from(self.len) + 1,
                max: MAX_TOOLS,
            })?;
        *slot = tool;
        self.len += 1;
        Ok(())
    }

    /// Removes every tool.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// The tools, in reply order.
    pub fn tools(&self) -> &[ToolSample] {
        &self.tools[..usize::from(self.len)]
    }

    /// The tools, mutable (e.g. to apply a correction in place).
    pub fn tools_mut(&mut self) -> &mut [ToolSample] {
        &mut self.tools[..usize::from(self.len)]
    }

    /// Number of tools.
    pub fn len(&self) -> usize {
        usize::from(self.len)
    }

    /// Whether the frame holds no tool.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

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
            reason: if corrected == Some(false) {
                sample.reason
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
            reason: self.reason,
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
            .chain(self.rms.iter());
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
                (Some(true), Some(_)) => {
                    return Err(format!(
                        "tool {h:02X} is corrected but carries a \"reason\""
                    ));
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

/// A `foxglove.Time`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FoxgloveTime {
    /// Seconds.
    pub sec: u32,
    /// Nanoseconds, `< 1e9`.
    pub nsec: u32,
}

impl FoxgloveTime {
    /// The time of `log_time` ns (saturating at `u32::MAX` seconds).
    pub fn from_ns(log_time: u64) -> Self {
        FoxgloveTime {
            sec: u32::try_from(log_time / 1_000_000_000).unwrap_or(u32::MAX),
            // Always < 1e9, so it fits.
            nsec: u32::try_from(log_time % 1_000_000_000).unwrap_or(0),
        }
    }
}

/// A `foxglove.Vector3` (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FoxgloveVector3 {
    /// x
    pub x: f64,
    /// y
    pub y: f64,
    /// z
    pub z: f64,
}

/// A `foxglove.Quaternion` (`x, y, z, w`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FoxgloveQuaternion {
    /// x
    pub x: f64,
    /// y
    pub y: f64,
    /// z
    pub z: f64,
    /// w
    pub w: f64,
}

/// A `foxglove.FrameTransform`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameTransform {
    /// When.
    pub timestamp: FoxgloveTime,
    /// Always [`FOXGLOVE_PARENT_FRAME`] for emcal.
    pub parent_frame_id: String,
    /// `sensor_<handle>`, e.g. `sensor_0A`.
    pub child_frame_id: String,
    /// Position in metres.
    pub translation: FoxgloveVector3,
    /// Orientation.
    pub rotation: FoxgloveQuaternion,
}

/// A `foxglove.FrameTransforms` message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct FrameTransforms {
    /// One transform per `ok` tool of the frame.
    pub transforms: Vec<FrameTransform>,
}

impl FrameTransforms {
    /// The transforms of the `ok` tools of `frame` (mm converted to metres, `[w,x,y,z]` to
    /// `{x,y,z,w}`).
    pub fn from_record(frame: &FrameRecord) -> Self {
        let timestamp = FoxgloveTime::from_ns(frame.log_time);
        FrameTransforms {
            transforms: frame
                .tools()
                .iter()
                .filter(|s| s.status == ToolStatus::Ok)
                .map(|s| FrameTransform {
                    timestamp,
                    parent_frame_id: FOXGLOVE_PARENT_FRAME.to_owned(),
                    child_frame_id: format!("sensor_{:02X}", s.handle),
                    translation: FoxgloveVector3 {
                        x: s.t[0] / 1000.0,
                        y: s.t[1] / 1000.0,
                        z: s.t[2] / 1000.0,
                    },
                    rotation: FoxgloveQuaternion {
                        x: s.q[1],
                        y: s.q[2],
                        z: s.q[3],
                        w: s.q[0],
                    },
                })
                .collect(),
        }
    }
}

/// Where a run of serial bytes was going.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SerialDirection {
    /// Command bytes read from the navigation client.
    FromClient,
    /// Reply bytes written to the navigation client.
    ToClient,
    /// Command bytes written to the EM device.
    ToDevice,
    /// Reply bytes read from the EM device.
    FromDevice,
    /// Command bytes written to the optical reference device.
    ToReference,
    /// Reply bytes read from the optical reference device.
    FromReference,
}

/// An `emcal.SerialBytes` message: the bytes as lower-case hex (`"42580d"`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SerialMessage {
    /// Direction.
    pub direction: SerialDirection,
    /// The bytes.
    pub bytes: Vec<u8>,
}

#[derive(Serialize, Deserialize)]
struct SerialJson<'a> {
    direction: SerialDirection,
    #[serde(borrow)]
    hex: std::borrow::Cow<'a, str>,
}

impl SerialMessage {
    /// Encodes a message body into `out` (cleared first) without an intermediate allocation.
    pub fn encode_into(direction: SerialDirection, bytes: &[u8], out: &mut Vec<u8>) {
        out.clear();
        out.extend_from_slice(b"{\"direction\":\"");
        out.extend_from_slice(direction_name(direction).as_bytes());
        out.extend_from_slice(b"\",\"hex\":\"");
        for b in bytes {
            out.push(b"0123456789abcdef"[usize::from(b >> 4)]);
            out.push(b"0123456789abcdef"[usize::from(b & 0x0F)]);
        }
        out.extend_from_slice(b"\"}");
    }

    /// Decodes a message body; errors name `topic` and `log_time`.
    pub fn decode(topic: &str, log_time: u64, data: &[u8]) -> crate::Result<SerialMessage> {
        let malformed = |reason: String| crate::Error::Malformed {
            topic: topic.to_owned(),
            log_time,
            reason,
        };
        let json: SerialJson<'_> =
            serde_json::from_slice(data).map_err(|e| malformed(format!("bad JSON: {e}")))?;
        let hex = json.hex.as_bytes();
        if !hex.len().is_multiple_of(2) {
            return Err(malformed("odd number of hex digits".to_owned()));
        }
        let mut bytes = Vec::with_capacity(hex.len() / 2);
        for pair in hex.chunks_exact(2) {
            let text = std::str::from_utf8(pair).map_err(|e| malformed(e.to_string()))?;
            let b = u8::from_str_radix(text, 16)
                .map_err(|_| malformed(format!("bad hex digits {text:?}")))?;
            bytes.push(b);
        }
        Ok(SerialMessage {
            direction: json.direction,
            bytes,
        })
    }
}

fn direction_name(direction: SerialDirection) -> &'static str {
    match direction {
        SerialDirection::FromClient => "from_client",
        SerialDirection::ToClient => "to_client",
        SerialDirection::ToDevice => "to_device",
        SerialDirection::FromDevice => "from_device",
        SerialDirection::ToReference => "to_reference",
        SerialDirection::FromReference => "from_reference",
    }
}

/// Which port an event concerns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Port {
    /// The EM tracker.
    Aurora,
    /// The optical reference tracker.
    Reference,
    /// The navigation client (the proxy's pty).
    Client,
}

/// A session event on `/emcal/events` (`Copy`, no heap, for the real-time path).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Event {
    /// Logging of a session began.
    SessionStarted,
    /// The session ended cleanly.
    SessionStopped,
    /// A device vanished (start of a gap).
    DeviceLost {
        /// Which device.
        port: Port,
    },
    /// A device came back after a gap.
    DeviceReconnected {
        /// Which device.
        port: Port,
        /// Length of the gap, ns.
        gap_ns: u64,
    },
    /// A device was reset (break, `RESET`, or a reset reply).
    DeviceReset {
        /// Which device.
        port: Port,
    },
    /// A client opened the link.
    ClientConnected,
    /// The client closed the link.
    ClientDisconnected,
    /// A port's baud rate changed.
    BaudChanged {
        /// Which port.
        port: Port,
        /// The new rate.
        baud: u32,
    },
    /// Frame numbers of a tool jumped (frames the device produced but nobody read).
    FrameGap {
        /// Which device.
        port: Port,
        /// Port handle.
        #[serde(with = "handle_hex")]
        handle: u8,
        /// Last frame number seen before the gap.
        last_frame: u32,
        /// First frame number after it.
        next_frame: u32,
    },
    /// Log records were dropped because the logger could not keep up (written once the queue
    /// recovers, counting the drops since the previous such event).
    RecordsDropped {
        /// Records dropped.
        count: u64,
    },
}

impl Event {
    /// Decodes a message body; errors name `topic` and `log_time`.
    pub fn decode(topic: &str, log_time: u64, data: &[u8]) -> crate::Result<Event> {
        serde_json::from_slice(data).map_err(|e| crate::Error::Malformed {
            topic: topic.to_owned(),
            log_time,
            reason: format!("bad event: {e}"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn ok_tool(handle: u8) -> ToolSample {
        ToolSample::ok(
            handle,
            [0.5, 0.5, -0.5, 0.5],
            [12.5, -3.25, -250.0],
            0.05,
            0x31 | 0x40,
            10231,
        )
    }

    #[test]
    fn handle_parse_accepts_only_two_upper_case_hex_digits() {
        assert_eq!(handle_hex::parse("0A"), Some(0x0A));
        assert_eq!(handle_hex::parse("FF"), Some(0xFF));
        assert_eq!(handle_hex::parse("00"), Some(0));
        for bad in ["0a", "A", "0AB", "0G", "", " A", "+1"] {
            assert_eq!(handle_hex::parse(bad), None, "{bad:?}");
        }
        let json = serde_json::to_string(&ToolRecord::from_sample(&ok_tool(0x0A), false)).unwrap();
        assert!(json.contains("\"handle\":\"0A\""), "{json}");
    }

    #[test]
    fn record_fields_follow_status() {
        let ok = ToolRecord::from_sample(&ok_tool(1), false);
        assert_eq!(ok.q, Some([0.5, 0.5, -0.5, 0.5]));
        assert_eq!(ok.rms, Some(0.05));
        assert_eq!(ok.port_status, Some(0x71));
        assert!(ok.out_of_volume && !ok.partially_out_of_volume);
        assert_eq!(ok.corrected, None);

        let missing = ToolRecord::from_sample(&ToolSample::missing(2, 0x91, 7), false);
        assert_eq!((missing.q, missing.t, missing.rms), (None, None, None));
        assert_eq!((missing.port_status, missing.frame), (Some(0x91), Some(7)));
        assert!(missing.partially_out_of_volume);

        let mut disabled = ToolSample::disabled(3);
        disabled.port_status = Some(5);
        disabled.frame = Some(9);
        let disabled = ToolRecord::from_sample(&disabled, false);
        assert_eq!((disabled.port_status, disabled.frame), (None, None));
        let json = serde_json::to_string(&disabled).unwrap();
        assert_eq!(
            json,
            r#"{"handle":"03","status":"disabled","out_of_volume":false,"partially_out_of_volume":false}"#
        );

        let corrected = ok_tool(4).with_correction(false, Some(Reason::OutsideBox));
        let raw = ToolRecord::from_sample(&corrected, false);
        assert_eq!((raw.corrected, raw.reason), (None, None));
        let on_corrected = ToolRecord::from_sample(&corrected, true);
        assert_eq!(on_corrected.corrected, Some(false));
        assert_eq!(on_corrected.reason, Some(Reason::OutsideBox));
        let json = serde_json::to_string(&on_corrected).unwrap();
        assert!(
            json.contains(r#""corrected":false,"reason":"outside_box""#),
            "{json}"
        );
    }

    #[test]
    fn validation_names_the_problem() {
        let mut tool = ToolRecord::from_sample(&ok_tool(0x0A), false);
        tool.q = None;
        let err = tool.validate(false).unwrap_err();
        assert!(err.contains("0A") && err.contains("\"q\""), "{err}");

        let mut tool = ToolRecord::from_sample(&ToolSample::missing(1, 0, 1), false);
        tool.t = Some([0.0; 3]);
        assert!(tool.validate(false).unwrap_err().contains("\"t\""));

        let mut tool = ToolRecord::from_sample(&ok_tool(1), false);
        tool.t = Some([0.0, f64::NAN, 0.0]);
        assert!(tool.validate(false).unwrap_err().contains("non-finite"));

        let mut tool = ToolRecord::from_sample(&ToolSample::missing(1, 0, 1), false);
        tool.frame = None;
        assert!(tool.validate(false).unwrap_err().contains("\"frame\""));

        let tool = ToolRecord::from_sample(&ok_tool(1), false);
        assert!(tool.validate(true).unwrap_err().contains("corrected"));
        let tool = ToolRecord::from_sample(&ok_tool(1).with_correction(false, None), true);
        assert!(tool.validate(true).unwrap_err().contains("reason"));
        let tool = ToolRecord::from_sample(&ok_tool(1).with_correction(true, None), true);
        assert_eq!(tool.validate(true), Ok(()));
    }

    #[test]
    fn decode_errors_name_topic_and_log_time() {
        let cases: [(&[u8], &str); 5] = [
            (b"{\"tools\": [", "bad JSON"),
            (br#"{"tools":[{"handle":"0A","status":"ok","t":[1,2,3],"rms":0.1,"port_status":49,"frame":1}]}"#, "\"q\""),
            (br#"{"tools":[{"handle":"0a","status":"missing","port_status":49,"frame":1}]}"#, "bad handle"),
            (br#"{"tools":[{"handle":"0A","status":"lost"}]}"#, "lost"),
            (br#"{"tools":[{"handle":"0A","status":"ok","q":[1,0,0,0],"t":[1,2,3],"rms":0.1,"port_status":49,"frame":1e999}]}"#, "bad JSON"),
        ];
        for (body, needle) in cases {
            let err = TrackerFrame::decode(AURORA_FRAMES, 123_456_789, body).unwrap_err();
            let text = err.to_string();
            assert!(
                text.contains("/aurora/frames")
                    && text.contains("123456789")
                    && text.contains(needle),
                "{text}"
            );
        }
    }

    #[test]
    fn unknown_fields_are_ignored_and_absent_flags_read_false() {
        let body = br#"{"tools":[{"handle":"01","status":"ok","q":[1,0,0,0],"t":[1,2,3],"rms":0.1,
            "port_status":49,"frame":5,"colour":"red"}],"extra":1}"#;
        let frame = TrackerFrame::decode(REFERENCE_FRAMES, 1, body).unwrap();
        let tool = &frame.tools[0];
        assert_eq!(tool.handle, 1);
        assert!(!tool.out_of_volume && !tool.partially_out_of_volume);
        assert_eq!(tool.t, Some([1.0, 2.0, 3.0]));
    }

    #[test]
    fn frame_record_capacity_is_enforced() {
        let mut frame = FrameRecord::new(5);
        for h in 0..MAX_TOOLS {
            frame.push(ToolSample::disabled(h as u8)).unwrap();
        }
        let err = frame.push(ToolSample::disabled(99)).unwrap_err();
        assert!(matches!(
            err,
            crate::Error::TooManyTools { count: 17, max: 16 }
        ));
        assert_eq!(frame.len(), MAX_TOOLS);
        assert_eq!(frame.tools()[15].handle, 15);
    }

    #[test]
    fn encode_refuses_non_finite_values() {
        let mut tool = ok_tool(1);
        tool.q[2] = f64::INFINITY;
        let frame = FrameRecord::from_tools(77, &[tool]).unwrap();
        let mut out = Vec::new();
        let err = TrackerFrame::encode_record(FrameTopic::AuroraFrames, &frame, &mut out)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("/aurora/frames") && err.contains("77"),
            "{err}"
        );
    }

    #[test]
    fn foxglove_transforms_are_metres_xyzw_and_ok_only() {
        let frame = FrameRecord::from_tools(
            1_700_000_000_123_456_789,
            &[ok_tool(0x0A), ToolSample::missing(0x0B, 0x31, 3)],
        )
        .unwrap();
        let fx = FrameTransforms::from_record(&frame);
        assert_eq!(fx.transforms.len(), 1);
        let t = &fx.transforms[0];
        assert_eq!(t.parent_frame_id, "aurora");
        assert_eq!(t.child_frame_id, "sensor_0A");
        assert_eq!(
            t.timestamp,
            FoxgloveTime {
                sec: 1_700_000_000,
                nsec: 123_456_789
            }
        );
        assert!((t.translation.x - 0.0125).abs() < 1e-15);
        assert!((t.translation.y + 0.00325).abs() < 1e-15);
        assert!((t.translation.z + 0.25).abs() < 1e-15);
        assert_eq!(
            (t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w),
            (0.5, -0.5, 0.5, 0.5)
        );
        let json: serde_json::Value = serde_json::to_value(&fx).unwrap();
        assert_eq!(json["transforms"][0]["rotation"]["w"], 0.5);
        assert_eq!(json["transforms"][0]["timestamp"]["nsec"], 123_456_789);
    }

    #[test]
    fn serial_round_trip_and_hex_form() {
        let mut out = Vec::new();
        SerialMessage::encode_into(SerialDirection::ToDevice, b"BX 0801\r", &mut out);
        assert_eq!(
            std::str::from_utf8(&out).unwrap(),
            r#"{"direction":"to_device","hex":"425820303830310d"}"#
        );
        let back = SerialMessage::decode(SERIAL, 1, &out).unwrap();
        assert_eq!(back.direction, SerialDirection::ToDevice);
        assert_eq!(back.bytes, b"BX 0801\r");
        let err = SerialMessage::decode(SERIAL, 9, br#"{"direction":"to_device","hex":"4g"}"#)
            .unwrap_err()
            .to_string();
        assert!(err.contains("/emcal/serial") && err.contains(" 9"), "{err}");
    }

    #[test]
    fn events_serialize_with_kind_tag() {
        let e = Event::FrameGap {
            port: Port::Aurora,
            handle: 0x0A,
            last_frame: 10,
            next_frame: 13,
        };
        let json = serde_json::to_string(&e).unwrap();
        assert_eq!(
            json,
            r#"{"kind":"frame_gap","port":"aurora","handle":"0A","last_frame":10,"next_frame":13}"#
        );
        assert_eq!(Event::decode(EVENTS, 0, json.as_bytes()).unwrap(), e);
        let json = serde_json::to_string(&Event::RecordsDropped { count: 4 }).unwrap();
        assert_eq!(json, r#"{"kind":"records_dropped","count":4}"#);
    }

    #[test]
    fn json_schemas_are_valid_json() {
        for s in [
            TRACKER_FRAME_JSON_SCHEMA,
            FRAME_TRANSFORMS_JSON_SCHEMA,
            SERIAL_JSON_SCHEMA,
            EVENT_JSON_SCHEMA,
        ] {
            let v: serde_json::Value = serde_json::from_str(s).unwrap();
            assert!(v["title"].is_string());
        }
    }

    fn sample() -> impl Strategy<Value = ToolSample> {
        let finite = -1e4f64..1e4;
        (
            any::<u8>(),
            0usize..4,
            proptest::array::uniform4(finite.clone()),
            proptest::array::uniform3(finite.clone()),
            0.0f64..10.0,
            any::<u32>(),
            any::<u32>(),
            proptest::option::of(any::<bool>()),
            0usize..4,
        )
            .prop_map(
                |(handle, status, q, t, rms, ps, frame, corrected, reason)| {
                    let mut s = match status {
                        0 => ToolSample::ok(handle, q, t, rms, ps, frame),
                        1 => ToolSample::missing(handle, ps, frame),
                        2 => ToolSample::disabled(handle),
                        _ => ToolSample::unoccupied(handle),
                    };
                    let reason = [
                        Reason::OutsideBox,
                        Reason::BoundExceeded,
                        Reason::NotOk,
                        Reason::NotSelected,
                    ][reason];
                    s = s.with_correction(corrected.unwrap_or(true), Some(reason));
                    s
                },
            )
    }

    proptest! {
        #[test]
        fn encode_decode_round_trip(tools in proptest::collection::vec(sample(), 0..=MAX_TOOLS),
                                    log_time in any::<u64>(), corrected_topic in any::<bool>()) {
            let topic = if corrected_topic { FrameTopic::AuroraCorrected } else { FrameTopic::AuroraFrames };
            let frame = FrameRecord::from_tools(log_time, &tools).unwrap();
            let mut out = Vec::new();
            TrackerFrame::encode_record(topic, &frame, &mut out).unwrap();
            let back = TrackerFrame::decode(topic.name(), log_time, &out).unwrap();
            prop_assert_eq!(&back, &TrackerFrame::from_record(&frame, corrected_topic));
            let record = back.to_record(log_time).unwrap();
            for (a, b) in record.tools().iter().zip(frame.tools()) {
                prop_assert_eq!(a.handle, b.handle);
                prop_assert_eq!(a.status, b.status);
                if b.status == ToolStatus::Ok {
                    prop_assert_eq!(a.q, b.q);
                    prop_assert_eq!(a.t, b.t);
                    prop_assert_eq!(a.rms, b.rms);
                }
            }
        }

        #[test]
        fn decode_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = TrackerFrame::decode(AURORA_FRAMES, 0, &bytes);
        }
    }
}
