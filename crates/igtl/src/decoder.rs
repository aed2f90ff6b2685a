//! The incremental decoder: bytes in arbitrary chunks, complete checked messages out.
//!
//! [`Decoder::push`] appends what the socket gave; [`Decoder::next_message`] returns the next
//! complete message, `Ok(None)` when more bytes are needed, or an error. Each message is checked
//! before it is returned: header version 1 or 2, names, body size within the limit (refused as
//! soon as the header is in, before any body byte is buffered), the body's CRC-64 and, for header
//! version 2, the extended header and metadata sizes. Contents are decoded on demand
//! ([`Message::body`]), so an unknown type is no error.
//!
//! An error leaves the stream out of step or shows a hostile peer, so the decoder stops there:
//! every later call returns the same error until [`Decoder::reset`]. A server closes the
//! connection on the first error. At the end of the stream [`Decoder::finish`] reports a
//! message cut short.

use std::ops::Range;

use crate::body::Body;
use crate::crc::crc64;
use crate::error::{Error, Result};
use crate::header::{ExtendedHeader, HEADER_SIZE, Header, HeaderVersion};
use crate::metadata::Metadata;

/// The default limit on a message body: 16 MiB.
pub const DEFAULT_MAX_BODY: u64 = 16 << 20;

/// Decoder settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecoderOptions {
    max_body: u64,
}

impl Default for DecoderOptions {
    fn default() -> Self {
        Self {
            max_body: DEFAULT_MAX_BODY,
        }
    }
}

impl DecoderOptions {
    /// Refuse bodies larger than `max` bytes (default [`DEFAULT_MAX_BODY`]).
    pub fn with_max_body(mut self, max: u64) -> Self {
        self.max_body = max;
        self
    }

    /// The body size limit.
    pub fn max_body(&self) -> u64 {
        self.max_body
    }
}

/// A complete, checked message, borrowing the decoder's buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Message<'a> {
    /// The header.
    pub header: Header,
    /// The extended header (header version 2).
    pub extended: Option<ExtendedHeader>,
    /// The content bytes (the body without extended header and metadata).
    pub content: &'a [u8],
    /// The metadata (empty for header version 1).
    pub metadata: Metadata<'a>,
}

impl<'a> Message<'a> {
    /// Decode the content by the header's type name.
    pub fn body(&self) -> Result<Body<'a>> {
        Body::decode(self.header.type_name, self.content)
    }

    /// The message id (0 for header version 1).
    pub fn message_id(&self) -> u32 {
        self.extended.map_or(0, |e| e.message_id)
    }
}

/// Offsets of a checked message in the buffer.
struct Framed {
    header: Header,
    extended: Option<ExtendedHeader>,
    content: Range<usize>,
    metadata_index: Range<usize>,
    metadata_data: Range<usize>,
}

/// The incremental decoder (see the module docs).
///
/// ```
/// use emcal_igtl::{Body, Decoder, DeviceName, Envelope, Timestamp, Transform, encode_to_vec};
/// let bytes = encode_to_vec(&Envelope::v1(DeviceName::new("Tool")?, Timestamp::ZERO), &Transform::IDENTITY)?;
/// let mut decoder = Decoder::new();
/// let (first, second) = bytes.split_at(30);
/// decoder.push(first);
/// assert!(decoder.next_message()?.is_none());
/// decoder.push(second);
/// let message = decoder.next_message()?.expect("complete");
/// assert_eq!(message.header.device_name, "Tool");
/// assert_eq!(message.body()?, Body::Transform(Transform::IDENTITY));
/// assert!(decoder.next_message()?.is_none());
/// decoder.finish()?;
/// # Ok::<(), emcal_igtl::Error>(())
/// ```
#[derive(Debug, Clone, Default)]
pub struct Decoder {
    options: DecoderOptions,
    buf: Vec<u8>,
    /// Start of the next message in `buf` (what is before it was returned already).
    start: usize,
    failed: Option<Error>,
}

impl Decoder {
    /// A decoder with default options.
    pub fn new() -> Self {
        Self::default()
    }

    /// A decoder with `options`.
    pub fn with_options(options: DecoderOptions) -> Self {
        Self {
            options,
            ..Self::default()
        }
    }

    /// Append bytes from the stream (ignored once the decoder has failed).
    pub fn push(&mut self, bytes: &[u8]) {
        if self.failed.is_some() {
            return;
        }
        if self.start > 0 {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// The next complete message, `Ok(None)` if more bytes are needed, or the error that stopped
    /// the decoder.
    pub fn next_message(&mut self) -> Result<Option<Message<'_>>> {
        if let Some(e) = &self.failed {
            return Err(e.clone());
        }
        let framed = match self.frame() {
            Ok(Some(framed)) => framed,
            Ok(None) => return Ok(None),
            Err(e) => {
                self.failed = Some(e.clone());
                return Err(e);
            }
        };
        let buf = &self.buf;
        Ok(Some(Message {
            header: framed.header,
            extended: framed.extended,
            content: buf.get(framed.content).unwrap_or(&[]),
            metadata: Metadata::from_checked(
                buf.get(framed.metadata_index).unwrap_or(&[]),
                buf.get(framed.metadata_data).unwrap_or(&[]),
            ),
        }))
    }

    /// Bytes buffered that are not part of a returned message.
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.start
    }

    /// Bytes the next message still needs (at least 1 while incomplete; 0 if one is complete or
    /// the decoder has failed).
    pub fn needed(&self) -> u64 {
        if self.failed.is_some() {
            return 0;
        }
        self.wanted().saturating_sub(self.buffered() as u64)
    }

    /// At the end of the stream: the error that stopped the decoder, or [`Error::Truncated`] if
    /// part of a message is buffered.
    pub fn finish(&self) -> Result<()> {
        if let Some(e) = &self.failed {
            return Err(e.clone());
        }
        let have = self.buffered() as u64;
        if have > 0 {
            return Err(Error::Truncated {
                need: self.wanted(),
                have,
            });
        }
        Ok(())
    }

    /// Forget everything (buffer and error), e.g. for a new connection.
    pub fn reset(&mut self) {
        self.buf.clear();
        self.start = 0;
        self.failed = None;
    }

    /// The whole size of the next message as far as known (58 until its header is in).
    fn wanted(&self) -> u64 {
        match self.peek_header() {
            Some(Ok(h)) => {
                (HEADER_SIZE as u64).saturating_add(h.body_size.min(self.options.max_body))
            }
            _ => HEADER_SIZE as u64,
        }
    }

    fn peek_header(&self) -> Option<Result<Header>> {
        let head = self.buf.get(self.start..)?.first_chunk::<HEADER_SIZE>()?;
        Some(Header::decode(head))
    }

    /// Check the next message and step over it; offsets are absolute in `buf`.
    fn frame(&mut self) -> Result<Option<Framed>> {
        let header = match self.peek_header() {
            None => return Ok(None),
            Some(h) => h?,
        };
        if header.body_size > self.options.max_body {
            return Err(Error::BodyTooLarge {
                size: header.body_size,
                max: self.options.max_body,
            });
        }
        let too_large = Error::BodyTooLarge {
            size: header.body_size,
            max: self.options.max_body,
        };
        let body_start = self.start + HEADER_SIZE;
        // Only a limit set near u64::MAX lets these fail.
        let body_len = usize::try_from(header.body_size).map_err(|_| too_large.clone())?;
        let body_end = body_start.checked_add(body_len).ok_or(too_large)?;
        let Some(body) = self.buf.get(body_start..body_end) else {
            return Ok(None);
        };
        let computed = crc64(body);
        if computed != header.crc {
            return Err(Error::BadCrc {
                expected: header.crc,
                computed,
            });
        }
        let parts = split_body(header.version, body)?;
        let at = |r: Range<usize>| body_start + r.start..body_start + r.end;
        let framed = Framed {
            header,
            extended: parts.extended,
            content: at(parts.content),
            metadata_index: at(parts.metadata_index),
            metadata_data: at(parts.metadata_data),
        };
        self.start = body_end;
        Ok(Some(framed))
    }
}

/// The parts of a body, relative to its start.
struct Parts {
    extended: Option<ExtendedHeader>,
    content: Range<usize>,
    metadata_index: Range<usize>,
    metadata_data: Range<usize>,
}

fn split_body(version: HeaderVersion, body: &[u8]) -> Result<Parts> {
    let len = body.len();
    if version == HeaderVersion::V1 {
        return Ok(Parts {
            extended: None,
            content: 0..len,
            metadata_index: len..len,
            metadata_data: len..len,
        });
    }
    let ext = ExtendedHeader::decode(body)?;
    let ext_len = usize::from(ext.size);
    let meta_total = ext.metadata_total();
    let room = len
        .checked_sub(ext_len)
        .ok_or(Error::BadExtendedHeader("extended header past the body"))?;
    if meta_total > room as u64 {
        return Err(Error::BadExtendedHeader("metadata past the body"));
    }
    // At most `room`, so it fits.
    let meta_start = len - meta_total as usize;
    let index_end = meta_start + usize::from(ext.metadata_header_size);
    let section = body.get(meta_start..).unwrap_or(&[]);
    Metadata::parse(section, ext.metadata_header_size)?;
    Ok(Parts {
        extended: Some(ext),
        content: ext_len..meta_start,
        metadata_index: meta_start..index_end,
        metadata_data: index_end..len,
    })
}
