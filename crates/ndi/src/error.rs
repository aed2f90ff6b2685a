//! The crate's error type.

/// Everything that can go wrong while framing, decoding, encoding or rewriting NDI messages.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The input ended before a complete message: `need` bytes were required, `have` were present.
    #[error("truncated message: need {need} bytes, have {have}")]
    Truncated {
        /// Bytes required.
        need: usize,
        /// Bytes present.
        have: usize,
    },
    /// A CRC did not match: `expected` is the value carried by the message, `computed` the one over its bytes.
    #[error("bad CRC: message carries {expected:04X}, computed {computed:04X}")]
    BadCrc {
        /// The CRC carried by the message.
        expected: u16,
        /// The CRC computed over the message bytes.
        computed: u16,
    },
    /// A binary reply's header CRC did not match.
    #[error("bad header CRC: header carries {expected:04X}, computed {computed:04X}")]
    BadHeaderCrc {
        /// The CRC carried in the header.
        expected: u16,
        /// The CRC computed over the first four header bytes.
        computed: u16,
    },
    /// A colon-form command had no readable 4-hex-digit CRC at its end.
    #[error("command {name} has no CRC after its colon")]
    MissingCrc {
        /// The command name.
        name: String,
    },
    /// The declared length of a message disagrees with its content.
    #[error("bad length: declared {declared}, content needs {actual}")]
    BadLength {
        /// The length the message declares (or the length of the input).
        declared: usize,
        /// The length its content implies.
        actual: usize,
    },
    /// A binary reply did not start with `C4 A5`.
    #[error("bad start sequence {0:04X} (expected A5C4)")]
    BadStart(u16),
    /// A BX handle status byte other than 0x01 (valid), 0x02 (missing) or 0x04 (disabled).
    #[error("unknown handle status {0:#04X}")]
    UnknownStatus(u8),
    /// A field that must be hexadecimal was not, at byte `offset` of the reply or parameter text.
    #[error("bad hexadecimal field at offset {offset}")]
    BadHex {
        /// Offset of the field.
        offset: usize,
    },
    /// A fixed-width signed decimal field (TX) was malformed, at byte `offset`.
    #[error("bad decimal field at offset {offset}")]
    BadDecimal {
        /// Offset of the field.
        offset: usize,
    },
    /// A text field held bytes that are not printable ASCII (or UTF-8, for VER), at `offset`.
    #[error("bad text at offset {offset}")]
    BadText {
        /// Offset of the first offending byte.
        offset: usize,
    },
    /// The reply text is not the kind the decoder expects.
    #[error("unexpected reply: {0:?}")]
    UnexpectedReply(String),
    /// A command longer than the framer's bound (CR included).
    #[error("command longer than {max} bytes")]
    CommandTooLong {
        /// The bound.
        max: usize,
    },
    /// A command with no name (it did not start with a letter or digit).
    #[error("command has no name")]
    EmptyCommand,
    /// A command name followed by something other than `:`, a space or the end.
    #[error("bad command syntax after name {name}: byte {byte:#04X}")]
    BadCommandSyntax {
        /// The name read so far.
        name: String,
        /// The offending byte.
        byte: u8,
    },
    /// A command parameter is missing or out of its allowed set.
    #[error("bad parameter {what}: {value:?}")]
    BadParameter {
        /// What the parameter is.
        what: &'static str,
        /// The text found.
        value: String,
    },
    /// More handles than a reply can carry (255 in the count field).
    #[error("too many handles: {0}")]
    TooManyHandles(usize),
    /// The PHINF reply option asks for a block this crate does not decode.
    #[error("unsupported PHINF reply option bits {0:04X}")]
    UnsupportedOption(u16),
    /// The caller's output buffer is too small for `push`.
    #[error("output buffer too small: need {need} bytes, have {have}")]
    OutputTooSmall {
        /// Bytes required.
        need: usize,
        /// Bytes available.
        have: usize,
    },
}

/// Result with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
