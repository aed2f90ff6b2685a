//! `OKAY`, `ERROR<xx>` and `WARNING<xx>` (ndi-protocol.md §5).

use super::{Cursor, Reply, ascii_text, finish_ascii, push_hex};
use crate::error::{Error, Result};

/// `OKAYA896\r`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Okay;

/// The bytes of [`Okay`] on the wire (CRC and CR), computed at compile time.
pub const OKAY_BYTES: [u8; 9] = crate::crc::with_crc(b"OKAY");

/// `ERROR<2 hex>`: the device's error code (e.g. 0x04 bad command CRC, 0x0C invalid in current mode).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ErrorReply(pub u8);

impl ErrorReply {
    /// What the code means (ndi-protocol.md §5, GUIDE4 table 4-1).
    pub fn text(&self) -> &'static str {
        match self.0 {
            0x01 => "invalid command",
            0x02 => "command too long",
            0x03 => "command too short",
            0x04 => "invalid CRC",
            0x05 => "command timed out",
            0x06 => "bad COMM settings",
            0x07 => "wrong number of parameters",
            0x08 => "invalid port handle",
            0x09 => "invalid mode or priority",
            0x0C => "invalid in the current mode",
            0x0D => "no tool on that handle",
            0x0E => "handle not initialised",
            0x0F => "handle not enabled",
            0x10 => "system not initialised",
            0x11 => "unable to stop tracking",
            0x12 => "unable to start tracking",
            0x13 => "unable to initialise the handle (tool definition missing?)",
            0x14 => "invalid field generator characterisation",
            0x15 => "unable to initialise the system",
            0x23 => "parameter out of range",
            0x2B => "handle not allocated",
            0x2C => "handle became unoccupied",
            0x2D => "all handles allocated",
            _ => "see the NDI API guide",
        }
    }
}

/// `WARNING<2 hex>`: the command was carried out with a warning.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Warning(pub u8);

fn unexpected(text: &[u8]) -> Error {
    Error::UnexpectedReply(String::from_utf8_lossy(text).into_owned())
}

impl Reply for Okay {
    fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        let start = out.len();
        out.extend_from_slice(b"OKAY");
        finish_ascii(out, start);
        Ok(())
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        let text = ascii_text(bytes)?;
        if text == b"OKAY" {
            Ok(Okay)
        } else {
            Err(unexpected(text))
        }
    }
}

fn encode_code(out: &mut Vec<u8>, prefix: &[u8], code: u8) {
    let start = out.len();
    out.extend_from_slice(prefix);
    push_hex(out, u32::from(code), 2);
    finish_ascii(out, start);
}

fn decode_code(bytes: &[u8], prefix: &[u8]) -> Result<u8> {
    let text = ascii_text(bytes)?;
    let mut c = Cursor::new(text);
    if !c.eat(prefix) {
        return Err(unexpected(text));
    }
    let code = c.hex(2)?;
    c.end()?;
    // Two hex digits always fit in a u8.
    Ok(code as u8)
}

impl ErrorReply {
    /// The reply on the wire (`ERROR`, two hex digits, CRC, CR) without allocating.
    pub const fn to_array(self) -> [u8; 12] {
        const HEX: &[u8; 16] = b"0123456789ABCDEF";
        let text = [
            b'E',
            b'R',
            b'R',
            b'O',
            b'R',
            HEX[(self.0 >> 4) as usize],
            HEX[(self.0 & 0xF) as usize],
        ];
        crate::crc::with_crc(&text)
    }
}

impl Reply for ErrorReply {
    fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        encode_code(out, b"ERROR", self.0);
        Ok(())
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        decode_code(bytes, b"ERROR").map(ErrorReply)
    }
}

impl Reply for Warning {
    fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        encode_code(out, b"WARNING", self.0);
        Ok(())
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        decode_code(bytes, b"WARNING").map(Warning)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn worked_examples() {
        assert_eq!(Okay.to_bytes().unwrap(), b"OKAYA896\r");
        assert_eq!(Okay.to_bytes().unwrap(), OKAY_BYTES);
        assert_eq!(&ErrorReply(0x01).to_array(), b"ERROR016BC2\r");
        assert_eq!(Okay::decode(b"OKAYA896\r"), Ok(Okay));
        assert_eq!(Okay::decode(b"OKAYA896"), Ok(Okay));
        assert_eq!(ErrorReply(0x01).to_bytes().unwrap(), b"ERROR016BC2\r");
        assert_eq!(ErrorReply(0x0C).to_bytes().unwrap(), b"ERROR0C4E42\r");
        assert_eq!(ErrorReply::decode(b"ERROR0C4E42\r"), Ok(ErrorReply(0x0C)));
        assert_eq!(
            Okay::decode(b"OKAYA897\r"),
            Err(Error::BadCrc {
                expected: 0xA897,
                computed: 0xA896
            })
        );
        assert!(matches!(
            Okay::decode(b"ERROR016BC2\r"),
            Err(Error::UnexpectedReply(_))
        ));
        assert!(matches!(
            ErrorReply::decode(b"OKAYA896\r"),
            Err(Error::UnexpectedReply(_))
        ));
        assert_eq!(
            Okay::decode(b"OK\r"),
            Err(Error::Truncated { need: 5, have: 3 })
        );
    }

    proptest! {
        #[test]
        fn round_trip(code: u8) {
            for bytes in [ErrorReply(code).to_bytes().unwrap(), Warning(code).to_bytes().unwrap()] {
                let e = ErrorReply::decode(&bytes).map(|e| e.to_bytes().unwrap());
                let w = Warning::decode(&bytes).map(|w| w.to_bytes().unwrap());
                prop_assert!(e.as_ref() == Ok(&bytes) || w.as_ref() == Ok(&bytes));
            }
            prop_assert_eq!(ErrorReply::decode(&ErrorReply(code).to_bytes().unwrap()), Ok(ErrorReply(code)));
            prop_assert_eq!(ErrorReply(code).to_array().to_vec(), ErrorReply(code).to_bytes().unwrap());
            prop_assert_eq!(Warning::decode(&Warning(code).to_bytes().unwrap()), Ok(Warning(code)));
        }
    }
}
