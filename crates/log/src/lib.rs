//! emcal-log: the MCAP contract of emcal (`interfaces.md`, "MCAP logs").
//!
//! - [`schema`]: topics, schema names and JSON Schemas, the fixed-size real-time types
//!   ([`FrameRecord`], [`ToolSample`], [`Event`]) and the JSON message types ([`TrackerFrame`],
//!   [`ToolRecord`], [`FrameTransforms`], [`SerialMessage`]) with their validation.
//! - [`LogWriter`]: writes a log (lazy channels, LZ4 chunks closed at least every second, session
//!   metadata, the calibration as an attachment, summary and index on `finish`). Every failure is
//!   a value.
//! - [`BackgroundWriter`]: a logger thread behind a bounded queue; `try_*` never block nor
//!   allocate, drops are counted and logged as events.
//! - [`LogReader`]: streams a log with constant memory, tolerates a missing footer or a chunk cut
//!   by a crash; [`FrameStream`] / [`read_frames`] decode and de-duplicate tracker frames;
//!   [`copy_through`] copies a log while replacing topics; [`topic_counts`] lists topics.
//!
//! Serial bytes on `/emcal/serial` are stored as lower-case hex (`{"direction": "to_device",
//! "hex": "42580d"}`), readable in any MCAP viewer; runs longer than [`SERIAL_CHUNK`] bytes
//! span several messages with the same `log_time`.
//!
//! ```
//! use emcal_log::{FrameRecord, FrameTopic, LogOptions, LogReader, LogWriter, ToolSample};
//! use std::io::Cursor;
//!
//! let mut writer = LogWriter::new(Cursor::new(Vec::new()), LogOptions::default())?;
//! let mut frame = FrameRecord::new(1_000_000_000);
//! frame.push(ToolSample::ok(0x0A, [1.0, 0.0, 0.0, 0.0], [12.5, -3.25, -250.0], 0.05, 0x31, 10231))?;
//! writer.frame(FrameTopic::AuroraFrames, &frame)?;
//! let bytes = writer.finish()?.into_inner();
//!
//! let mut reader = LogReader::new(Cursor::new(bytes), Default::default());
//! let message = reader.find(|m| m.as_ref().is_ok_and(|m| m.topic() == "/aurora/frames")).unwrap()?;
//! let decoded = message.tracker_frame()?;
//! assert_eq!(decoded.tools[0].t, Some([12.5, -3.25, -250.0]));
//! assert!(reader.truncation().is_none());
//! # Ok::<(), emcal_log::Error>(())
//! ```
#![deny(missing_docs)]

mod background;
mod error;
mod frames;
mod reader;
mod record_check;
pub mod schema;
mod writer;

pub use background::{BackgroundOptions, BackgroundWriter, SERIAL_CHUNK, WriterStats};
pub use error::{Error, Result};
pub use frames::{
    CopyStats, FrameMessage, FrameStream, Frames, TopicCounts, copy_through, is_frame_topic,
    read_frame_topics, read_frames, topic_counts,
};
pub use mcap::write::NoSeek;
pub use reader::{
    ChannelInfo, LogReader, LogRecord, Message, MessageRef, ReaderOptions, ReaderStats, RecordRef,
    SchemaInfo, Truncation,
};
pub use schema::{
    AURORA_CORRECTED, AURORA_FRAMES, AlarmState, EVENTS, Event, ExpectedError, FOXGLOVE_CORRECTED,
    FOXGLOVE_RAW, FoxgloveTopic, FrameRecord, FrameTopic, FrameTransforms, MAX_TOOLS, MonitorSpec,
    Port, REFERENCE_FRAMES, Reason, SERIAL, SerialDirection, SerialMessage, TRUTH_AURORA,
    TRUTH_REFERENCE, ToolRecord, ToolSample, ToolStatus, TrackerFrame,
};
pub use writer::{
    CALIBRATION_ATTACHMENT, CALIBRATION_MEDIA_TYPE, Compression, LogOptions, LogWriter, RawChannel,
    SESSION_METADATA, SessionInfo,
};

#[cfg(test)]
pub(crate) mod test_util;
