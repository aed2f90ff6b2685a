//! The crate's one error type.

/// Everything that can go wrong while writing or reading an emcal log.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The MCAP layer (writer or reader) failed.
    #[error("MCAP error: {0}")]
    Mcap(#[from] mcap::McapError),
    /// The operating system failed a read, write or open.
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// A message on a known topic could not be decoded or broke the contract.
    #[error("malformed message on {topic} at log_time {log_time}: {reason}")]
    Malformed {
        /// The topic of the message.
        topic: String,
        /// The message's `log_time` (ns).
        log_time: u64,
        /// What was wrong with it.
        reason: String,
    },
    /// A message on a known topic uses a schema or encoding other than the contract's.
    #[error("wrong schema on {topic} at log_time {log_time}: expected {expected}, found {found}")]
    WrongSchema {
        /// The topic of the message.
        topic: String,
        /// The message's `log_time` (ns).
        log_time: u64,
        /// What the contract requires (schema name / message encoding).
        expected: String,
        /// What the file holds.
        found: String,
    },
    /// A value to be written is not representable in the contract (e.g. a NaN coordinate).
    #[error("cannot write {topic} at log_time {log_time}: {reason}")]
    InvalidRecord {
        /// The topic it was meant for.
        topic: String,
        /// Its `log_time` (ns).
        log_time: u64,
        /// What is wrong.
        reason: String,
    },
    /// A frame record holds more tools than [`crate::MAX_TOOLS`].
    #[error("a frame holds {count} tools, at most {max} fit in a FrameRecord")]
    TooManyTools {
        /// Tools in the message.
        count: usize,
        /// The capacity ([`crate::MAX_TOOLS`]).
        max: usize,
    },
    /// The writer was used after `finish()`, or after an earlier write failed.
    #[error("log writer is closed: {0}")]
    Closed(&'static str),
    /// The background logger thread panicked or could not be started.
    #[error("background logger thread failed: {0}")]
    Thread(String),
    /// A message refers to a channel that was never declared in the file.
    #[error("message at log_time {log_time} refers to unknown channel {channel_id}")]
    UnknownChannel {
        /// The channel id of the message.
        channel_id: u16,
        /// The message's `log_time` (ns).
        log_time: u64,
    },
    /// A record of the file whose length prefixes (strings, maps, byte arrays) claim more bytes
    /// than the record holds: refused before it is parsed, so nothing is allocated for it.
    #[error("bad MCAP record (opcode {opcode:#04x}) after byte {offset}: {reason}")]
    BadRecord {
        /// The record's opcode.
        opcode: u8,
        /// Bytes of the file read when it was found.
        offset: u64,
        /// Which field overflows, and by how much.
        reason: String,
    },
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, Error>;
