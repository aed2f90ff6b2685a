//! [`LogReader`]: a streaming reader that tolerates logs cut by a crash. The helpers built on it
//! are in `frames.rs`.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::Read;
use std::path::Path;
use std::sync::Arc;

use mcap::McapError;
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::schema::{MESSAGE_ENCODING, TRACKER_FRAME_SCHEMA, TrackerFrame};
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
        self.channel.schema_name()
    }

    /// Decodes a tracker frame, checking schema, encoding and the contract's rules; every error
    /// names the topic and `log_time`.
    pub fn tracker_frame(&self) -> Result<TrackerFrame> {
        self.channel.check_tracker_frame(self.log_time)?;
        TrackerFrame::decode(self.topic(), self.log_time, &self.data)
    }
}

impl ChannelInfo {
    /// The schema name (empty when the channel has no schema).
    pub fn schema_name(&self) -> &str {
        self.schema.as_ref().map_or("", |s| s.name.as_str())
    }

    /// Checks that the channel carries tracker frames (schema and encoding); the error names the
    /// topic and the `log_time` of the message at hand.
    pub fn check_tracker_frame(&self, log_time: u64) -> Result<()> {
        if self.schema_name() == TRACKER_FRAME_SCHEMA && self.message_encoding == MESSAGE_ENCODING {
            return Ok(());
        }
        Err(Error::WrongSchema {
            topic: self.topic.clone(),
            log_time,
            expected: format!("{TRACKER_FRAME_SCHEMA} ({MESSAGE_ENCODING})"),
            found: format!(
                "{} ({})",
                if self.schema_name().is_empty() {
                    "no schema"
                } else {
                    self.schema_name()
                },
                self.message_encoding
            ),
        })
    }
}

/// A message as [`LogReader::next_record_with`] lends it: its body borrowed from the reader.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MessageRef<'a> {
    /// Its channel (topic, schema).
    pub channel: &'a Arc<ChannelInfo>,
    /// Sequence number.
    pub sequence: u32,
    /// `log_time`, ns.
    pub log_time: u64,
    /// `publish_time`, ns.
    pub publish_time: u64,
    /// The message body.
    pub data: &'a [u8],
}

impl MessageRef<'_> {
    /// The owned message.
    pub fn to_message(&self) -> Message {
        Message {
            channel: Arc::clone(self.channel),
            sequence: self.sequence,
            log_time: self.log_time,
            publish_time: self.publish_time,
            data: self.data.to_vec(),
        }
    }
}

/// A record as [`LogReader::next_record_with`] lends it: a [`LogRecord`] whose message body is
/// borrowed from the reader.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RecordRef<'a> {
    /// A message.
    Message(MessageRef<'a>),
    /// Any other record, owned (metadata, attachments: a few per log).
    Other(LogRecord),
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
        LogReader::open_with(path, ReaderOptions::default())
    }

    /// Opens the log at `path` with `options`.
    pub fn open_with(path: impl AsRef<Path>, options: ReaderOptions) -> Result<Self> {
        Ok(LogReader::new(File::open(path)?, options))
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
        self.next_record_with(|r| match r {
            RecordRef::Message(m) => LogRecord::Message(m.to_message()),
            RecordRef::Other(o) => o,
        })
    }

    /// The next record lent to `f` (a message's body not copied), and what `f` made of it; `None`
    /// at the end, as [`LogReader::next_record`] (which is this with a copy).
    pub fn next_record_with<T>(&mut self, f: impl FnOnce(RecordRef<'_>) -> T) -> Option<Result<T>> {
        if self.done {
            return None;
        }
        let result = self.next_inner(f);
        match &result {
            None | Some(Err(_)) => self.done = true,
            Some(Ok((true, _))) => self.stats.messages += 1,
            Some(Ok(_)) => {}
        }
        result.map(|r| r.map(|(_, t)| t))
    }

    // The next record to `f`, and whether it was a message.
    fn next_inner<T>(&mut self, f: impl FnOnce(RecordRef<'_>) -> T) -> Option<Result<(bool, T)>> {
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
                    if let Err(reason) = crate::record_check::check_lengths(opcode, data) {
                        return Some(Err(Error::BadRecord {
                            opcode,
                            offset: self.stats.bytes_read,
                            reason,
                        }));
                    }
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
                        Record::Channel(channel) if !self.channels.contains_key(&channel.id) => {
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
                        Record::Message { header, data } => {
                            let Some(channel) = self.channels.get(&header.channel_id) else {
                                return Some(Err(Error::UnknownChannel {
                                    channel_id: header.channel_id,
                                    log_time: header.log_time,
                                }));
                            };
                            let message = MessageRef {
                                channel,
                                sequence: header.sequence,
                                log_time: header.log_time,
                                publish_time: header.publish_time,
                                data: &data,
                            };
                            return Some(Ok((true, f(RecordRef::Message(message)))));
                        }
                        Record::Metadata(m) => {
                            let record = LogRecord::Metadata {
                                name: m.name,
                                map: m.metadata,
                            };
                            return Some(Ok((false, f(RecordRef::Other(record)))));
                        }
                        Record::Attachment { header, data, .. } => {
                            let record = LogRecord::Attachment {
                                log_time: header.log_time,
                                create_time: header.create_time,
                                name: header.name,
                                media_type: header.media_type,
                                data: data.into_owned(),
                            };
                            return Some(Ok((false, f(RecordRef::Other(record)))));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::*;
    use crate::schema::FrameTopic;
    use crate::schema::{
        AURORA_CORRECTED, AURORA_FRAMES, FOXGLOVE_CORRECTED, FOXGLOVE_RAW, REFERENCE_FRAMES,
        ToolSample, ToolStatus,
    };
    use crate::test_util::{em_frame, read_all, write_log};
    use crate::writer::{LogWriter, RawChannel};
    use crate::{FrameRecord, LogOptions};
    use std::io::Cursor;
    use std::io::{Seek, Write};

    const SAMPLE: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/data/contract-sample.mcap"
    );

    #[test]
    fn reads_the_foreign_contract_sample() {
        let counts = topic_counts(SAMPLE).unwrap();
        assert!(counts.truncated.is_none());
        assert_eq!(counts.topics.len(), 2);
        assert_eq!(
            counts.topics[AURORA_FRAMES],
            ("emcal.TrackerFrame".to_owned(), 3200)
        );
        assert_eq!(
            counts.topics[REFERENCE_FRAMES],
            ("emcal.TrackerFrame".to_owned(), 4800)
        );

        let all = read_frame_topics(SAMPLE, &[AURORA_FRAMES, REFERENCE_FRAMES]).unwrap();
        for (topic, handle, hz) in [(AURORA_FRAMES, 0x0A, 40.0), (REFERENCE_FRAMES, 0x01, 60.0)] {
            let frames = &all[topic].frames;
            assert!(frames.iter().all(|(_, f)| f.tools.len() == 1
                && f.tools[0].handle == handle
                && f.tools[0].status == ToolStatus::Ok));
            let span_s = (frames.last().unwrap().0 - frames[0].0) as f64 * 1e-9;
            let rate = (frames.len() - 1) as f64 / span_s;
            assert!((rate - hz).abs() < 0.1, "{topic}: {rate} Hz");
            assert!((79.0..81.0).contains(&span_s), "{span_s}");
            assert!(frames.windows(2).all(|w| w[0].0 <= w[1].0));
        }
        let (t0, em0) = &all[AURORA_FRAMES].frames[0];
        assert_eq!(*t0, 1_700_000_000_000_000_000);
        let tool = &em0.tools[0];
        assert_eq!(tool.frame, Some(1000));
        assert_eq!(tool.port_status, Some(49));
        assert_eq!(tool.rms, Some(0.05));
        assert_eq!(
            tool.t,
            Some([63.7660680592193, 17.703293763879454, -340.2443108145517])
        );
        assert_eq!(
            tool.q,
            Some([
                0.9776540396905232,
                -0.11665962978533087,
                -0.14972497779123262,
                -0.09036338019665495
            ])
        );
        let (t1, ref0) = &all[REFERENCE_FRAMES].frames[0];
        assert_eq!(*t1, 1_700_000_000_001_998_569);
        assert_eq!(
            ref0.tools[0].t,
            Some([-54.42545869946909, -35.28908892251944, -1558.4539171688527])
        );
        assert_eq!(ref0.tools[0].frame, Some(50000));
    }

    // A log of `n` EM frames at 40 Hz, with metadata and an attachment in the middle.
    fn multi_chunk_log(n: u64) -> Vec<u8> {
        write_log(LogOptions::default().with_foxglove(false), |w| {
            w.metadata(
                "emcal.session",
                &BTreeMap::from([("a".to_owned(), "b".to_owned())]),
            )?;
            for i in 0..n {
                if i == n / 2 {
                    w.attachment(
                        i * 25_000_000,
                        "calibration.json",
                        "application/json",
                        b"{}",
                    )?;
                }
                w.frame(
                    FrameTopic::AuroraFrames,
                    &em_frame(i * 25_000_000, i as u32),
                )?;
            }
            Ok(())
        })
    }

    #[test]
    fn truncated_logs_yield_their_complete_chunks() {
        let bytes = multi_chunk_log(400);
        let (full, _) = read_all(&bytes);
        assert_eq!(full.len(), 400);
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert!(summary.chunk_indexes.len() >= 10);
        let data_end = summary
            .chunk_indexes
            .iter()
            .map(|c| c.chunk_start_offset + c.chunk_length)
            .max()
            .unwrap();
        // Cut points: inside every chunk (start, middle, last byte), between chunks, inside the
        // summary, and a few bytes short of the end.
        let mut cuts = vec![
            0,
            5,
            8,
            20,
            data_end,
            data_end + 3,
            bytes.len() as u64 - 1,
            bytes.len() as u64 - 8,
        ];
        for c in &summary.chunk_indexes {
            let start = c.chunk_start_offset;
            cuts.extend([
                start,
                start + 1,
                start + 30,
                start + c.chunk_length / 2,
                start + c.chunk_length - 1,
                start + c.chunk_length,
            ]);
        }
        for cut in cuts {
            let part = &bytes[..cut as usize];
            let mut reader = LogReader::new(Cursor::new(part), ReaderOptions::default());
            let got: Vec<Message> = reader
                .by_ref()
                .collect::<Result<_>>()
                .unwrap_or_else(|e| panic!("cut {cut}: {e}"));
            // Every chunk that ends at or before the cut is read. Of the chunk the cut falls in,
            // messages appear only if all of its content decompressed and passed its CRC (an LZ4
            // frame may lose its end mark and still hold every byte), never a part of it.
            let chunk_messages = |t: Option<u64>| {
                full.iter()
                    .filter(|m| t.is_some_and(|t| m.log_time <= t))
                    .count()
            };
            let complete_until = summary
                .chunk_indexes
                .iter()
                .filter(|c| c.chunk_start_offset + c.chunk_length <= cut)
                .map(|c| c.message_end_time)
                .max();
            let started_until = summary
                .chunk_indexes
                .iter()
                .filter(|c| c.chunk_start_offset < cut)
                .map(|c| c.message_end_time)
                .max();
            let (at_least, at_most) = (
                chunk_messages(complete_until),
                chunk_messages(started_until),
            );
            let chunk_counts: Vec<usize> = summary
                .chunk_indexes
                .iter()
                .map(|c| {
                    full.iter()
                        .filter(|m| {
                            (c.message_start_time..=c.message_end_time).contains(&m.log_time)
                        })
                        .count()
                })
                .collect();
            assert!(
                got.len() == at_least || got.len() == at_most,
                "cut at {cut}: {} messages, expected {at_least} or {at_most} (chunks {chunk_counts:?})",
                got.len()
            );
            assert_eq!(
                got[..],
                full[..got.len()],
                "cut at {cut}: a prefix of the full log"
            );
            let note = reader
                .truncation()
                .unwrap_or_else(|| panic!("cut {cut} must be reported"));
            assert!(note.to_string().contains("truncated"), "{note}");
        }
    }

    // Writes 7.3 s of EM (40 Hz) and reference (60 Hz) frames and returns what a `kill -9` at
    // that moment leaves on disk (the bytes handed to the OS), plus the last log_time.
    fn killed_log<W: Write + Seek>(mut writer: LogWriter<W>, path: &Path) -> (Vec<u8>, u64) {
        writer.session(&Default::default()).unwrap();
        let mut last = 0;
        for i in 0..(7300 / 5) {
            let t = i * 5_000_000;
            if i % 5 == 0 {
                writer
                    .frame(FrameTopic::AuroraFrames, &em_frame(t, i as u32))
                    .unwrap();
            }
            if i % 3 == 0 {
                writer
                    .frame(FrameTopic::ReferenceFrames, &em_frame(t, i as u32))
                    .unwrap();
            }
            last = t;
        }
        let on_disk = std::fs::read(path).unwrap();
        drop(writer);
        (on_disk, last)
    }

    #[test]
    fn killed_writer_log_reads_back_all_but_the_last_second() {
        let dir = tempfile::tempdir().unwrap();
        let buffered = dir.path().join("buffered.mcap");
        let direct = dir.path().join("direct.mcap");
        let runs = [
            killed_log(
                LogWriter::create(&buffered, LogOptions::default()).unwrap(),
                &buffered,
            ),
            // Unbuffered: the unfinished chunk (with its placeholder header) is on disk too.
            killed_log(
                LogWriter::new(File::create(&direct).unwrap(), LogOptions::default()).unwrap(),
                &direct,
            ),
        ];
        for (on_disk, last) in runs {
            let mut reader = LogReader::new(Cursor::new(&on_disk[..]), ReaderOptions::default());
            let got: Vec<Message> = reader.by_ref().collect::<Result<_>>().unwrap();
            assert!(reader.truncation().is_some());
            for topic in [AURORA_FRAMES, REFERENCE_FRAMES, FOXGLOVE_RAW] {
                let newest = got
                    .iter()
                    .filter(|m| m.topic() == topic)
                    .map(|m| m.log_time)
                    .max()
                    .unwrap();
                assert!(
                    last - newest <= 1_000_000_000,
                    "{topic}: newest {newest}, last {last}"
                );
            }
            let em = got.iter().filter(|m| m.topic() == AURORA_FRAMES).count();
            let older = (0..(7300 / 5))
                .filter(|i| i % 5 == 0 && last - i * 5_000_000 > 1_000_000_000)
                .count();
            assert!(em >= older, "{em} < {older}");
        }
    }

    fn bad_channel_log(
        topic: &str,
        schema: Option<(&str, &str, &[u8])>,
        bodies: &[&[u8]],
    ) -> Vec<u8> {
        let metadata = BTreeMap::new();
        write_log(LogOptions::default(), |w| {
            w.frame(FrameTopic::AuroraFrames, &em_frame(1, 1))?;
            for (i, body) in bodies.iter().enumerate() {
                let channel = RawChannel {
                    topic,
                    message_encoding: "json",
                    metadata: &metadata,
                    schema,
                };
                w.raw_message(channel, 1_000 + i as u64, 1_000 + i as u64, body)?;
            }
            Ok(())
        })
    }

    #[test]
    fn malformed_messages_give_errors_naming_topic_and_log_time() {
        let schema = Some(("emcal.TrackerFrame", "jsonschema", &b"{}"[..]));
        let cases: [(&[u8], &str); 4] = [
            (b"not json", "bad JSON"),
            (br#"{"tools":[{"handle":"0A","status":"ok","t":[1,2,3],"rms":0.1,"port_status":49,"frame":2}]}"#, "no \"q\""),
            (br#"{"tools":[{"handle":"A","status":"missing","port_status":49,"frame":2}]}"#, "bad handle"),
            (br#"{"tools":[{"handle":"0A","status":"missing","port_status":49}]}"#, "no \"frame\""),
        ];
        for (body, needle) in cases {
            let bytes = bad_channel_log("/reference/frames", schema, &[body]);
            let err = FrameStream::new(
                LogReader::new(Cursor::new(&bytes[..]), Default::default()),
                &[AURORA_FRAMES, REFERENCE_FRAMES],
            )
            .collect::<Result<Vec<_>>>()
            .unwrap_err();
            let text = err.to_string();
            assert!(
                matches!(err, Error::Malformed { ref topic, log_time: 1000, .. } if topic == "/reference/frames"),
                "{text}"
            );
            assert!(
                text.contains("/reference/frames")
                    && text.contains("1000")
                    && text.contains(needle),
                "{text}"
            );
        }
        // The same bodies on a topic nobody asked for are ignored.
        let bytes = bad_channel_log("/other", schema, &[b"not json"]);
        let frames = FrameStream::new(
            LogReader::new(Cursor::new(&bytes[..]), Default::default()),
            &[AURORA_FRAMES],
        )
        .collect::<Result<Vec<_>>>()
        .unwrap();
        assert_eq!(frames.len(), 1);
    }

    /// Frames are read in batches and decoded at once (`FrameStream`): every frame before the
    /// first bad message is still yielded, in order, then that message's error (not the wrong
    /// schema after it, read in the same or the next batch), then nothing.
    #[test]
    fn batched_decoding_keeps_file_order_up_to_the_first_error() {
        let metadata = BTreeMap::new();
        let schema = Some(("emcal.TrackerFrame", "jsonschema", &b"{}"[..]));
        let bytes = write_log(LogOptions::default(), |w| {
            for i in 0..700u32 {
                w.frame(FrameTopic::AuroraFrames, &em_frame(u64::from(i) * 1000, i))?;
            }
            let bad = RawChannel {
                topic: REFERENCE_FRAMES,
                message_encoding: "json",
                metadata: &metadata,
                schema,
            };
            w.raw_message(bad, 700_500, 700_500, b"{\"tools\": [")?;
            let wrong = RawChannel {
                topic: AURORA_CORRECTED,
                message_encoding: "json",
                metadata: &metadata,
                schema: None,
            };
            w.raw_message(wrong, 700_600, 700_600, br#"{"tools":[]}"#)?;
            w.frame(FrameTopic::AuroraFrames, &em_frame(800_000, 800))
        });
        let stream = FrameStream::new(
            LogReader::new(Cursor::new(&bytes[..]), Default::default()),
            &[AURORA_FRAMES, REFERENCE_FRAMES, AURORA_CORRECTED],
        );
        let items: Vec<Result<FrameMessage>> = stream.collect();
        assert_eq!(items.len(), 701);
        for (i, item) in items.iter().take(700).enumerate() {
            let m = item.as_ref().unwrap();
            assert_eq!(
                (m.topic.as_str(), m.log_time),
                (AURORA_FRAMES, i as u64 * 1000)
            );
        }
        assert!(
            matches!(
                &items[700],
                Err(Error::Malformed {
                    log_time: 700_500,
                    ..
                })
            ),
            "{:?}",
            items[700]
        );
    }

    #[test]
    fn wrong_schema_is_an_error() {
        let good = br#"{"tools":[]}"#;
        for schema in [None, Some(("foo.Bar", "jsonschema", &b"{}"[..]))] {
            let bytes = bad_channel_log(AURORA_CORRECTED, schema, &[good]);
            let err = FrameStream::new(
                LogReader::new(Cursor::new(&bytes[..]), Default::default()),
                &[AURORA_CORRECTED],
            )
            .collect::<Result<Vec<_>>>()
            .unwrap_err();
            assert!(
                matches!(err, Error::WrongSchema { log_time: 1000, .. }),
                "{err}"
            );
            assert!(err.to_string().contains("/aurora/corrected"), "{err}");
        }
    }

    #[test]
    fn unknown_channel_and_garbage_are_errors_not_panics() {
        let garbage = b"\x89MCAP0\r\n\x01\xff\xff\xff\xff\xff\xff\xff\x7fxx";
        let mut reader = LogReader::new(Cursor::new(&garbage[..]), ReaderOptions::default());
        let out: Vec<_> = reader.by_ref().collect();
        assert!(out.len() <= 1);
        let mut reader = LogReader::new(
            Cursor::new(&b"not an mcap file at all"[..]),
            ReaderOptions::default(),
        );
        assert!(matches!(reader.next(), Some(Err(Error::Mcap(_)))));
        assert!(reader.next().is_none(), "fused after an error");
    }

    fn frame_of(log_time: u64, tools: &[(u8, Option<u32>)]) -> FrameRecord {
        let tools: Vec<ToolSample> = tools
            .iter()
            .map(|&(h, n)| match n {
                Some(n) => ToolSample::ok(
                    h,
                    [1.0, 0.0, 0.0, 0.0],
                    [f64::from(n), 0.0, 0.0],
                    0.1,
                    0x31,
                    n,
                ),
                None => ToolSample::disabled(h),
            })
            .collect();
        FrameRecord::from_tools(log_time, &tools).unwrap()
    }

    #[test]
    fn repeated_frames_are_dropped_first_arrival_kept() {
        let bytes = write_log(LogOptions::default(), |w| {
            let em = FrameTopic::AuroraFrames;
            w.frame(em, &frame_of(10, &[(0x0A, Some(1))]))?;
            w.frame(em, &frame_of(11, &[(0x0A, Some(1))]))?; // repeat: whole message dropped
            w.frame(
                FrameTopic::ReferenceFrames,
                &frame_of(12, &[(0x0A, Some(1))]),
            )?; // other topic: kept
            w.frame(em, &frame_of(13, &[(0x0A, Some(2)), (0x0B, Some(2))]))?;
            w.frame(
                em,
                &frame_of(14, &[(0x0A, Some(2)), (0x0B, Some(3)), (0x0C, None)]),
            )?; // 0A repeat dropped
            w.frame(em, &frame_of(15, &[(0x0B, Some(1))]))?; // 0B's frame 1 is new for 0B
            Ok(())
        });
        let stream = FrameStream::new(
            LogReader::new(Cursor::new(&bytes[..]), Default::default()),
            &[AURORA_FRAMES, REFERENCE_FRAMES],
        );
        let got: Vec<FrameMessage> = stream.collect::<Result<_>>().unwrap();
        type Seen = Vec<(u8, Option<u32>)>;
        let summary: Vec<(u64, Seen)> = got
            .iter()
            .map(|m| {
                (
                    m.log_time,
                    m.frame.tools.iter().map(|t| (t.handle, t.frame)).collect(),
                )
            })
            .collect();
        assert_eq!(
            summary,
            vec![
                (10, vec![(0x0A, Some(1))]),
                (12, vec![(0x0A, Some(1))]),
                (13, vec![(0x0A, Some(2)), (0x0B, Some(2))]),
                (14, vec![(0x0B, Some(3)), (0x0C, None)]),
                (15, vec![(0x0B, Some(1))]),
            ]
        );
        // The kept record is the first arrival (its log_time and pose), not the repeat.
        assert_eq!(got[0].frame.tools[0].t, Some([1.0, 0.0, 0.0]));
        let frames = {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("dup.mcap");
            std::fs::write(&path, &bytes).unwrap();
            read_frames(&path, AURORA_FRAMES).unwrap()
        };
        assert_eq!(frames.frames.len(), 4);
        assert_eq!(frames.duplicates_dropped, 2);
        assert!(frames.truncated.is_none());
    }

    #[test]
    fn frame_counter_restart_after_a_reset_is_not_a_repeat() {
        let bytes = write_log(LogOptions::default().with_foxglove(false), |w| {
            for n in 0..200u32 {
                w.frame(
                    FrameTopic::AuroraFrames,
                    &frame_of(u64::from(n), &[(1, Some(n))]),
                )?;
            }
            for n in 0..10u32 {
                w.frame(
                    FrameTopic::AuroraFrames,
                    &frame_of(1000 + u64::from(n), &[(1, Some(n))]),
                )?;
            }
            Ok(())
        });
        let stream = FrameStream::new(
            LogReader::new(Cursor::new(&bytes[..]), Default::default()),
            &[AURORA_FRAMES],
        );
        assert_eq!(stream.count(), 210);
    }

    #[test]
    fn copy_through_replaces_named_topics_and_keeps_everything_else() {
        let source = write_log(LogOptions::default(), |w| {
            w.metadata(
                "emcal.session",
                &BTreeMap::from([("device_serial".to_owned(), "P6".to_owned())]),
            )?;
            for i in 0..50u64 {
                let raw = em_frame(i * 25_000_000, i as u32);
                w.frame(FrameTopic::AuroraFrames, &raw)?;
                let mut old = raw;
                for t in old.tools_mut() {
                    *t = t.with_correction(false, Some(crate::Reason::NotSelected));
                }
                w.frame(FrameTopic::AuroraCorrected, &old)?;
                if i == 10 {
                    w.calibration(i * 25_000_000, "{\"v\":1}")?;
                    w.event(i * 25_000_000, &crate::Event::ClientConnected)?;
                }
                w.frame(
                    FrameTopic::ReferenceFrames,
                    &em_frame(i * 25_000_000 + 1, i as u32),
                )?;
            }
            Ok(())
        });
        let mut reader = LogReader::new(Cursor::new(&source[..]), ReaderOptions::default());
        let mut writer = LogWriter::new(Cursor::new(Vec::new()), LogOptions::default()).unwrap();
        let stats = copy_through(
            &mut reader,
            &mut writer,
            &[AURORA_CORRECTED, FOXGLOVE_CORRECTED],
            |m, w| {
                if m.topic() == AURORA_FRAMES {
                    let mut frame = m.tracker_frame()?.to_record(m.log_time)?;
                    for t in frame.tools_mut() {
                        let ok = t.status == ToolStatus::Ok;
                        if ok {
                            t.t[0] -= 1.0;
                        }
                        *t = t.with_correction(ok, Some(crate::Reason::NotOk));
                    }
                    w.frame(FrameTopic::AuroraCorrected, &frame)?;
                }
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(
            (stats.replaced, stats.metadata, stats.attachments),
            (100, 1, 1)
        );
        assert_eq!(stats.copied, 50 * 3 + 1);
        let out = writer.finish().unwrap().into_inner();
        let (src, _) = read_all(&source);
        let (dst, _) = read_all(&out);
        assert_eq!(src.len(), dst.len());
        // The output is in log_time order.
        assert!(dst.windows(2).all(|w| w[0].log_time <= w[1].log_time));
        // Same messages with the same log times; only the corrected ones differ.
        let key = |m: &Message| (m.log_time, m.topic().to_owned());
        let (mut src, mut dst) = (src, dst);
        src.sort_by_key(key);
        dst.sort_by_key(key);
        for (a, b) in src.iter().zip(&dst) {
            assert_eq!((a.topic(), a.log_time), (b.topic(), b.log_time));
            if a.topic() == AURORA_CORRECTED {
                let tools = b.tracker_frame().unwrap().tools;
                assert_eq!(tools[0].corrected, Some(true));
                assert_eq!(tools[1].reason, Some(crate::Reason::NotOk));
                let raw = src
                    .iter()
                    .find(|m| m.topic() == AURORA_FRAMES && m.log_time == a.log_time)
                    .unwrap();
                let raw_t = raw.tracker_frame().unwrap().tools[0].t.unwrap();
                assert_eq!(tools[0].t.unwrap()[0], raw_t[0] - 1.0);
            } else if a.topic() != FOXGLOVE_CORRECTED {
                assert_eq!(a.data, b.data);
                assert_eq!(a.channel.schema, b.channel.schema);
            }
        }
        let mut reader = LogReader::new(Cursor::new(&out[..]), ReaderOptions::default());
        let others: Vec<LogRecord> = std::iter::from_fn(|| reader.next_record())
            .filter_map(|r| r.ok())
            .filter(|r| !matches!(r, LogRecord::Message(_)))
            .collect();
        assert_eq!(others.len(), 2);
        assert!(
            matches!(&others[1], LogRecord::Attachment { name, .. } if name == "calibration.json")
        );
    }
}
