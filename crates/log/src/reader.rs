//! [`LogReader`]: a streaming reader that tolerates logs cut by a crash, and the helpers built on
//! it ([`FrameStream`], [`read_frames`], [`topic_counts`], [`copy_through`]).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{Read, Seek, Write};
use std::path::Path;
use std::sync::Arc;

use mcap::McapError;
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::schema::{FrameTopic, MESSAGE_ENCODING, TRACKER_FRAME_SCHEMA, TrackerFrame};
use crate::writer::{LogWriter, RawChannel};
use crate::{Error, Result};

/// Options of a [`LogReader`].
#[derive(Debug, Clone)]
pub struct ReaderOptions {
    /// Largest single read from the source, bytes.
    pub read_size: usize,
    /// Largest record or (decompressed) chunk accepted, bytes: the bound on the reader's memory.
    pub record_length_limit: usize,
    /// Check chunk CRCs (before yielding any message of the chunk).
    pub validate_crcs: bool,
}

impl Default for ReaderOptions {
    fn default() -> Self {
        ReaderOptions {
            read_size: 64 * 1024,
            record_length_limit: 64 * 1024 * 1024,
            validate_crcs: true,
        }
    }
}

impl ReaderOptions {
    /// Sets [`ReaderOptions::read_size`] (at least 1).
    pub fn with_read_size(mut self, bytes: usize) -> Self {
        self.read_size = bytes.max(1);
        self
    }
    /// Sets [`ReaderOptions::record_length_limit`].
    pub fn with_record_length_limit(mut self, bytes: usize) -> Self {
        self.record_length_limit = bytes;
        self
    }
    /// Sets [`ReaderOptions::validate_crcs`].
    pub fn with_validate_crcs(mut self, validate: bool) -> Self {
        self.validate_crcs = validate;
        self
    }
}

/// A schema of the log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaInfo {
    /// Name (e.g. `emcal.TrackerFrame`).
    pub name: String,
    /// Encoding (e.g. `jsonschema`).
    pub encoding: String,
    /// The schema text.
    pub data: Vec<u8>,
}

/// A channel of the log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// Channel id in the file.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Message encoding (e.g. `json`).
    pub message_encoding: String,
    /// Channel metadata.
    pub metadata: BTreeMap<String, String>,
    /// Schema, if any.
    pub schema: Option<Arc<SchemaInfo>>,
}

/// One message, in file order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    /// Its channel (topic, schema).
    pub channel: Arc<ChannelInfo>,
    /// Sequence number.
    pub sequence: u32,
    /// `log_time`, ns.
    pub log_time: u64,
    /// `publish_time`, ns.
    pub publish_time: u64,
    /// The message body.
    pub data: Vec<u8>,
}

impl Message {
    /// The topic.
    pub fn topic(&self) -> &str {
        &self.channel.topic
    }

    /// The schema name (empty when the channel has no schema).
    pub fn schema_name(&self) -> &str {
        self.channel.schema.as_ref().map_or("", |s| s.name.as_str())
    }

    /// Decodes a tracker frame, checking schema, encoding and the contract's rules; every error
    /// names the topic and `log_time`.
    pub fn tracker_frame(&self) -> Result<TrackerFrame> {
        if self.schema_name() != TRACKER_FRAME_SCHEMA
            || self.channel.message_encoding != MESSAGE_ENCODING
        {
            return Err(Error::WrongSchema {
                topic: self.topic().to_owned(),
                log_time: self.log_time,
                expected: format!("{TRACKER_FRAME_SCHEMA} ({MESSAGE_ENCODING})"),
                found: format!(
                    "{} ({})",
                    if self.schema_name().is_empty() {
                        "no schema"
                    } else {
                        self.schema_name()
                    },
                    self.channel.message_encoding
                ),
            });
        }
        TrackerFrame::decode(self.topic(), self.log_time, &self.data)
    }
}

/// A metadata or attachment record, or a message, in file order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LogRecord {
    /// A message.
    Message(Message),
    /// A metadata record.
    Metadata {
        /// Name.
        name: String,
        /// Key-value pairs.
        map: BTreeMap<String, String>,
    },
    /// An attachment.
    Attachment {
        /// `log_time`, ns.
        log_time: u64,
        /// `create_time`, ns.
        create_time: u64,
        /// Name.
        name: String,
        /// Media type.
        media_type: String,
        /// Content.
        data: Vec<u8>,
    },
}

/// Why a log ended early: the data before this point was read completely.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Truncation {
    /// Bytes read from the source before the reader stopped.
    pub bytes_read: u64,
    /// What the reader found (the MCAP layer's words).
    pub cause: String,
}

impl std::fmt::Display for Truncation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "log is truncated after {} bytes ({}); every complete chunk before it was read",
            self.bytes_read, self.cause
        )
    }
}

/// Counters of a [`LogReader`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReaderStats {
    /// Bytes read from the source.
    pub bytes_read: u64,
    /// Messages yielded.
    pub messages: u64,
    /// Largest single read handed to the source (bounded by [`ReaderOptions::read_size`]).
    pub largest_read: usize,
    /// Largest record seen, bytes (bounded by [`ReaderOptions::record_length_limit`]).
    pub largest_record: usize,
}

/// Streams an MCAP log in file order with constant memory.
///
/// Built on mcap's sans-IO [`LinearReader`]: the source is read in pieces of at most
/// [`ReaderOptions::read_size`]; chunks are decompressed one at a time (and their CRC checked
/// before any of their messages is yielded), so memory is bounded by the largest chunk, not the
/// log. A log without footer or summary, or cut inside a chunk (a crash), yields every message
/// of its complete chunks and then ends; [`LogReader::truncation`] then says where and why.
pub struct LogReader<R: Read> {
    source: R,
    linear: LinearReader,
    read_size: usize,
    schemas: HashMap<u16, Arc<SchemaInfo>>,
    channels: HashMap<u16, Arc<ChannelInfo>>,
    truncation: Option<Truncation>,
    done: bool,
    stats: ReaderStats,
}

impl<R: Read> std::fmt::Debug for LogReader<R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogReader")
            .field("stats", &self.stats)
            .field("truncation", &self.truncation)
            .finish_non_exhaustive()
    }
}

impl LogReader<File> {
    /// Opens the log at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        Ok(LogReader::new(File::open(path)?, ReaderOptions::default()))
    }
}

// Errors of the MCAP layer that mean "the file stops here" rather than "the file is corrupt":
// the end of the file inside a record, or an unfinished chunk whose header still holds the
// writer's placeholder lengths.
fn is_truncation(error: &McapError) -> bool {
    matches!(
        error,
        McapError::UnexpectedEof
            | McapError::UnexpectedEoc
            | McapError::BadChunkLength { .. }
            | McapError::ChunkTooLarge(u64::MAX)
    )
}

impl<R: Read> LogReader<R> {
    /// Reads a log from `source`.
    pub fn new(source: R, options: ReaderOptions) -> Self {
        let linear_options = LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(options.validate_crcs)
            .with_validate_chunk_crcs(options.validate_crcs)
            .with_record_length_limit(options.record_length_limit);
        LogReader {
            source,
            linear: LinearReader::new_with_options(linear_options),
            read_size: options.read_size.max(1),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            truncation: None,
            done: false,
            stats: ReaderStats::default(),
        }
    }

    /// Why the log ended early, once the reader has reached its end (`None` for a complete log).
    pub fn truncation(&self) -> Option<&Truncation> {
        self.truncation.as_ref()
    }

    /// Counters so far.
    pub fn stats(&self) -> ReaderStats {
        self.stats
    }

    /// The channels seen so far.
    pub fn channels(&self) -> impl Iterator<Item = &Arc<ChannelInfo>> {
        self.channels.values()
    }

    /// The next message, metadata or attachment record; `None` at the end (check
    /// [`LogReader::truncation`]). After an error the reader yields nothing more.
    pub fn next_record(&mut self) -> Option<Result<LogRecord>> {
        if self.done {
            return None;
        }
        let result = self.next_inner();
        match &result {
            None | Some(Err(_)) => self.done = true,
            Some(Ok(LogRecord::Message(_))) => self.stats.messages += 1,
            Some(Ok(_)) => {}
        }
        result
    }

    fn next_inner(&mut self) -> Option<Result<LogRecord>> {
        loop {
            let event = match self.linear.next_event()? {
                Ok(event) => event,
                Err(e) if is_truncation(&e) => {
                    self.truncation = Some(Truncation {
                        bytes_read: self.stats.bytes_read,
                        cause: e.to_string(),
                    });
                    return None;
                }
                Err(e) => return Some(Err(e.into())),
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let want = need.clamp(1, self.read_size);
                    self.stats.largest_read = self.stats.largest_read.max(want);
                    let buf = self.linear.insert(want);
                    let n = loop {
                        match self.source.read(buf) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(e) => return Some(Err(e.into())),
                        }
                    };
                    self.linear.notify_read(n);
                    self.stats.bytes_read += n as u64;
                }
                LinearReadEvent::Record { opcode, data } => {
                    self.stats.largest_record = self.stats.largest_record.max(data.len());
                    let record = match mcap::parse_record(opcode, data) {
                        Ok(record) => record,
                        Err(e) => return Some(Err(e.into())),
                    };
                    match record {
                        Record::Schema { header, data } => {
                            self.schemas.entry(header.id).or_insert_with(|| {
                                Arc::new(SchemaInfo {
                                    name: header.name,
                                    encoding: header.encoding,
                                    data: data.into_owned(),
                                })
                            });
                        }
                        Record::Channel(channel) => {
                            if !self.channels.contains_key(&channel.id) {
                                let schema = self.schemas.get(&channel.schema_id).cloned();
                                self.channels.insert(
                                    channel.id,
                                    Arc::new(ChannelInfo {
                                        id: channel.id,
                                        topic: channel.topic,
                                        message_encoding: channel.message_encoding,
                                        metadata: channel.metadata,
                                        schema,
                                    }),
                                );
                            }
                        }
                        Record::Message { header, data } => {
                            let Some(channel) = self.channels.get(&header.channel_id) else {
                                return Some(Err(Error::UnknownChannel {
                                    channel_id: header.channel_id,
                                    log_time: header.log_time,
                                }));
                            };
                            return Some(Ok(LogRecord::Message(Message {
                                channel: Arc::clone(channel),
                                sequence: header.sequence,
                                log_time: header.log_time,
                                publish_time: header.publish_time,
                                data: data.into_owned(),
                            })));
                        }
                        Record::Metadata(m) => {
                            return Some(Ok(LogRecord::Metadata {
                                name: m.name,
                                map: m.metadata,
                            }));
                        }
                        Record::Attachment { header, data, .. } => {
                            return Some(Ok(LogRecord::Attachment {
                                log_time: header.log_time,
                                create_time: header.create_time,
                                name: header.name,
                                media_type: header.media_type,
                                data: data.into_owned(),
                            }));
                        }
                        _ => {}
                    }
                }
            }
        }
    }
}

impl<R: Read> Iterator for LogReader<R> {
    type Item = Result<Message>;

    /// The next message (metadata and attachments are skipped).
    fn next(&mut self) -> Option<Result<Message>> {
        loop {
            match self.next_record()? {
                Ok(LogRecord::Message(m)) => return Some(Ok(m)),
                Ok(_) => continue,
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

/// How many recent frame numbers per handle the de-duplication remembers.
const DEDUP_WINDOW: usize = 64;

// The recent frame numbers of one (topic, handle): a small ring, so that memory stays constant
// and a device whose frame counter restarts after a reset is not mistaken for repeats.
#[derive(Debug, Clone, Copy)]
struct RecentFrames {
    ring: [u32; DEDUP_WINDOW],
    len: usize,
    next: usize,
}

impl RecentFrames {
    fn new() -> Self {
        RecentFrames {
            ring: [0; DEDUP_WINDOW],
            len: 0,
            next: 0,
        }
    }

    // Records `frame`; false if it was already among the recent ones.
    fn insert(&mut self, frame: u32) -> bool {
        if self.ring.iter().take(self.len).any(|&f| f == frame) {
            return false;
        }
        if let Some(slot) = self.ring.get_mut(self.next) {
            *slot = frame;
        }
        self.next = (self.next + 1) % DEDUP_WINDOW;
        self.len = (self.len + 1).min(DEDUP_WINDOW);
        true
    }
}

/// A de-duplicated tracker frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameMessage {
    /// Topic.
    pub topic: String,
    /// `log_time`, ns.
    pub log_time: u64,
    /// The frame, without repeated tool records.
    pub frame: TrackerFrame,
}

/// Streams the tracker frames of some topics, first arrival of each (handle, frame number) kept.
///
/// A tool record whose frame number was already seen for its handle on its topic (among the
/// last 64) is dropped; a message left with no tools is dropped. Tools without a frame number
/// (disabled, unoccupied) are kept. Other topics are skipped; any malformed frame is an error
/// naming topic and `log_time`.
#[derive(Debug)]
pub struct FrameStream<R: Read> {
    reader: LogReader<R>,
    topics: Vec<String>,
    recent: HashMap<(usize, u8), RecentFrames>,
    duplicates: Vec<u64>,
}

impl FrameStream<File> {
    /// Opens the log at `path` and streams `topics`.
    pub fn open(path: impl AsRef<Path>, topics: &[&str]) -> Result<Self> {
        Ok(FrameStream::new(LogReader::open(path)?, topics))
    }
}

impl<R: Read> FrameStream<R> {
    /// Streams `topics` of `reader`.
    pub fn new(reader: LogReader<R>, topics: &[&str]) -> Self {
        FrameStream {
            reader,
            topics: topics.iter().map(|t| (*t).to_owned()).collect(),
            recent: HashMap::new(),
            duplicates: vec![0; topics.len()],
        }
    }

    /// Tool records dropped as repeats so far (all topics).
    pub fn duplicates_dropped(&self) -> u64 {
        self.duplicates.iter().sum()
    }

    /// Tool records of `topic` dropped as repeats so far.
    pub fn duplicates_dropped_on(&self, topic: &str) -> u64 {
        self.topics
            .iter()
            .position(|t| t == topic)
            .and_then(|i| self.duplicates.get(i).copied())
            .unwrap_or(0)
    }

    /// The underlying reader (for [`LogReader::truncation`] and stats).
    pub fn reader(&self) -> &LogReader<R> {
        &self.reader
    }
}

impl<R: Read> Iterator for FrameStream<R> {
    type Item = Result<FrameMessage>;

    fn next(&mut self) -> Option<Result<FrameMessage>> {
        loop {
            let message = match self.reader.next()? {
                Ok(m) => m,
                Err(e) => return Some(Err(e)),
            };
            let Some(topic_index) = self.topics.iter().position(|t| t == message.topic()) else {
                continue;
            };
            let mut frame = match message.tracker_frame() {
                Ok(f) => f,
                Err(e) => return Some(Err(e)),
            };
            let before = frame.tools.len();
            let recent = &mut self.recent;
            frame.tools.retain(|tool| match tool.frame {
                Some(n) => recent
                    .entry((topic_index, tool.handle))
                    .or_insert_with(RecentFrames::new)
                    .insert(n),
                None => true,
            });
            if let Some(count) = self.duplicates.get_mut(topic_index) {
                *count += (before - frame.tools.len()) as u64;
            }
            if frame.tools.is_empty() {
                continue;
            }
            return Some(Ok(FrameMessage {
                topic: message.topic().to_owned(),
                log_time: message.log_time,
                frame,
            }));
        }
    }
}

/// The de-duplicated frames of one topic (see [`read_frames`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frames {
    /// `(log_time, frame)` in file order.
    pub frames: Vec<(u64, TrackerFrame)>,
    /// Tool records dropped as repeats.
    pub duplicates_dropped: u64,
    /// Set when the log was cut short (its complete part was read).
    pub truncated: Option<Truncation>,
}

/// Reads every de-duplicated frame of `topic` from the log at `path` (see [`FrameStream`]).
pub fn read_frames(path: impl AsRef<Path>, topic: &str) -> Result<Frames> {
    let mut all = read_frame_topics(path, &[topic])?;
    Ok(all.remove(topic).unwrap_or_default())
}

/// Reads the de-duplicated frames of several topics in one pass; every named topic has an entry.
pub fn read_frame_topics(
    path: impl AsRef<Path>,
    topics: &[&str],
) -> Result<BTreeMap<String, Frames>> {
    let mut out: BTreeMap<String, Frames> = topics
        .iter()
        .map(|t| ((*t).to_owned(), Frames::default()))
        .collect();
    let mut stream = FrameStream::open(path, topics)?;
    for item in stream.by_ref() {
        let m = item?;
        if let Some(entry) = out.get_mut(&m.topic) {
            entry.frames.push((m.log_time, m.frame));
        }
    }
    let truncated = stream.reader().truncation().cloned();
    for (topic, entry) in out.iter_mut() {
        entry.truncated.clone_from(&truncated);
        entry.duplicates_dropped = stream.duplicates_dropped_on(topic);
    }
    Ok(out)
}

/// Message counts per topic of a log (counted by reading it; works without a summary).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct TopicCounts {
    /// Topic -> (schema name, messages).
    pub topics: BTreeMap<String, (String, u64)>,
    /// Set when the log was cut short.
    pub truncated: Option<Truncation>,
}

/// Lists the topics of the log at `path` with their schema name and message count.
pub fn topic_counts(path: impl AsRef<Path>) -> Result<TopicCounts> {
    let mut reader = LogReader::open(path)?;
    let mut counts = TopicCounts::default();
    for message in reader.by_ref() {
        let message = message?;
        let entry = counts
            .topics
            .entry(message.topic().to_owned())
            .or_insert_with(|| (message.schema_name().to_owned(), 0));
        entry.1 += 1;
    }
    counts.truncated = reader.truncation().cloned();
    Ok(counts)
}

/// What [`copy_through`] did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct CopyStats {
    /// Messages copied.
    pub copied: u64,
    /// Messages of the replaced topics left out.
    pub replaced: u64,
    /// Metadata records copied.
    pub metadata: u64,
    /// Attachments copied.
    pub attachments: u64,
    /// Set when the source was cut short.
    pub truncated: Option<Truncation>,
}

/// Copies every message, metadata record and attachment of `reader` into `writer`, in file
/// order, except the messages of `replaced` topics. After each message (copied or not)
/// `on_message` is called with it and the writer, so the caller can write its replacement right
/// there and keep the log in `log_time` order (e.g. `emcal correct` writes `/aurora/corrected`
/// after each `/aurora/frames` message).
///
/// Frame topics the writer knows (`/aurora/frames`, ...) keep their original schema text.
pub fn copy_through<R, W, F>(
    reader: &mut LogReader<R>,
    writer: &mut LogWriter<W>,
    replaced: &[&str],
    mut on_message: F,
) -> Result<CopyStats>
where
    R: Read,
    W: Write + Seek,
    F: FnMut(&Message, &mut LogWriter<W>) -> Result<()>,
{
    let mut stats = CopyStats::default();
    while let Some(record) = reader.next_record() {
        match record? {
            LogRecord::Message(m) => {
                if replaced.contains(&m.topic()) {
                    stats.replaced += 1;
                } else {
                    let channel = RawChannel {
                        topic: &m.channel.topic,
                        message_encoding: &m.channel.message_encoding,
                        metadata: &m.channel.metadata,
                        schema: m
                            .channel
                            .schema
                            .as_ref()
                            .map(|s| (s.name.as_str(), s.encoding.as_str(), s.data.as_slice())),
                    };
                    writer.raw_message(channel, m.log_time, m.publish_time, &m.data)?;
                    stats.copied += 1;
                }
                on_message(&m, writer)?;
            }
            LogRecord::Metadata { name, map } => {
                writer.metadata(&name, &map)?;
                stats.metadata += 1;
            }
            LogRecord::Attachment {
                log_time,
                name,
                media_type,
                data,
                ..
            } => {
                writer.attachment(log_time, &name, &media_type, &data)?;
                stats.attachments += 1;
            }
        }
    }
    stats.truncated = reader.truncation().cloned();
    Ok(stats)
}

/// Whether `topic` is one of the contract's tracker frame topics.
pub fn is_frame_topic(topic: &str) -> bool {
    FrameTopic::from_name(topic).is_some()
}
