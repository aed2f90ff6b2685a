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
