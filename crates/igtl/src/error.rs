//! The crate's error type.

/// Everything that can go wrong while decoding or encoding OpenIGTLink messages.
///
/// A server treats every decoder error as the end of that connection: after one, the byte stream
/// is either out of step or hostile (see [`Decoder`](crate::Decoder)).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The input ended inside a message: `need` bytes were required, `have` were present.
    #[error("truncated message: need {need} bytes, have {have}")]
    Truncated {
        /// Bytes required.
        need: u64,
        /// Bytes present.
        have: u64,
    },
    /// The body's CRC-64 did not match the header's.
    #[error("bad CRC-64: header carries {expected:016X}, body has {computed:016X}")]
    BadCrc {
        /// The CRC carried in the header.
        expected: u64,
        /// The CRC computed over the body.
        computed: u64,
    },
    /// A header announced a body larger than the decoder's limit.
    #[error("body of {size} bytes is over the limit of {max}")]
    BodyTooLarge {
        /// The body size the header announces.
        size: u64,
        /// The limit ([`DecoderOptions::with_max_body`](crate::DecoderOptions::with_max_body)).
        max: u64,
    },
    /// A header version other than 1 or 2.
    #[error("unsupported header version {0}")]
    UnsupportedVersion(u16),
    /// A name field (type, device, status error name, capability entry, metadata key) that is too
    /// long, holds a NUL, or is not UTF-8.
    #[error("bad {field} name: {reason}")]
    BadName {
        /// Which field.
        field: &'static str,
        /// What is wrong with it.
        reason: NameProblem,
    },
    /// A text field (the STATUS message) that holds a NUL or is not UTF-8.
    #[error("bad text in {field}")]
    BadText {
        /// Which field.
        field: &'static str,
    },
    /// A version 2 extended header or metadata section whose sizes disagree with the body.
    #[error("bad extended header: {0}")]
    BadExtendedHeader(&'static str),
    /// A message content whose size is wrong for its type.
    #[error("bad {type_name} content: {size} bytes, expected {expected}")]
    BadContentSize {
        /// The message type.
        type_name: &'static str,
        /// The content size found.
        size: usize,
        /// What the type needs (for CAPABILITY: a multiple of 12; for STATUS: at least 30).
        expected: &'static str,
    },
    /// Metadata was given for a header version 1 message (only version 2 carries metadata).
    #[error("metadata needs header version 2")]
    MetadataNeedsV2,
    /// More metadata entries or bytes than the version 2 size fields can hold.
    #[error("metadata too large: {0}")]
    MetadataTooLarge(&'static str),
    /// A timestamp past the 32-bit seconds of the standard's fixed point (year 2106).
    #[error("timestamp {unix_nanos} ns is past the 32-bit seconds field")]
    TimestampRange {
        /// The nanoseconds since the Unix epoch given.
        unix_nanos: u64,
    },
    /// A quaternion of zero or non-finite norm, or a non-finite translation.
    #[error("bad pose: {0}")]
    BadPose(&'static str),
    /// The caller's output buffer is too small.
    #[error("output buffer too small: need {need} bytes, have {have}")]
    OutputTooSmall {
        /// Bytes required.
        need: usize,
        /// Bytes available.
        have: usize,
    },
}

/// Why a name field was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum NameProblem {
    /// Longer than the field (`len` bytes for a field of `max`).
    TooLong {
        /// The name's length in bytes.
        len: usize,
        /// The field's size.
        max: usize,
    },
    /// Holds a NUL byte (which ends a name on the wire).
    Nul,
    /// The bytes before the first NUL are not UTF-8.
    NotUtf8,
}

impl std::fmt::Display for NameProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::TooLong { len, max } => write!(f, "{len} bytes, the field holds {max}"),
            Self::Nul => f.write_str("holds a NUL byte"),
            Self::NotUtf8 => f.write_str("not UTF-8"),
        }
    }
}

/// Result with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
