//! Serial bytes (`/emcal/serial`) and session events (`/emcal/events`).

use serde::{Deserialize, Serialize};

use super::*;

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
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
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
    /// The proxy's distortion monitor raised or cleared its alarm (`--monitor`).
    DistortionAlarm {
        /// Raised or cleared.
        state: AlarmState,
        /// What is monitored (`"fixed:0B"`, `"pair:0A:0B"`).
        spec: MonitorSpec,
        /// The filtered position deviation from the reference (mm).
        deviation_mm: f64,
        /// The filtered orientation deviation from the reference (degrees).
        deviation_deg: f64,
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
