//! [`LogWriter`]: the MCAP writer of the contract.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;
use std::time::{Duration, Instant};

use mcap::records::MessageHeader;

use crate::schema::{
    EVENT_JSON_SCHEMA, EVENT_SCHEMA, EVENTS, Event, FRAME_TRANSFORMS_JSON_SCHEMA,
    FRAME_TRANSFORMS_SCHEMA, FoxgloveTopic, FrameRecord, FrameTopic, FrameTransforms,
    MESSAGE_ENCODING, SCHEMA_ENCODING, SERIAL, SERIAL_JSON_SCHEMA, SERIAL_SCHEMA, SerialDirection,
    SerialMessage, TRACKER_FRAME_JSON_SCHEMA, TRACKER_FRAME_SCHEMA, TrackerFrame,
};
use crate::{Error, Result};

/// Chunk compression.
///
/// The default is LZ4: several times cheaper than zstd per byte on the logger thread, which
/// shares two cores with the proxy; zstd gives smaller files for archiving.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub enum Compression {
    /// LZ4 frames (the default).
    #[default]
    Lz4,
    /// Zstandard.
    Zstd,
    /// No compression.
    None,
}

/// Options of a [`LogWriter`].
#[derive(Debug, Clone)]
pub struct LogOptions {
    /// Chunk compression.
    pub compression: Compression,
    /// Close the open chunk once it spans this much log time (ns).
    pub chunk_log_interval_ns: u64,
    /// Close the open chunk once it has been open this long (wall clock).
    pub chunk_wall_interval: Duration,
    /// Close the open chunk once it holds this many uncompressed bytes.
    pub chunk_size: u64,
    /// Mirror `/aurora/frames` and `/aurora/corrected` onto the Foxglove topics.
    pub foxglove: bool,
    /// `false` for sinks that cannot seek (wrap them in [`crate::NoSeek`]); chunks are then
    /// buffered in memory (at most `chunk_size` plus one message) before being written.
    pub seekable: bool,
}

impl Default for LogOptions {
    fn default() -> Self {
        LogOptions {
            compression: Compression::Lz4,
            chunk_log_interval_ns: 1_000_000_000,
            chunk_wall_interval: Duration::from_secs(1),
            chunk_size: 1024 * 1024,
            foxglove: true,
            seekable: true,
        }
    }
}

impl LogOptions {
    /// Sets [`LogOptions::compression`].
    pub fn with_compression(mut self, compression: Compression) -> Self {
        self.compression = compression;
        self
    }
    /// Sets [`LogOptions::chunk_log_interval_ns`].
    pub fn with_chunk_log_interval_ns(mut self, ns: u64) -> Self {
        self.chunk_log_interval_ns = ns;
        self
    }
    /// Sets [`LogOptions::chunk_wall_interval`].
    pub fn with_chunk_wall_interval(mut self, interval: Duration) -> Self {
        self.chunk_wall_interval = interval;
        self
    }
    /// Sets [`LogOptions::chunk_size`].
    pub fn with_chunk_size(mut self, bytes: u64) -> Self {
        self.chunk_size = bytes;
        self
    }
    /// Sets [`LogOptions::foxglove`].
    pub fn with_foxglove(mut self, foxglove: bool) -> Self {
        self.foxglove = foxglove;
        self
    }
    /// Sets [`LogOptions::seekable`].
    pub fn with_seekable(mut self, seekable: bool) -> Self {
        self.seekable = seekable;
        self
    }
}

/// Name of the session metadata record.
pub const SESSION_METADATA: &str = "emcal.session";
/// Name of the calibration attachment.
pub const CALIBRATION_ATTACHMENT: &str = "calibration.json";
/// Media type of the calibration attachment.
pub const CALIBRATION_MEDIA_TYPE: &str = "application/json";

/// Session metadata (written as the `emcal.session` metadata record).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SessionInfo {
    /// The device's `VER` reply text.
    pub device_version: Option<String>,
    /// The system serial number (`NDI S/N` of `VER 0`).
    pub device_serial: Option<String>,
    /// The emcal version that wrote the log.
    pub emcal_version: Option<String>,
    /// The SHA-256 of the calibration in use.
    pub calibration_sha256: Option<String>,
    /// Anything else (key, value).
    pub extra: BTreeMap<String, String>,
}

impl SessionInfo {
    /// The metadata map: keys `device_version`, `device_serial`, `emcal_version`,
    /// `calibration_sha256` (those that are known) plus `extra`.
    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut map = self.extra.clone();
        let fields = [
            ("device_version", &self.device_version),
            ("device_serial", &self.device_serial),
            ("emcal_version", &self.emcal_version),
            ("calibration_sha256", &self.calibration_sha256),
        ];
        for (key, value) in fields {
            if let Some(value) = value {
                map.insert(key.to_owned(), value.clone());
            }
        }
        map
    }
}

/// The schema and channel a raw (copied) message belongs to.
#[derive(Debug, Clone, Copy)]
pub struct RawChannel<'a> {
    /// Topic.
    pub topic: &'a str,
    /// Message encoding.
    pub message_encoding: &'a str,
    /// Channel metadata.
    pub metadata: &'a BTreeMap<String, String>,
    /// Schema (name, encoding, data), if the channel has one.
    pub schema: Option<(&'a str, &'a str, &'a [u8])>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Open,
    Failed,
    Finished,
}

// Index of the known channels in `LogWriter::known`.
const KNOWN: usize = 9;
fn known_index_frame(topic: FrameTopic) -> usize {
    match topic {
        FrameTopic::AuroraFrames => 0,
        FrameTopic::AuroraCorrected => 1,
        FrameTopic::ReferenceFrames => 2,
        FrameTopic::TruthAurora => 3,
        FrameTopic::TruthReference => 4,
    }
}
fn known_index_foxglove(topic: FoxgloveTopic) -> usize {
    match topic {
        FoxgloveTopic::Raw => 5,
        FoxgloveTopic::Corrected => 6,
    }
}
const SERIAL_INDEX: usize = 7;
const EVENTS_INDEX: usize = 8;

/// Writes an emcal MCAP log.
///
/// Schemas and channels are registered lazily, the first time a topic is written. `log_time` =
/// `publish_time`; sequence numbers count per channel from 0. A chunk is closed once it spans
/// [`LogOptions::chunk_log_interval_ns`] of log time or has been open
/// [`LogOptions::chunk_wall_interval`], checked on every write and by [`LogWriter::maybe_flush`],
/// so a log cut by a crash reads back up to about one interval before the cut. Every failure is a
/// value: after a failed write the writer refuses further writes with [`Error::Closed`].
pub struct LogWriter<W: Write + Seek> {
    mcap: mcap::Writer<W>,
    state: State,
    options: LogOptions,
    known: [Option<u16>; KNOWN],
    raw_channels: HashMap<String, u16>,
    sequences: HashMap<u16, u32>,
    buf: Vec<u8>,
    chunk_open: Option<(u64, Instant)>,
    messages: u64,
}

impl<W: Write + Seek> std::fmt::Debug for LogWriter<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogWriter")
            .field("state", &self.state)
            .field("options", &self.options)
            .field("messages", &self.messages)
            .finish_non_exhaustive()
    }
}

impl LogWriter<BufWriter<File>> {
    /// Creates (truncates) the file at `path` and writes a log into it.
    pub fn create(path: impl AsRef<Path>, options: LogOptions) -> Result<Self> {
        let file = File::create(path)?;
        LogWriter::new(BufWriter::with_capacity(64 * 1024, file), options)
    }
}

impl<W: Write + Seek> LogWriter<W> {
    /// Starts a log on `sink` (writes the magic and header).
    pub fn new(sink: W, options: LogOptions) -> Result<Self> {
        let compression = match options.compression {
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::None => None,
        };
        let write_options = mcap::WriteOptions::new()
            .compression(compression)
            .profile("")
            .library(concat!("emcal-log/", env!("CARGO_PKG_VERSION")))
            .chunk_size(Some(options.chunk_size))
            .disable_seeking(!options.seekable)
            .compression_threads(0);
        let mcap = mcap::Writer::with_options(sink, write_options)?;
        Ok(LogWriter {
            mcap,
            state: State::Open,
            options,
            known: [None; KNOWN],
            raw_channels: HashMap::new(),
            sequences: HashMap::new(),
            buf: Vec::with_capacity(4096),
            chunk_open: None,
            messages: 0,
        })
    }

    /// The options in use.
    pub fn options(&self) -> &LogOptions {
        &self.options
    }

    /// Messages written so far (every topic).
    pub fn messages_written(&self) -> u64 {
        self.messages
    }

    fn check_open(&self) -> Result<()> {
        match self.state {
            State::Open => Ok(()),
            State::Failed => Err(Error::Closed("an earlier write failed")),
            State::Finished => Err(Error::Closed("the log was finished")),
        }
    }

    // Runs an mcap operation; a failure poisons the writer.
    fn guard<T>(
        &mut self,
        f: impl FnOnce(&mut mcap::Writer<W>) -> mcap::McapResult<T>,
    ) -> Result<T> {
        self.check_open()?;
        match f(&mut self.mcap) {
            Ok(v) => Ok(v),
            Err(e) => {
                self.state = State::Failed;
                Err(e.into())
            }
        }
    }

    fn known_channel(
        &mut self,
        index: usize,
        topic: &str,
        schema: &str,
        schema_data: &str,
    ) -> Result<u16> {
        if let Some(Some(id)) = self.known.get(index) {
            return Ok(*id);
        }
        let id = self.guard(|w| {
            let schema_id = w.add_schema(schema, SCHEMA_ENCODING, schema_data.as_bytes())?;
            w.add_channel(schema_id, topic, MESSAGE_ENCODING, &BTreeMap::new())
        })?;
        if let Some(slot) = self.known.get_mut(index) {
            *slot = Some(id);
        }
        Ok(id)
    }

    // Writes `self.buf` as a message on `channel_id`.
    fn write_buf(&mut self, channel_id: u16, log_time: u64, publish_time: u64) -> Result<()> {
        let seq = self.sequences.entry(channel_id).or_insert(0);
        let sequence = *seq;
        *seq = seq.wrapping_add(1);
        let header = MessageHeader {
            channel_id,
            sequence,
            log_time,
            publish_time,
        };
        let buf = std::mem::take(&mut self.buf);
        let result = self.guard(|w| w.write_to_known_channel(&header, &buf));
        self.buf = buf;
        result?;
        self.messages += 1;
        let now = Instant::now();
        let (first, opened) = *self.chunk_open.get_or_insert((log_time, now));
        if log_time.abs_diff(first) >= self.options.chunk_log_interval_ns
            || now.duration_since(opened) >= self.options.chunk_wall_interval
        {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes one tracker frame on `topic` (and its Foxglove mirror when
    /// [`LogOptions::foxglove`] is set and the topic has one). Fails with
    /// [`Error::InvalidRecord`] when the frame breaks the contract (e.g. a NaN coordinate).
    pub fn frame(&mut self, topic: FrameTopic, frame: &FrameRecord) -> Result<()> {
        self.check_open()?;
        TrackerFrame::encode_record(topic, frame, &mut self.buf)?;
        let id = self.known_channel(
            known_index_frame(topic),
            topic.name(),
            TRACKER_FRAME_SCHEMA,
            TRACKER_FRAME_JSON_SCHEMA,
        )?;
        self.write_buf(id, frame.log_time, frame.log_time)?;
        if self.options.foxglove
            && let Some(mirror) = topic.foxglove_mirror()
        {
            self.foxglove(mirror, frame)?;
        }
        Ok(())
    }

    /// Writes the `foxglove.FrameTransforms` of `frame`'s `ok` tools on `topic`.
    pub fn foxglove(&mut self, topic: FoxgloveTopic, frame: &FrameRecord) -> Result<()> {
        self.check_open()?;
        let body = FrameTransforms::from_record(frame);
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, &body).map_err(|e| Error::InvalidRecord {
            topic: topic.name().to_owned(),
            log_time: frame.log_time,
            reason: e.to_string(),
        })?;
        let id = self.known_channel(
            known_index_foxglove(topic),
            topic.name(),
            FRAME_TRANSFORMS_SCHEMA,
            FRAME_TRANSFORMS_JSON_SCHEMA,
        )?;
        self.write_buf(id, frame.log_time, frame.log_time)
    }

    /// Writes a run of raw serial bytes on `/emcal/serial` (one message, however long).
    pub fn serial(
        &mut self,
        direction: SerialDirection,
        log_time: u64,
        bytes: &[u8],
    ) -> Result<()> {
        self.check_open()?;
        SerialMessage::encode_into(direction, bytes, &mut self.buf);
        let id = self.known_channel(SERIAL_INDEX, SERIAL, SERIAL_SCHEMA, SERIAL_JSON_SCHEMA)?;
        self.write_buf(id, log_time, log_time)
    }

    /// Writes a session event on `/emcal/events`.
    pub fn event(&mut self, log_time: u64, event: &Event) -> Result<()> {
        self.check_open()?;
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, event).map_err(|e| Error::InvalidRecord {
            topic: EVENTS.to_owned(),
            log_time,
            reason: e.to_string(),
        })?;
        let id = self.known_channel(EVENTS_INDEX, EVENTS, EVENT_SCHEMA, EVENT_JSON_SCHEMA)?;
        self.write_buf(id, log_time, log_time)
    }

    /// Writes a message verbatim on a channel described by `channel` (used to copy logs).
    /// The first message of a topic fixes that topic's channel for the rest of the log.
    pub fn raw_message(
        &mut self,
        channel: RawChannel<'_>,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<()> {
        self.check_open()?;
        let id = match self.raw_channels.get(channel.topic) {
            Some(id) => *id,
            None => {
                let id = self.guard(|w| {
                    let schema_id = match channel.schema {
                        Some((name, encoding, data)) => w.add_schema(name, encoding, data)?,
                        None => 0,
                    };
                    w.add_channel(
                        schema_id,
                        channel.topic,
                        channel.message_encoding,
                        channel.metadata,
                    )
                })?;
                self.raw_channels.insert(channel.topic.to_owned(), id);
                id
            }
        };
        self.buf.clear();
        self.buf.extend_from_slice(data);
        self.write_buf(id, log_time, publish_time)
    }

    /// Writes a metadata record (closes the open chunk first).
    pub fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) -> Result<()> {
        let record = mcap::records::Metadata {
            name: name.to_owned(),
            metadata: map.clone(),
        };
        self.guard(|w| w.write_metadata(&record))?;
        self.chunk_open = None;
        Ok(())
    }

    /// Writes the `emcal.session` metadata record.
    pub fn session(&mut self, info: &SessionInfo) -> Result<()> {
        self.metadata(SESSION_METADATA, &info.to_map())
    }

    /// Writes an attachment (closes the open chunk first).
    pub fn attachment(
        &mut self,
        log_time: u64,
        name: &str,
        media_type: &str,
        data: &[u8],
    ) -> Result<()> {
        let attachment = mcap::Attachment {
            log_time,
            create_time: log_time,
            name: name.to_owned(),
            media_type: media_type.to_owned(),
            data: std::borrow::Cow::Borrowed(data),
        };
        self.guard(|w| w.attach(&attachment))?;
        self.chunk_open = None;
        Ok(())
    }

    /// Attaches the calibration file (`calibration.json`, `application/json`).
    pub fn calibration(&mut self, log_time: u64, json: &str) -> Result<()> {
        self.attachment(
            log_time,
            CALIBRATION_ATTACHMENT,
            CALIBRATION_MEDIA_TYPE,
            json.as_bytes(),
        )
    }

    /// Closes the open chunk if it has been open longer than
    /// [`LogOptions::chunk_wall_interval`] at `now`; returns whether it did.
    pub fn maybe_flush(&mut self, now: Instant) -> Result<bool> {
        match self.chunk_open {
            Some((_, opened)) if now.duration_since(opened) >= self.options.chunk_wall_interval => {
                self.flush()?;
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    /// Closes the open chunk (if any) and flushes the sink: everything written so far is then
    /// readable from the sink even if the process dies.
    pub fn flush(&mut self) -> Result<()> {
        self.guard(|w| w.flush())?;
        self.chunk_open = None;
        Ok(())
    }

    /// Writes the summary, index and footer, flushes, and returns the sink.
    pub fn finish(mut self) -> Result<W> {
        self.guard(|w| w.finish().map(|_| ()))?;
        self.state = State::Finished;
        let mut sink = self.mcap.into_inner();
        sink.flush()?;
        Ok(sink)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::{
        AURORA_CORRECTED, AURORA_FRAMES, FOXGLOVE_CORRECTED, FOXGLOVE_RAW, Port, REFERENCE_FRAMES,
        Reason, ToolSample, ToolStatus,
    };
    use crate::test_util::{FailingSink, em_frame, read_all, write_log};
    use crate::{LogReader, LogRecord, NoSeek, ReaderOptions};
    use std::io::Cursor;

    fn every_status_frame(log_time: u64) -> FrameRecord {
        let mut partial =
            ToolSample::ok(0x0C, [0.0, 1.0, 0.0, 0.0], [-1.5, 2.0, 1e-9], 0.2, 0x91, 4);
        partial.partially_out_of_volume = true;
        FrameRecord::from_tools(
            log_time,
            &[
                ToolSample::ok(
                    0x0A,
                    [1.0, 0.0, 0.0, 0.0],
                    [12.5, -3.25, -250.0],
                    0.05,
                    0x71,
                    10231,
                ),
                ToolSample::missing(0x0B, 0x11, 10231),
                partial,
                ToolSample::disabled(0x0D),
                ToolSample::unoccupied(0xFF),
            ],
        )
        .unwrap()
    }

    #[test]
    fn round_trip_every_field_and_status() {
        let raw = every_status_frame(1_000);
        let mut corrected = raw;
        let reasons = [
            None,
            Some(Reason::NotOk),
            Some(Reason::OutsideBox),
            Some(Reason::NotSelected),
            Some(Reason::BoundExceeded),
        ];
        for (tool, reason) in corrected.tools_mut().iter_mut().zip(reasons) {
            *tool = tool.with_correction(reason.is_none(), reason);
        }
        corrected.tools_mut()[0].t[0] -= 0.5;
        let bytes = write_log(LogOptions::default(), |w| {
            w.frame(FrameTopic::AuroraFrames, &raw)?;
            w.frame(FrameTopic::AuroraCorrected, &corrected)?;
            w.frame(FrameTopic::ReferenceFrames, &raw)?;
            w.frame(FrameTopic::TruthAurora, &raw)?;
            w.frame(FrameTopic::TruthReference, &raw)
        });
        let (messages, reader) = read_all(&bytes);
        assert!(reader.truncation().is_none());
        let topics: Vec<&str> = messages.iter().map(|m| m.topic()).collect();
        assert_eq!(
            topics,
            [
                AURORA_FRAMES,
                FOXGLOVE_RAW,
                AURORA_CORRECTED,
                FOXGLOVE_CORRECTED,
                REFERENCE_FRAMES,
                "/truth/aurora",
                "/truth/reference"
            ]
        );
        for m in &messages {
            assert_eq!(m.log_time, 1_000);
            assert_eq!(m.publish_time, 1_000);
            if m.topic().starts_with("/foxglove") {
                assert_eq!(m.schema_name(), "foxglove.FrameTransforms");
                continue;
            }
            assert_eq!(m.schema_name(), "emcal.TrackerFrame");
            assert_eq!(m.channel.message_encoding, "json");
            assert_eq!(m.channel.schema.as_ref().unwrap().encoding, "jsonschema");
            let frame = m.tracker_frame().unwrap();
            let with_correction = m.topic() == AURORA_CORRECTED;
            let source = if with_correction { &corrected } else { &raw };
            let back = frame.to_record(m.log_time).unwrap();
            assert_eq!(back.len(), 5);
            for (a, b) in back.tools().iter().zip(source.tools()) {
                assert_eq!(a.handle, b.handle);
                assert_eq!(a.status, b.status);
                assert_eq!(a.out_of_volume, b.out_of_volume);
                assert_eq!(a.partially_out_of_volume, b.partially_out_of_volume);
                if b.status == ToolStatus::Ok {
                    assert_eq!((a.q, a.t, a.rms), (b.q, b.t, b.rms));
                }
                if matches!(b.status, ToolStatus::Ok | ToolStatus::Missing) {
                    assert_eq!((a.port_status, a.frame), (b.port_status, b.frame));
                } else {
                    assert_eq!((a.port_status, a.frame), (None, None));
                }
                if with_correction {
                    assert_eq!((a.corrected, a.reason), (b.corrected, b.reason));
                } else {
                    assert_eq!((a.corrected, a.reason), (None, None));
                }
            }
        }
        let corrected_frame = messages[2].tracker_frame().unwrap();
        assert_eq!(corrected_frame.tools[0].t, Some([12.0, -3.25, -250.0]));
        assert_eq!(corrected_frame.tools[0].corrected, Some(true));
        assert_eq!(corrected_frame.tools[1].reason, Some(Reason::NotOk));
    }

    #[test]
    fn sequences_count_per_channel_and_schemas_are_registered_once() {
        let bytes = write_log(LogOptions::default().with_foxglove(false), |w| {
            for i in 0..5 {
                w.frame(FrameTopic::AuroraFrames, &em_frame(i * 25, i as u32))?;
                w.frame(FrameTopic::ReferenceFrames, &em_frame(i * 25 + 3, i as u32))?;
            }
            Ok(())
        });
        let (messages, _) = read_all(&bytes);
        let seq: Vec<(String, u32)> = messages
            .iter()
            .map(|m| (m.topic().to_owned(), m.sequence))
            .collect();
        assert_eq!(seq[8], (AURORA_FRAMES.to_owned(), 4));
        assert_eq!(seq[9], (REFERENCE_FRAMES.to_owned(), 4));
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.schemas.len(), 1);
        assert_eq!(summary.channels.len(), 2);
        assert_eq!(summary.stats.unwrap().message_count, 10);
    }

    #[test]
    fn serial_events_metadata_attachment_round_trip() {
        let info = SessionInfo {
            device_version: Some("Aurora\nNDI S/N: P6-00012".to_owned()),
            device_serial: Some("P6-00012".to_owned()),
            emcal_version: Some("0.1.0".to_owned()),
            calibration_sha256: Some("ab".repeat(32)),
            extra: BTreeMap::new(),
        };
        let bytes = write_log(LogOptions::default(), |w| {
            w.session(&info)?;
            w.calibration(5, "{\"format\":\"emcal-calibration\"}")?;
            w.serial(SerialDirection::FromDevice, 10, b"OKAYA896\r")?;
            w.event(11, &Event::DeviceLost { port: Port::Aurora })?;
            w.event(
                12,
                &Event::DeviceReconnected {
                    port: Port::Aurora,
                    gap_ns: 5,
                },
            )
        });
        let mut reader = LogReader::new(Cursor::new(&bytes[..]), ReaderOptions::default());
        let records: Vec<LogRecord> = std::iter::from_fn(|| reader.next_record())
            .collect::<crate::Result<_>>()
            .unwrap();
        assert_eq!(records.len(), 5);
        let LogRecord::Metadata { name, map } = &records[0] else {
            panic!("{:?}", records[0])
        };
        assert_eq!(name, SESSION_METADATA);
        assert_eq!(
            map.get("device_serial").map(String::as_str),
            Some("P6-00012")
        );
        assert_eq!(
            map.get("device_version").map(String::as_str),
            Some("Aurora\nNDI S/N: P6-00012")
        );
        assert_eq!(map.get("calibration_sha256").map(String::len), Some(64));
        assert_eq!(map.get("emcal_version").map(String::as_str), Some("0.1.0"));
        let LogRecord::Attachment {
            name,
            media_type,
            data,
            log_time,
            ..
        } = &records[1]
        else {
            panic!()
        };
        assert_eq!(
            (name.as_str(), media_type.as_str(), *log_time),
            (CALIBRATION_ATTACHMENT, CALIBRATION_MEDIA_TYPE, 5)
        );
        assert_eq!(data, b"{\"format\":\"emcal-calibration\"}");
        let LogRecord::Message(serial) = &records[2] else {
            panic!()
        };
        assert_eq!(serial.topic(), SERIAL);
        let s = SerialMessage::decode(serial.topic(), serial.log_time, &serial.data).unwrap();
        assert_eq!(
            (s.direction, s.bytes.as_slice()),
            (SerialDirection::FromDevice, &b"OKAYA896\r"[..])
        );
        let LogRecord::Message(ev) = &records[4] else {
            panic!()
        };
        assert_eq!(ev.topic(), EVENTS);
        assert_eq!(
            Event::decode(ev.topic(), ev.log_time, &ev.data).unwrap(),
            Event::DeviceReconnected {
                port: Port::Aurora,
                gap_ns: 5
            }
        );
    }

    #[test]
    fn chunks_close_every_second_of_log_time() {
        // 40 Hz for 10 s: one chunk per second of log time (not one for the whole log).
        let bytes = write_log(LogOptions::default().with_foxglove(false), |w| {
            for i in 0..400u64 {
                w.frame(
                    FrameTopic::AuroraFrames,
                    &em_frame(i * 25_000_000, i as u32),
                )?;
            }
            Ok(())
        });
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.chunk_indexes.len(), 10);
        for c in &summary.chunk_indexes {
            assert!(c.message_end_time - c.message_start_time <= 1_000_000_000);
            assert_eq!(c.compression, "lz4");
        }
    }

    #[test]
    fn wall_clock_closes_an_idle_chunk() {
        let options = LogOptions::default().with_chunk_wall_interval(Duration::from_millis(0));
        let mut w = LogWriter::new(Cursor::new(Vec::new()), options).unwrap();
        // Interval 0: every write closes its chunk at once.
        w.frame(FrameTopic::ReferenceFrames, &em_frame(0, 0))
            .unwrap();
        assert!(!w.maybe_flush(Instant::now()).unwrap(), "nothing left open");
        let bytes = w.finish().unwrap().into_inner();
        assert_eq!(
            mcap::Summary::read(&bytes)
                .unwrap()
                .unwrap()
                .chunk_indexes
                .len(),
            1
        );

        let mut w = LogWriter::new(Cursor::new(Vec::new()), LogOptions::default()).unwrap();
        w.frame(FrameTopic::ReferenceFrames, &em_frame(0, 0))
            .unwrap();
        assert!(!w.maybe_flush(Instant::now()).unwrap());
        assert!(
            w.maybe_flush(Instant::now() + Duration::from_secs(2))
                .unwrap()
        );
    }

    #[test]
    fn zstd_and_uncompressed_and_non_seeking_logs_read_back() {
        for options in [
            LogOptions::default().with_compression(Compression::Zstd),
            LogOptions::default().with_compression(Compression::None),
        ] {
            let bytes = write_log(options, |w| {
                w.frame(FrameTopic::AuroraFrames, &em_frame(7, 1))
            });
            let (messages, reader) = read_all(&bytes);
            assert_eq!(messages.len(), 2);
            assert!(reader.truncation().is_none());
        }
        let mut w = LogWriter::new(
            NoSeek::new(Vec::new()),
            LogOptions::default().with_seekable(false),
        )
        .unwrap();
        for i in 0..100u64 {
            w.frame(
                FrameTopic::AuroraFrames,
                &em_frame(i * 25_000_000, i as u32),
            )
            .unwrap();
        }
        let bytes = w.finish().unwrap().into_inner();
        let (messages, reader) = read_all(&bytes);
        assert_eq!(messages.len(), 200);
        assert!(reader.truncation().is_none());
        assert_eq!(
            messages[198].tracker_frame().unwrap().tools[0].frame,
            Some(99)
        );
    }

    #[test]
    fn write_failure_is_an_error_value_not_a_panic() {
        for budget in [0usize, 10, 100, 2_000, 20_000] {
            let sink = FailingSink::new(budget);
            let Ok(mut w) = LogWriter::new(sink, LogOptions::default().with_chunk_size(512)) else {
                assert!(budget < 100, "header fits in {budget} bytes");
                continue;
            };
            let mut first_error = None;
            for i in 0..200u64 {
                if let Err(e) = w.frame(
                    FrameTopic::AuroraFrames,
                    &em_frame(i * 25_000_000, i as u32),
                ) {
                    first_error = Some(i);
                    // Every later call is refused as closed, never panics.
                    let again = w
                        .frame(FrameTopic::AuroraFrames, &em_frame(0, 0))
                        .unwrap_err();
                    assert!(matches!(again, Error::Closed(_)), "{again}; first: {e}");
                    assert!(w.metadata("x", &BTreeMap::new()).is_err());
                    assert!(w.flush().is_err());
                    break;
                }
            }
            assert!(first_error.is_some(), "budget {budget} must run out");
            assert!(w.finish().is_err());
        }
    }
}
