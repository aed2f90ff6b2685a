//! Writing whole messages into a caller's buffer, without allocating.
//!
//! The encoder lays the body out (extended header, content, metadata for header version 2),
//! computes the CRC-64 over it, then writes the header in front. A version 1 TRANSFORM is
//! [`TRANSFORM_MESSAGE_LEN`] bytes, so the per-frame path can keep one stack array per message.

use crate::body::Content;
use crate::crc::crc64;
use crate::error::{Error, Result};
use crate::header::{EXTENDED_HEADER_SIZE, ExtendedHeader, HEADER_SIZE, Header, HeaderVersion};
use crate::metadata::{self, MetaEntry};
use crate::name::DeviceName;
use crate::timestamp::Timestamp;

/// Size of a header version 1 TRANSFORM message.
pub const TRANSFORM_MESSAGE_LEN: usize = HEADER_SIZE + crate::body::transform::CONTENT_SIZE;

/// Everything of a message but its content: header version, device name, timestamp and, for
/// header version 2, the message id and metadata.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Envelope<'a> {
    /// Header version.
    pub version: HeaderVersion,
    /// Device name.
    pub device_name: DeviceName,
    /// Timestamp.
    pub timestamp: Timestamp,
    /// Message id (header version 2 only; ignored for version 1).
    pub message_id: u32,
    /// Metadata (header version 2 only; an error for version 1 unless empty).
    pub metadata: &'a [MetaEntry<'a>],
}

impl Envelope<'static> {
    /// A header version 1 envelope.
    pub const fn v1(device_name: DeviceName, timestamp: Timestamp) -> Self {
        Self {
            version: HeaderVersion::V1,
            device_name,
            timestamp,
            message_id: 0,
            metadata: &[],
        }
    }

    /// A header version 2 envelope with message id 0 and no metadata.
    pub const fn v2(device_name: DeviceName, timestamp: Timestamp) -> Self {
        Self {
            version: HeaderVersion::V2,
            ..Self::v1(device_name, timestamp)
        }
    }
}

impl<'a> Envelope<'a> {
    /// With this message id.
    pub const fn with_message_id(mut self, message_id: u32) -> Self {
        self.message_id = message_id;
        self
    }

    /// With this metadata.
    pub const fn with_metadata<'b>(self, metadata: &'b [MetaEntry<'b>]) -> Envelope<'b>
    where
        'a: 'b,
    {
        Envelope {
            version: self.version,
            device_name: self.device_name,
            timestamp: self.timestamp,
            message_id: self.message_id,
            metadata,
        }
    }
}

/// Where the parts of the body go.
struct Layout {
    ext: Option<ExtendedHeader>,
    content_len: usize,
    metadata_len: usize,
    body_len: usize,
}

fn layout<C: Content + ?Sized>(envelope: &Envelope<'_>, content: &C) -> Result<Layout> {
    content.check()?;
    let content_len = content.content_len();
    let (ext, metadata_len) = match envelope.version {
        HeaderVersion::V1 => {
            if !envelope.metadata.is_empty() {
                return Err(Error::MetadataNeedsV2);
            }
            (None, 0)
        }
        HeaderVersion::V2 => {
            let (index, data) = metadata::sizes(envelope.metadata)?;
            let ext = ExtendedHeader {
                size: EXTENDED_HEADER_SIZE as u16,
                metadata_header_size: index,
                metadata_size: data,
                message_id: envelope.message_id,
            };
            (Some(ext), usize::from(index) + data as usize)
        }
    };
    let ext_len = if ext.is_some() {
        EXTENDED_HEADER_SIZE
    } else {
        0
    };
    Ok(Layout {
        ext,
        content_len,
        metadata_len,
        body_len: ext_len + content_len + metadata_len,
    })
}

/// The size of the encoded message.
pub fn encoded_len<C: Content + ?Sized>(envelope: &Envelope<'_>, content: &C) -> Result<usize> {
    Ok(HEADER_SIZE + layout(envelope, content)?.body_len)
}

/// Write the message into the front of `out`; returns its length.
///
/// ```
/// use emcal_igtl::{DeviceName, Envelope, Timestamp, Transform, TRANSFORM_MESSAGE_LEN, encode};
/// let envelope = Envelope::v1(DeviceName::new("Sensor0AToTracker")?, Timestamp::from_unix_nanos(1)?);
/// let mut buf = [0u8; TRANSFORM_MESSAGE_LEN];
/// let n = encode(&mut buf, &envelope, &Transform::IDENTITY)?;
/// assert_eq!(n, 106);
/// assert_eq!(&buf[2..11], b"TRANSFORM");
/// # Ok::<(), emcal_igtl::Error>(())
/// ```
pub fn encode<C: Content + ?Sized>(
    out: &mut [u8],
    envelope: &Envelope<'_>,
    content: &C,
) -> Result<usize> {
    let layout = layout(envelope, content)?;
    let total = HEADER_SIZE + layout.body_len;
    let have = out.len();
    let Some((head, rest)) = out
        .get_mut(..total)
        .and_then(|m| m.split_first_chunk_mut::<HEADER_SIZE>())
    else {
        return Err(Error::OutputTooSmall { need: total, have });
    };
    let mut at = 0;
    if let Some(ext) = layout.ext {
        let mut ext_bytes = [0; EXTENDED_HEADER_SIZE];
        ext.encode(&mut ext_bytes);
        rest[..EXTENDED_HEADER_SIZE].copy_from_slice(&ext_bytes);
        at = EXTENDED_HEADER_SIZE;
    }
    content.write_content(&mut rest[at..at + layout.content_len]);
    at += layout.content_len;
    if layout.ext.is_some() {
        metadata::write(envelope.metadata, &mut rest[at..at + layout.metadata_len]);
    }
    let header = Header {
        version: envelope.version,
        type_name: content.type_name(),
        device_name: envelope.device_name,
        timestamp: envelope.timestamp,
        body_size: layout.body_len as u64,
        crc: crc64(rest),
    };
    header.encode(head);
    Ok(total)
}

/// The message in a new vector (for tests and rare messages; the per-frame path uses [`encode`]).
pub fn encode_to_vec<C: Content + ?Sized>(envelope: &Envelope<'_>, content: &C) -> Result<Vec<u8>> {
    let mut out = vec![0; encoded_len(envelope, content)?];
    encode(&mut out, envelope, content)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::body::{Empty, Status, StatusCode, Transform};
    use crate::name::Name;

    fn device() -> DeviceName {
        DeviceName::new("Sensor0AToTracker").unwrap()
    }

    #[test]
    fn v1_transform_layout() {
        let env = Envelope::v1(device(), Timestamp::from_parts(5, 6));
        let t = Transform::from_quaternion([1.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0]).unwrap();
        let mut buf = [0xAAu8; TRANSFORM_MESSAGE_LEN + 3];
        let n = encode(&mut buf, &env, &t).unwrap();
        assert_eq!(n, TRANSFORM_MESSAGE_LEN);
        assert_eq!(buf[n], 0xAA, "nothing past the message");
        let mut head = [0u8; HEADER_SIZE];
        head.copy_from_slice(&buf[..HEADER_SIZE]);
        let h = Header::decode(&head).unwrap();
        assert_eq!(h.type_name, "TRANSFORM");
        assert_eq!(h.device_name, device());
        assert_eq!(h.body_size, 48);
        assert_eq!(h.crc, crc64(&buf[HEADER_SIZE..n]));
        assert_eq!(&buf[HEADER_SIZE..n], &t.to_bytes());
    }

    #[test]
    fn v2_layout_and_sizes() {
        let meta = [MetaEntry::text("Status", "OK")];
        let env = Envelope::v2(device(), Timestamp::ZERO)
            .with_message_id(42)
            .with_metadata(&meta);
        let bytes = encode_to_vec(&env, &Empty::get_status()).unwrap();
        // 58 + 12 + 0 + (2 + 8) + 8
        assert_eq!(bytes.len(), 88);
        assert_eq!(&bytes[58..70], &[0, 12, 0, 10, 0, 0, 0, 8, 0, 0, 0, 42]);
        assert_eq!(&bytes[70..72], &[0, 1]);
        assert_eq!(&bytes[80..], b"StatusOK");
        // No metadata still writes the empty index, as pyigtl does.
        let bytes = encode_to_vec(
            &Envelope::v2(device(), Timestamp::ZERO),
            &Empty::get_status(),
        )
        .unwrap();
        assert_eq!(bytes.len(), 58 + 12 + 2);
    }

    #[test]
    fn refusals() {
        let meta = [MetaEntry::text("k", "v")];
        let env = Envelope::v1(device(), Timestamp::ZERO).with_metadata(&meta);
        assert_eq!(
            encode_to_vec(&env, &Transform::IDENTITY),
            Err(Error::MetadataNeedsV2)
        );
        let env = Envelope::v1(device(), Timestamp::ZERO);
        let mut small = [0u8; TRANSFORM_MESSAGE_LEN - 1];
        assert_eq!(
            encode(&mut small, &env, &Transform::IDENTITY),
            Err(Error::OutputTooSmall {
                need: TRANSFORM_MESSAGE_LEN,
                have: TRANSFORM_MESSAGE_LEN - 1
            })
        );
        let bad = Status {
            code: StatusCode::OK,
            subcode: 0,
            error_name: Name::EMPTY,
            message: "nul\0inside",
        };
        assert!(matches!(
            encode_to_vec(&env, &bad),
            Err(Error::BadText { .. })
        ));
    }
}
