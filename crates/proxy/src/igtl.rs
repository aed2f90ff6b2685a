//! Frame records to OpenIGTLink `TRANSFORM` messages, pure and allocation-free.
//!
//! [`IgtlEncoder::encode`] turns one BX/TX reply (the raw [`FrameRecord`] and, with a
//! calibration, its corrected twin, both as the log gets them) into wire-ready messages in a
//! fixed buffer ([`FrameMessages`]):
//!
//! - per `ok` tool, `Sensor<handle>ToTracker` with the corrected pose (the raw pose when there is
//!   no calibration, or the tool was passed raw: exactly the `/aurora/corrected` pose), a 4 × 4 in
//!   millimetres from the quaternion and translation;
//! - with [`IgtlConfig::raw`], also `Sensor<handle>RawToTracker` with the `/aurora/frames` pose;
//! - timestamp: the frame's `log_time`;
//! - tools that are not `ok` send nothing (as PLUS does by default), and a frame number a tool
//!   already sent (a client polling faster than the device) is not sent again.
//!
//! The socket side (queues, clients) is the binary's `io::igtl`.

use emcal_igtl::{
    DeviceName, Envelope, HeaderVersion, TRANSFORM_MESSAGE_LEN, Timestamp, Transform, encode,
};
use emcal_log::{FrameRecord, MAX_TOOLS, ToolSample, ToolStatus};

/// Room for one message: a `TRANSFORM` of header version 2 (58 + 12 + 48 + 2 bytes) or a small
/// `STATUS` / `CAPABILITY` reply.
pub const SLOT: usize = 128;
/// Messages one frame can give: a corrected and a raw transform per tool.
pub const MAX_FRAME_MESSAGES: usize = 2 * MAX_TOOLS;

const _: () = assert!(TRANSFORM_MESSAGE_LEN + 14 <= SLOT);

/// What the server sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IgtlConfig {
    /// Header version of every message (1: what Slicer expects by default).
    pub version: HeaderVersion,
    /// Also send `Sensor<handle>RawToTracker` with the raw pose.
    pub raw: bool,
}

impl Default for IgtlConfig {
    fn default() -> Self {
        IgtlConfig {
            version: HeaderVersion::V1,
            raw: false,
        }
    }
}

/// One encoded message in a fixed slot.
#[derive(Debug, Clone, Copy)]
pub struct Slot {
    len: u8,
    /// The frame's `log_time` for a transform, 0 for anything else.
    log_time: u64,
    bytes: [u8; SLOT],
}

impl Default for Slot {
    fn default() -> Self {
        Slot {
            len: 0,
            log_time: 0,
            bytes: [0; SLOT],
        }
    }
}

impl Slot {
    /// The message bytes.
    pub fn bytes(&self) -> &[u8] {
        self.bytes.get(..usize::from(self.len)).unwrap_or(&[])
    }

    /// The `log_time` of the frame a transform came from (0: not a transform).
    pub fn log_time(&self) -> u64 {
        self.log_time
    }

    /// A slot holding `bytes`; `None` when they do not fit.
    pub fn from_bytes(bytes: &[u8]) -> Option<Slot> {
        let mut slot = Slot::default();
        slot.bytes.get_mut(..bytes.len())?.copy_from_slice(bytes);
        slot.len = u8::try_from(bytes.len()).ok()?;
        Some(slot)
    }

    /// Encodes `content` under `envelope` into a new slot.
    pub fn encode<C: emcal_igtl::Content + ?Sized>(
        envelope: &Envelope<'_>,
        content: &C,
    ) -> emcal_igtl::Result<Slot> {
        let mut slot = Slot::default();
        let n = encode(&mut slot.bytes, envelope, content)?;
        // `encode` refuses more than SLOT bytes, so `n` fits a u8.
        slot.len = u8::try_from(n).unwrap_or(0);
        Ok(slot)
    }
}

/// The messages of one frame.
#[derive(Debug, Clone)]
pub struct FrameMessages {
    len: usize,
    slots: [Slot; MAX_FRAME_MESSAGES],
}

impl Default for FrameMessages {
    fn default() -> Self {
        FrameMessages {
            len: 0,
            slots: [Slot::default(); MAX_FRAME_MESSAGES],
        }
    }
}

impl FrameMessages {
    /// The messages, in the order of the frame's tools (corrected before raw per tool).
    pub fn slots(&self) -> &[Slot] {
        self.slots.get(..self.len).unwrap_or(&[])
    }

    fn push(&mut self, slot: Slot) {
        if let Some(s) = self.slots.get_mut(self.len) {
            *s = slot;
            self.len += 1;
        }
    }
}

/// Counters of an [`IgtlEncoder`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EncoderStats {
    /// Frames encoded.
    pub frames: u64,
    /// Transform messages made.
    pub transforms: u64,
    /// Tool samples not sent because their frame number was already sent.
    pub repeats: u64,
    /// Tool samples not sent because the pose could not be encoded (non-finite, zero quaternion).
    pub bad_poses: u64,
}

/// Frame records to messages; remembers the last frame number sent per handle.
#[derive(Debug, Clone)]
pub struct IgtlEncoder {
    config: IgtlConfig,
    last_frame: [Option<u32>; 256],
    message_id: u32,
    stats: EncoderStats,
}

impl IgtlEncoder {
    /// An encoder with `config`.
    pub fn new(config: IgtlConfig) -> Self {
        IgtlEncoder {
            config,
            last_frame: [None; 256],
            message_id: 0,
            stats: EncoderStats::default(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> IgtlConfig {
        self.config
    }

    /// The counters so far.
    pub fn stats(&self) -> EncoderStats {
        self.stats
    }

    /// Forgets the frame numbers sent (the device was restarted and counts afresh).
    pub fn reset(&mut self) {
        self.last_frame = [None; 256];
    }

    /// The envelope of the next message named `name` at `timestamp`.
    pub fn envelope(&mut self, name: DeviceName, timestamp: Timestamp) -> Envelope<'static> {
        let envelope = match self.config.version {
            HeaderVersion::V1 => Envelope::v1(name, timestamp),
            HeaderVersion::V2 => Envelope::v2(name, timestamp).with_message_id(self.message_id),
        };
        self.message_id = self.message_id.wrapping_add(1);
        envelope
    }

    /// The messages of one reply into `out` (replacing what it held). `corrected`, when given,
    /// holds the same tools in the same order as `raw` (the log's contract).
    pub fn encode(
        &mut self,
        raw: &FrameRecord,
        corrected: Option<&FrameRecord>,
        out: &mut FrameMessages,
    ) {
        out.len = 0;
        self.stats.frames += 1;
        let Ok(timestamp) = Timestamp::from_unix_nanos(raw.log_time) else {
            return;
        };
        for (i, tool) in raw.tools().iter().enumerate() {
            if tool.status != ToolStatus::Ok {
                continue;
            }
            let last = self.last_frame.get_mut(usize::from(tool.handle));
            if let (Some(Some(prev)), Some(frame)) = (last.as_deref(), tool.frame)
                && *prev == frame
            {
                self.stats.repeats += 1;
                continue;
            }
            if let Some(slot) = last {
                *slot = tool.frame;
            }
            let shown = corrected
                .and_then(|c| c.tools().get(i))
                .filter(|c| c.handle == tool.handle && c.status == ToolStatus::Ok)
                .unwrap_or(tool);
            self.push_tool(shown, false, (raw.log_time, timestamp), out);
            if self.config.raw {
                self.push_tool(tool, true, (raw.log_time, timestamp), out);
            }
        }
    }

    fn push_tool(
        &mut self,
        tool: &ToolSample,
        raw: bool,
        (log_time, timestamp): (u64, Timestamp),
        out: &mut FrameMessages,
    ) {
        let name = transform_name(tool.handle, raw);
        let Ok(name) = DeviceName::new(name.as_str()) else {
            return;
        };
        let Ok(pose) = Transform::from_quaternion(tool.q, tool.t) else {
            self.stats.bad_poses += 1;
            return;
        };
        let envelope = self.envelope(name, timestamp);
        if let Ok(mut slot) = Slot::encode(&envelope, &pose) {
            slot.log_time = log_time;
            out.push(slot);
            self.stats.transforms += 1;
        }
    }
}

/// `Sensor<handle>ToTracker` or `Sensor<handle>RawToTracker`, on the stack.
pub fn transform_name(handle: u8, raw: bool) -> NameBuf {
    const HEX: &[u8; 16] = b"0123456789ABCDEF";
    let mut name = NameBuf::default();
    name.put(b"Sensor");
    name.put(&[
        HEX[usize::from(handle >> 4)],
        HEX[usize::from(handle & 0xF)],
    ]);
    if raw {
        name.put(b"Raw");
    }
    name.put(b"ToTracker");
    name
}

/// A short ASCII name built without allocating (at most 20 bytes, the device-name field).
#[derive(Debug, Clone, Copy, Default)]
pub struct NameBuf {
    len: usize,
    bytes: [u8; 20],
}

impl NameBuf {
    fn put(&mut self, part: &[u8]) {
        if let Some(dst) = self.bytes.get_mut(self.len..self.len + part.len()) {
            dst.copy_from_slice(part);
            self.len += part.len();
        }
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        std::str::from_utf8(self.bytes.get(..self.len).unwrap_or(&[])).unwrap_or("")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use emcal_igtl::{Body, Decoder};

    fn decode_all(msgs: &FrameMessages) -> Vec<(String, u64, Transform)> {
        let mut d = Decoder::new();
        for s in msgs.slots() {
            d.push(s.bytes());
        }
        let mut out = Vec::new();
        while let Some(m) = d.next_message().unwrap() {
            let Body::Transform(t) = m.body().unwrap() else {
                panic!("not a transform")
            };
            out.push((
                m.header.device_name.as_str().to_owned(),
                m.header.timestamp.unix_nanos(),
                t,
            ));
        }
        out
    }

    fn frame(log_time: u64, tools: &[ToolSample]) -> FrameRecord {
        FrameRecord::from_tools(log_time, tools).unwrap()
    }

    #[test]
    fn names() {
        assert_eq!(transform_name(0x0A, false).as_str(), "Sensor0AToTracker");
        assert_eq!(transform_name(0xFF, true).as_str(), "SensorFFRawToTracker");
    }

    #[test]
    fn corrected_raw_missing_and_repeats() {
        let q = [0.5f64.sqrt(), 0.0, 0.0, 0.5f64.sqrt()];
        let raw = frame(
            1_700_000_000_123_456_789,
            &[
                ToolSample::ok(0x0A, q, [1.0, 2.0, 3.0], 0.1, 0x31, 7),
                ToolSample {
                    handle: 0x0B,
                    status: ToolStatus::Missing,
                    port_status: Some(0x31),
                    frame: Some(7),
                    ..ToolSample::default()
                },
            ],
        );
        let mut corr = raw;
        corr.tools_mut()[0].t = [1.5, 2.0, 3.0];
        let mut enc = IgtlEncoder::new(IgtlConfig {
            version: HeaderVersion::V1,
            raw: true,
        });
        let mut out = FrameMessages::default();
        enc.encode(&raw, Some(&corr), &mut out);
        let got = decode_all(&out);
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].0, "Sensor0AToTracker");
        assert_eq!(got[1].0, "Sensor0ARawToTracker");
        let ts = Timestamp::from_unix_nanos(raw.log_time)
            .unwrap()
            .unix_nanos();
        assert_eq!(got[0].1, ts);
        assert!((raw.log_time as i64 - ts as i64).abs() < 2);
        assert_eq!(got[0].2.matrix4()[0][3], 1.5);
        assert_eq!(got[1].2.matrix4()[0][3], 1.0);
        assert!((got[0].2.matrix4()[1][0] - 1.0).abs() < 1e-6);
        // The same frame number again: nothing.
        enc.encode(&raw, Some(&corr), &mut out);
        assert!(out.slots().is_empty());
        assert_eq!(enc.stats().repeats, 1);
        // Without a calibration the raw pose is the one shown.
        let mut next = raw;
        next.tools_mut()[0].frame = Some(8);
        let mut plain = IgtlEncoder::new(IgtlConfig::default());
        plain.encode(&next, None, &mut out);
        let got = decode_all(&out);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].2.matrix4()[0][3], 1.0);
    }

    #[test]
    fn version_two_and_bad_pose() {
        let raw = frame(
            5,
            &[
                ToolSample::ok(0x01, [0.0; 4], [0.0; 3], 0.0, 0x31, 1),
                ToolSample::ok(0x02, [1.0, 0.0, 0.0, 0.0], [0.0; 3], 0.0, 0x31, 1),
            ],
        );
        let mut enc = IgtlEncoder::new(IgtlConfig {
            version: HeaderVersion::V2,
            raw: false,
        });
        let mut out = FrameMessages::default();
        enc.encode(&raw, None, &mut out);
        assert_eq!(out.slots().len(), 1);
        assert_eq!(enc.stats().bad_poses, 1);
        let mut d = Decoder::new();
        d.push(out.slots()[0].bytes());
        let m = d.next_message().unwrap().unwrap();
        assert_eq!(m.header.version, HeaderVersion::V2);
        assert_eq!(m.header.device_name.as_str(), "Sensor02ToTracker");
    }
}
