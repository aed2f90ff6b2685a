//! The 58-byte message header and the 12-byte extended header of header version 2.
//!
//! ```text
//!  0   2            14                   34          42          50          58
//!  | V | TYPE (12)  | DEVICE_NAME (20)   | TIMESTAMP | BODY_SIZE | CRC64     | body ...
//! ```
//!
//! All numbers big-endian. The CRC covers the whole body. With header version 2 the body starts
//! with the extended header and ends with the metadata:
//!
//! ```text
//!  body = | EXT_HEADER_SIZE u16 | METADATA_HEADER_SIZE u16 | METADATA_SIZE u32 | MSG_ID u32 |
//!         | (any further extended header bytes) | content | metadata header | metadata |
//! ```
//!
//! `METADATA_HEADER_SIZE` counts the index (`INDEX_COUNT u16`, then 8 bytes per entry) and
//! `METADATA_SIZE` the keys and values; this is the layout of the reference library and pyigtl
//! (the protocol page's drawing of the extended header is older than both).

use crate::error::{Error, Result};
use crate::name::{DeviceName, Name, TypeName};
use crate::timestamp::Timestamp;

/// Size of the message header.
pub const HEADER_SIZE: usize = 58;
/// Size of the extended header that version 2 writes (a reader accepts larger ones).
pub const EXTENDED_HEADER_SIZE: usize = 12;

/// The header format version (not the protocol version: protocol versions 1 and 2 use header
/// version 1, protocol version 3 uses header version 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum HeaderVersion {
    /// Header and content only; what Slicer's OpenIGTLinkIF sends and expects by default.
    #[default]
    V1,
    /// Extended header, content and metadata.
    V2,
}

impl HeaderVersion {
    /// The number in the header's `V` field.
    pub const fn number(self) -> u16 {
        match self {
            Self::V1 => 1,
            Self::V2 => 2,
        }
    }

    /// The version for a `V` field, if this crate reads it.
    pub fn from_number(v: u16) -> Result<Self> {
        match v {
            1 => Ok(Self::V1),
            2 => Ok(Self::V2),
            other => Err(Error::UnsupportedVersion(other)),
        }
    }
}

/// A decoded message header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Header version.
    pub version: HeaderVersion,
    /// Message type, e.g. `TRANSFORM`.
    pub type_name: TypeName,
    /// Device name, e.g. `Sensor0AToTracker`.
    pub device_name: DeviceName,
    /// When the data was made.
    pub timestamp: Timestamp,
    /// Size of everything after the header.
    pub body_size: u64,
    /// CRC-64 of the body.
    pub crc: u64,
}

impl Header {
    /// Decode the 58 header bytes (names and version are checked; size and CRC are not).
    pub fn decode(bytes: &[u8; HEADER_SIZE]) -> Result<Self> {
        let version = HeaderVersion::from_number(u16::from_be_bytes([bytes[0], bytes[1]]))?;
        Ok(Self {
            version,
            type_name: Name::from_field("type", &sub(bytes, 2))?,
            device_name: Name::from_field("device", &sub(bytes, 14))?,
            timestamp: Timestamp(u64::from_be_bytes(sub(bytes, 34))),
            body_size: u64::from_be_bytes(sub(bytes, 42)),
            crc: u64::from_be_bytes(sub(bytes, 50)),
        })
    }

    /// Encode into 58 bytes.
    pub fn encode(&self, out: &mut [u8; HEADER_SIZE]) {
        out[0..2].copy_from_slice(&self.version.number().to_be_bytes());
        out[2..14].copy_from_slice(self.type_name.field());
        out[14..34].copy_from_slice(self.device_name.field());
        out[34..42].copy_from_slice(&self.timestamp.0.to_be_bytes());
        out[42..50].copy_from_slice(&self.body_size.to_be_bytes());
        out[50..58].copy_from_slice(&self.crc.to_be_bytes());
    }

    /// The encoded header as an array.
    pub fn to_bytes(&self) -> [u8; HEADER_SIZE] {
        let mut out = [0; HEADER_SIZE];
        self.encode(&mut out);
        out
    }
}

/// `bytes[at..at + M]` as an array (zeros past the end; `at + M <= 58` at every call site).
pub(crate) fn sub<const M: usize>(bytes: &[u8], at: usize) -> [u8; M] {
    let mut out = [0; M];
    if let Some(s) = bytes.get(at..at + M) {
        out.copy_from_slice(s);
    }
    out
}

/// The extended header of a header version 2 message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ExtendedHeader {
    /// Its own size (12 for what this crate writes; a reader skips anything past 12).
    pub size: u16,
    /// Size of the metadata index (`2 + 8 × entries`, or 0 when there is no metadata section).
    pub metadata_header_size: u16,
    /// Size of the metadata keys and values.
    pub metadata_size: u32,
    /// Message id (0 when unused).
    pub message_id: u32,
}

impl ExtendedHeader {
    /// Read it from the start of a body.
    pub fn decode(body: &[u8]) -> Result<Self> {
        let Some(b) = body.get(..EXTENDED_HEADER_SIZE) else {
            return Err(Error::BadExtendedHeader(
                "body shorter than the 12-byte extended header",
            ));
        };
        let ext = Self {
            size: u16::from_be_bytes([b[0], b[1]]),
            metadata_header_size: u16::from_be_bytes([b[2], b[3]]),
            metadata_size: u32::from_be_bytes([b[4], b[5], b[6], b[7]]),
            message_id: u32::from_be_bytes([b[8], b[9], b[10], b[11]]),
        };
        if usize::from(ext.size) < EXTENDED_HEADER_SIZE {
            return Err(Error::BadExtendedHeader("extended header size below 12"));
        }
        Ok(ext)
    }

    /// Write the first 12 bytes.
    pub fn encode(&self, out: &mut [u8; EXTENDED_HEADER_SIZE]) {
        out[0..2].copy_from_slice(&self.size.to_be_bytes());
        out[2..4].copy_from_slice(&self.metadata_header_size.to_be_bytes());
        out[4..8].copy_from_slice(&self.metadata_size.to_be_bytes());
        out[8..12].copy_from_slice(&self.message_id.to_be_bytes());
    }

    /// Bytes of the metadata section (index and data).
    pub fn metadata_total(&self) -> u64 {
        u64::from(self.metadata_header_size) + u64::from(self.metadata_size)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn layout() {
        let h = Header {
            version: HeaderVersion::V1,
            type_name: TypeName::new("TRANSFORM").unwrap(),
            device_name: DeviceName::new("Tool").unwrap(),
            timestamp: Timestamp::from_parts(1, 2),
            body_size: 48,
            crc: 0x0102_0304_0506_0708,
        };
        let b = h.to_bytes();
        assert_eq!(&b[0..2], &[0, 1]);
        assert_eq!(&b[2..14], b"TRANSFORM\0\0\0");
        assert_eq!(&b[14..18], b"Tool");
        assert!(b[18..34].iter().all(|&x| x == 0));
        assert_eq!(&b[34..42], &[0, 0, 0, 1, 0, 0, 0, 2]);
        assert_eq!(&b[42..50], &[0, 0, 0, 0, 0, 0, 0, 48]);
        assert_eq!(&b[50..58], &[1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(Header::decode(&b).unwrap(), h);
    }

    #[test]
    fn versions() {
        let mut b = [0u8; HEADER_SIZE];
        for v in [0u16, 3, 0xFFFF] {
            b[..2].copy_from_slice(&v.to_be_bytes());
            assert_eq!(Header::decode(&b), Err(Error::UnsupportedVersion(v)));
        }
        b[..2].copy_from_slice(&2u16.to_be_bytes());
        assert_eq!(Header::decode(&b).unwrap().version, HeaderVersion::V2);
    }

    #[test]
    fn extended_header_checks() {
        assert!(ExtendedHeader::decode(&[0; 11]).is_err());
        assert!(ExtendedHeader::decode(&[0; 12]).is_err());
        let ext = ExtendedHeader {
            size: 12,
            metadata_header_size: 10,
            metadata_size: 7,
            message_id: 9,
        };
        let mut b = [0; EXTENDED_HEADER_SIZE];
        ext.encode(&mut b);
        assert_eq!(ExtendedHeader::decode(&b).unwrap(), ext);
        assert_eq!(ext.metadata_total(), 17);
    }

    proptest! {
        #[test]
        fn header_round_trip(
            v2 in any::<bool>(),
            type_name in "[A-Z_]{0,12}",
            device in "[ -~]{0,20}",
            timestamp in any::<u64>(),
            body_size in any::<u64>(),
            crc in any::<u64>(),
        ) {
            let h = Header {
                version: if v2 { HeaderVersion::V2 } else { HeaderVersion::V1 },
                type_name: TypeName::new(&type_name).unwrap(),
                device_name: DeviceName::new(&device).unwrap(),
                timestamp: Timestamp(timestamp),
                body_size,
                crc,
            };
            prop_assert_eq!(Header::decode(&h.to_bytes()).unwrap(), h);
        }

        #[test]
        fn any_header_no_panic(bytes in any::<[u8; 32]>(), rest in any::<[u8; 26]>()) {
            let mut b = [0u8; HEADER_SIZE];
            b[..32].copy_from_slice(&bytes);
            b[32..].copy_from_slice(&rest);
            let _ = Header::decode(&b);
        }
    }
}
