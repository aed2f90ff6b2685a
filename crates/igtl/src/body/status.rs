//! `STATUS`: a status code, a device-specific sub code, an error name and a message.
//!
//! ```text
//!  | CODE u16 | SUBCODE i64 | ERROR_NAME char[20] | MESSAGE (body size − 30 bytes) |
//! ```
//!
//! The message is written with a terminating NUL, as the reference library does; a reader takes
//! the bytes up to the first NUL (or the end).

use super::Content;
use crate::error::{Error, Result};
use crate::name::{Name, TypeName};

/// The type name.
pub const TYPE: &str = "STATUS";
/// Size of the fixed part (code, sub code, error name).
pub const FIXED_SIZE: usize = 30;

/// A status code (the standard's list as constants; any `u16` is carried).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct StatusCode(pub u16);

impl StatusCode {
    /// 0: invalid packet.
    pub const INVALID: Self = Self(0);
    /// 1: OK (the default).
    pub const OK: Self = Self(1);
    /// 2: unknown error.
    pub const UNKNOWN_ERROR: Self = Self(2);
    /// 3: panic mode (emergency).
    pub const PANIC: Self = Self(3);
    /// 4: not found (file, configuration, device …).
    pub const NOT_FOUND: Self = Self(4);
    /// 5: access denied.
    pub const ACCESS_DENIED: Self = Self(5);
    /// 6: busy.
    pub const BUSY: Self = Self(6);
    /// 7: time out / connection lost.
    pub const TIME_OUT: Self = Self(7);
    /// 8: overflow / can't be reached.
    pub const OVERFLOW: Self = Self(8);
    /// 9: checksum error.
    pub const CHECKSUM_ERROR: Self = Self(9);
    /// 10: configuration error.
    pub const CONFIG_ERROR: Self = Self(10);
    /// 11: not enough resource (memory, storage …).
    pub const RESOURCE_ERROR: Self = Self(11);
    /// 12: illegal or unknown instruction (or feature not implemented).
    pub const UNKNOWN_INSTRUCTION: Self = Self(12);
    /// 13: device not ready (starting up).
    pub const NOT_READY: Self = Self(13);
    /// 14: manual mode (device does not accept commands).
    pub const MANUAL_MODE: Self = Self(14);
    /// 15: device disabled.
    pub const DISABLED: Self = Self(15);
    /// 16: device not present.
    pub const NOT_PRESENT: Self = Self(16);
    /// 17: device version not known.
    pub const UNKNOWN_VERSION: Self = Self(17);
    /// 18: hardware failure.
    pub const HARDWARE_FAILURE: Self = Self(18);
    /// 19: exiting / shut down in progress.
    pub const SHUT_DOWN: Self = Self(19);
}

/// A STATUS content, borrowing its message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Status<'a> {
    /// Status code.
    pub code: StatusCode,
    /// Device-specific sub code.
    pub subcode: i64,
    /// Error name (`char[20]`), e.g. `OK`, `Error`.
    pub error_name: Name<20>,
    /// Message (no NUL).
    pub message: &'a str,
}

impl<'a> Status<'a> {
    /// Decode a content of at least 30 bytes.
    pub fn decode(content: &'a [u8]) -> Result<Self> {
        let Some((fixed, text)) = content.split_at_checked(FIXED_SIZE) else {
            return Err(Error::BadContentSize {
                type_name: TYPE,
                size: content.len(),
                expected: "at least 30",
            });
        };
        let code: [u8; 2] = crate::header::sub(fixed, 0);
        let subcode: [u8; 8] = crate::header::sub(fixed, 2);
        let name: [u8; 20] = crate::header::sub(fixed, 10);
        let end = text.iter().position(|&b| b == 0).unwrap_or(text.len());
        let message = std::str::from_utf8(&text[..end]).map_err(|_| Error::BadText {
            field: "status message",
        })?;
        Ok(Self {
            code: StatusCode(u16::from_be_bytes(code)),
            subcode: i64::from_be_bytes(subcode),
            error_name: Name::from_field("status error", &name)?,
            message,
        })
    }
}

impl Content for Status<'_> {
    fn type_name(&self) -> TypeName {
        super::type_name(TYPE.as_bytes())
    }

    fn content_len(&self) -> usize {
        FIXED_SIZE + self.message.len() + 1
    }

    fn write_content(&self, out: &mut [u8]) {
        use crate::metadata::put;
        put(out, 0, &self.code.0.to_be_bytes());
        put(out, 2, &self.subcode.to_be_bytes());
        put(out, 10, self.error_name.field());
        put(out, FIXED_SIZE, self.message.as_bytes());
        put(out, FIXED_SIZE + self.message.len(), &[0]);
    }

    fn check(&self) -> Result<()> {
        if self.message.contains('\0') {
            return Err(Error::BadText {
                field: "status message",
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn bytes(s: &Status<'_>) -> Vec<u8> {
        let mut out = vec![0; s.content_len()];
        s.write_content(&mut out);
        out
    }

    #[test]
    fn layout() {
        let s = Status {
            code: StatusCode::NOT_READY,
            subcode: -2,
            error_name: Name::new("Missing").unwrap(),
            message: "tool 0A out of volume",
        };
        let b = bytes(&s);
        assert_eq!(b.len(), 30 + 21 + 1);
        assert_eq!(&b[..2], &[0, 13]);
        assert_eq!(&b[2..10], &(-2i64).to_be_bytes());
        assert_eq!(&b[10..17], b"Missing");
        assert_eq!(b[29], 0);
        assert_eq!(b.last(), Some(&0));
        assert_eq!(Status::decode(&b).unwrap(), s);
        // Without the terminating NUL, and with bytes after it.
        assert_eq!(Status::decode(&b[..b.len() - 1]).unwrap(), s);
        let mut padded = b.clone();
        padded.extend_from_slice(b"junk");
        assert_eq!(Status::decode(&padded).unwrap(), s);
    }

    #[test]
    fn refusals() {
        assert!(Status::decode(&[0; 29]).is_err());
        let mut b = vec![0; 30];
        b.extend_from_slice(&[0xC3, 0x28]);
        assert!(matches!(Status::decode(&b), Err(Error::BadText { .. })));
        let s = Status {
            code: StatusCode::OK,
            subcode: 0,
            error_name: Name::EMPTY,
            message: "a\0b",
        };
        assert!(s.check().is_err());
    }

    proptest! {
        #[test]
        fn round_trip(code in any::<u16>(), subcode in any::<i64>(), name in "[ -~]{0,20}", message in "[^\u{0}]{0,40}") {
            let s = Status { code: StatusCode(code), subcode, error_name: Name::new(&name).unwrap(), message: &message };
            prop_assert!(s.check().is_ok());
            let b = bytes(&s);
            prop_assert_eq!(Status::decode(&b).unwrap(), s);
        }

        #[test]
        fn any_bytes_no_panic(b in proptest::collection::vec(any::<u8>(), 0..80)) {
            let _ = Status::decode(&b);
        }
    }
}
