//! The message contract: topics, schemas, tool and frame types, JSON encoding and validation.
//!
//! Everything here follows `interfaces.md` ("MCAP logs"). Two representations of a tracker frame
//! exist on purpose:
//! - [`FrameRecord`] / [`ToolSample`]: fixed size, `Copy`, no heap. The real-time path (proxy,
//!   recorder) fills these and hands them to the logger thread without allocating.
//! - [`TrackerFrame`] / [`ToolRecord`]: the serde form of the JSON message body, used when
//!   encoding on the logger thread and when reading logs back.

mod alarm;
mod foxglove;
mod json;
mod realtime;
mod serial;

pub use alarm::*;
pub use foxglove::*;
pub use json::*;
pub use realtime::*;
pub use serial::*;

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
          "reason": {"enum": ["outside_box", "bound_exceeded", "not_ok", "not_selected", "outside_orientations"], "description": "only on /aurora/corrected, when corrected is false: why not"},
          "tapered": {"type": "boolean", "description": "only on /aurora/corrected, on a corrected tool: the correction was applied only partly (just outside the box's faces or past the safety bound, where it fades to zero so the pose moves continuously); absent reads as false"},
          "expected_error": {"type": "object", "required": ["pos_mm", "rot_deg"], "properties": {"pos_mm": {"type": "number"}, "rot_deg": {"type": "number"}}, "description": "only on /aurora/corrected, on a corrected tool whose calibration has an expected error: the 95 % bound of the remaining error at that pose (mm, degrees)"}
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
    fn a_tapered_tool_is_corrected_without_a_reason_and_old_logs_read_the_same() {
        let tapered = ToolRecord::from_sample(&ok_tool(5).tapered(), true);
        let json = serde_json::to_string(&tapered).unwrap();
        assert!(
            json.contains(r#""corrected":true,"tapered":true"#),
            "{json}"
        );
        assert!(!json.contains("reason"), "{json}");
        assert_eq!(tapered.validate(true), Ok(()));
        let whole = serde_json::to_string(&ToolRecord::from_sample(
            &ok_tool(5).with_correction(true, None),
            true,
        ))
        .unwrap();
        assert!(!whole.contains("tapered"), "absent when false: {whole}");
        // A log written before the field carried the taper as a reason on a corrected tool.
        let old = json.replace(r#""tapered":true"#, r#""reason":"edge_taper""#);
        let old: ToolRecord = serde_json::from_str(&old).unwrap();
        assert_eq!(old.validate(true), Ok(()));
        let sample = old.to_sample();
        assert!(sample.tapered && sample.reason.is_none(), "{sample:?}");
        assert_eq!(ToolRecord::from_sample(&sample, true), tapered);
        // Not corrected and tapered contradicts itself.
        let mut bad = tapered;
        bad.corrected = Some(false);
        bad.reason = Some(Reason::OutsideBox);
        assert!(bad.validate(true).unwrap_err().contains("tapered"));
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
