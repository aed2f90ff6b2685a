//! Tracker frames out of a log: [`FrameStream`] (decoded, de-duplicated frames of the frame
//! topics), [`read_frames`] / [`read_frame_topics`], [`topic_counts`], and [`copy_through`] (a log
//! copied with some topics replaced), all built on [`LogReader`].

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{Read, Seek, Write};
use std::path::Path;

use crate::Result;
use crate::reader::{LogReader, LogRecord, Message, RecordRef, Truncation};
use crate::schema::{FrameTopic, TrackerFrame};
use crate::writer::{LogWriter, RawChannel};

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

/// Messages of the frame topics read ahead by a [`FrameStream`] and decoded at once (rayon).
const BATCH_MESSAGES: usize = 256;

/// A decoded batch of a [`FrameStream`]: per message its topic index, `log_time` and frame.
type Decoded = Vec<Result<(usize, u64, TrackerFrame)>>;

/// The bodies of the next messages of a [`FrameStream`]'s topics, read but not decoded.
#[derive(Debug, Default)]
struct Batch {
    // The bodies end to end, and per message its topic index, log_time and body range.
    bodies: Vec<u8>,
    pending: Vec<(usize, u64, std::ops::Range<usize>)>,
    // The error that ended the reading after these messages, in file order.
    stop: Option<crate::Error>,
    // The log ended after these messages.
    last: bool,
}

impl Batch {
    // Reads the next messages of `topics` (up to [`BATCH_MESSAGES`], the end of the log or the
    // first error) into the batch, the metadata maps passed into `metadata`.
    fn fill<R: Read>(
        &mut self,
        reader: &mut LogReader<R>,
        topics: &[String],
        metadata: &mut Vec<BTreeMap<String, String>>,
    ) {
        self.bodies.clear();
        self.pending.clear();
        while self.pending.len() < BATCH_MESSAGES && self.stop.is_none() && !self.last {
            let (bodies, pending) = (&mut self.bodies, &mut self.pending);
            let record = reader.next_record_with(|r| match r {
                RecordRef::Message(m) => {
                    let Some(topic) = topics.iter().position(|t| *t == m.channel.topic) else {
                        return Ok(());
                    };
                    m.channel.check_tracker_frame(m.log_time)?;
                    let start = bodies.len();
                    bodies.extend_from_slice(m.data);
                    pending.push((topic, m.log_time, start..bodies.len()));
                    Ok(())
                }
                RecordRef::Other(LogRecord::Metadata { map, .. }) => {
                    metadata.push(map);
                    Ok(())
                }
                RecordRef::Other(_) => Ok(()),
            });
            match record {
                None => self.last = true,
                Some(Ok(Ok(()))) => {}
                Some(Ok(Err(e)) | Err(e)) => self.stop = Some(e),
            }
        }
    }

    // Every message decoded (rayon), in order.
    fn decode(&self, topics: &[String]) -> Decoded {
        use rayon::prelude::*;
        self.pending
            .par_iter()
            .map(|(topic, log_time, body)| {
                let name = topics.get(*topic).map_or("", String::as_str);
                let data = self.bodies.get(body.clone()).unwrap_or(&[]);
                TrackerFrame::decode(name, *log_time, data).map(|f| (*topic, *log_time, f))
            })
            .collect()
    }
}

/// Streams the tracker frames of some topics, first arrival of each (handle, frame number) kept.
///
/// A tool record whose frame number was already seen for its handle on its topic (among the
/// last 64) is dropped; a message left with no tools is dropped. Tools without a frame number
/// (disabled, unoccupied) are kept. Other topics are skipped (their bodies are not copied); any
/// malformed frame is an error naming topic and `log_time`, and ends the stream.
///
/// The bodies of the topics' messages are read in batches of [`BATCH_MESSAGES`]; a batch is
/// decoded on the rayon pool (its messages at once) while the next one is read, then
/// de-duplicated and yielded in file order: the frames, and the first error in file order, are
/// those of decoding one message after another.
#[derive(Debug)]
pub struct FrameStream<R: Read> {
    reader: LogReader<R>,
    topics: Vec<String>,
    recent: HashMap<(usize, u8), RecentFrames>,
    duplicates: Vec<u64>,
    metadata: Vec<BTreeMap<String, String>>,
    // The batch read after the one being yielded (not decoded yet), and the buffers of the last
    // one yielded, for reuse.
    ahead: Option<Batch>,
    spare: Batch,
    // The batch being yielded, decoded, and what ended the reading after it.
    decoded: std::vec::IntoIter<Result<(usize, u64, TrackerFrame)>>,
    stop: Option<crate::Error>,
    ended: bool,
}

impl FrameStream<File> {
    /// Opens the log at `path` and streams `topics`.
    pub fn open(path: impl AsRef<Path>, topics: &[&str]) -> Result<Self> {
        Ok(FrameStream::new(LogReader::open(path)?, topics))
    }
}

impl<R: Read + Send> FrameStream<R> {
    /// Streams `topics` of `reader`.
    pub fn new(reader: LogReader<R>, topics: &[&str]) -> Self {
        FrameStream {
            reader,
            topics: topics.iter().map(|t| (*t).to_owned()).collect(),
            recent: HashMap::new(),
            duplicates: vec![0; topics.len()],
            metadata: Vec::new(),
            ahead: None,
            spare: Batch::default(),
            decoded: Vec::new().into_iter(),
            stop: None,
            ended: false,
        }
    }

    /// The key-value maps of the metadata records read so far, in file order (a session's
    /// metadata is a few small records: they are kept so that one pass over the log serves both).
    pub fn metadata(&self) -> &[BTreeMap<String, String>] {
        &self.metadata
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

    /// The next de-duplicated frame: the index of its topic (in the order given to
    /// [`FrameStream::new`]), its `log_time` and the frame (the iterator's item without the topic's
    /// name).
    pub fn next_frame(&mut self) -> Option<Result<(usize, u64, TrackerFrame)>> {
        loop {
            match self.decoded.next() {
                Some(Ok((topic, log_time, mut frame))) => {
                    let before = frame.tools.len();
                    let recent = &mut self.recent;
                    frame.tools.retain(|tool| match tool.frame {
                        Some(n) => recent
                            .entry((topic, tool.handle))
                            .or_insert_with(RecentFrames::new)
                            .insert(n),
                        None => true,
                    });
                    if let Some(count) = self.duplicates.get_mut(topic) {
                        *count += (before - frame.tools.len()) as u64;
                    }
                    if !frame.tools.is_empty() {
                        return Some(Ok((topic, log_time, frame)));
                    }
                }
                Some(Err(e)) => {
                    self.end();
                    return Some(Err(e));
                }
                None => {
                    if let Some(e) = self.stop.take() {
                        self.end();
                        return Some(Err(e));
                    }
                    if self.ended {
                        return None;
                    }
                    self.next_batch();
                }
            }
        }
    }

    // Nothing more is yielded.
    fn end(&mut self) {
        self.ended = true;
        self.stop = None;
        self.ahead = None;
        self.decoded = Vec::new().into_iter();
    }

    // Decodes the batch read ahead (the first one is read here) while the next one is read.
    fn next_batch(&mut self) {
        let FrameStream {
            reader,
            topics,
            metadata,
            ahead,
            spare,
            ..
        } = self;
        let mut batch = match ahead.take() {
            Some(b) => b,
            None => {
                let mut b = std::mem::take(spare);
                b.fill(reader, topics, metadata);
                b
            }
        };
        let decoded = if batch.stop.is_some() || batch.last {
            batch.decode(topics)
        } else {
            let mut next = std::mem::take(spare);
            let (decoded, ()) = rayon::join(
                || batch.decode(topics),
                || next.fill(reader, topics, metadata),
            );
            *ahead = Some(next);
            decoded
        };
        self.decoded = decoded.into_iter();
        self.stop = batch.stop.take();
        self.ended = batch.last;
        self.spare = batch;
    }
}

impl<R: Read + Send> Iterator for FrameStream<R> {
    type Item = Result<FrameMessage>;

    fn next(&mut self) -> Option<Result<FrameMessage>> {
        let (topic, log_time, frame) = match self.next_frame()? {
            Ok(f) => f,
            Err(e) => return Some(Err(e)),
        };
        Some(Ok(FrameMessage {
            topic: self.topics.get(topic).cloned().unwrap_or_default(),
            log_time,
            frame,
        }))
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
