//! Typed replies with `encode` and `decode`, one small file per reply type.
//!
//! Every ASCII reply is `<text><CRC16 as 4 hex><CR>`; decoders accept the input with or without the
//! final CR, check the CRC and validate every field, and `encode` writes the canonical form (upper-case
//! hex, CR), so that `encode(decode(bytes)) == bytes` for every reply a device sends.

pub mod apirev;
pub mod beep;
pub mod bx;
pub mod okay;
pub mod phinf;
pub mod phsr;
pub mod tx;
pub mod ver;

use crate::crc::crc16;
use crate::error::{Error, Result};
use crate::hex::{parse_hex, write_hex};

/// A reply whose layout does not depend on the command's options.
pub trait Reply: Sized {
    /// Append the complete reply (CRC and CR, or binary header and CRCs) to `out`.
    fn encode(&self, out: &mut Vec<u8>) -> Result<()>;

    /// Decode a complete reply.
    fn decode(bytes: &[u8]) -> Result<Self>;

    /// The complete reply as a new vector.
    fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.encode(&mut out)?;
        Ok(out)
    }
}

/// Check an ASCII reply's CRC and return its text (without CRC and CR).
pub fn ascii_text(bytes: &[u8]) -> Result<&[u8]> {
    let line = bytes.strip_suffix(b"\r").unwrap_or(bytes);
    let Some(split) = line.len().checked_sub(4) else {
        return Err(Error::Truncated {
            need: 5,
            have: bytes.len(),
        });
    };
    let (text, crc) = line.split_at(split);
    if let Some(i) = text.iter().position(|&b| b == b'\r') {
        return Err(Error::BadText { offset: i });
    }
    let expected = parse_hex(crc).ok_or(Error::BadHex { offset: split })?;
    // parse_hex of 4 digits always fits in u16.
    let expected = expected as u16;
    let computed = crc16(text);
    if expected != computed {
        return Err(Error::BadCrc { expected, computed });
    }
    Ok(text)
}

/// Append the CRC of `out[start..]` as 4 hex digits, then CR.
pub(crate) fn finish_ascii(out: &mut Vec<u8>, start: usize) {
    let crc = crc16(out.get(start..).unwrap_or_default());
    push_hex(out, u32::from(crc), 4);
    out.push(b'\r');
}

/// Append `digits` upper-case hex digits of `value`.
pub(crate) fn push_hex(out: &mut Vec<u8>, value: u32, digits: usize) {
    let mut buf = [0u8; 8];
    let digits = digits.min(8);
    write_hex(&mut buf[..digits], value);
    out.extend_from_slice(&buf[..digits]);
}

/// A cursor over reply text for the decoders.
#[derive(Debug)]
pub(crate) struct Cursor<'a> {
    text: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    pub(crate) fn new(text: &'a [u8]) -> Self {
        Self { text, pos: 0 }
    }

    pub(crate) fn pos(&self) -> usize {
        self.pos
    }

    pub(crate) fn remaining(&self) -> &'a [u8] {
        self.text.get(self.pos..).unwrap_or_default()
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.remaining().is_empty()
    }

    pub(crate) fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let s = self
            .text
            .get(self.pos..self.pos + n)
            .ok_or(Error::Truncated {
                need: self.pos + n,
                have: self.text.len(),
            })?;
        self.pos += n;
        Ok(s)
    }

    /// Take `prefix` if the text continues with it.
    pub(crate) fn eat(&mut self, prefix: &[u8]) -> bool {
        if self.remaining().starts_with(prefix) {
            self.pos += prefix.len();
            true
        } else {
            false
        }
    }

    /// `n` (1..=8) upper-case hex digits.
    pub(crate) fn hex(&mut self, n: usize) -> Result<u32> {
        let at = self.pos;
        let s = self.take(n)?;
        crate::hex::parse_hex_upper(s).ok_or(Error::BadHex { offset: at })
    }

    /// `n` printable ASCII characters.
    pub(crate) fn printable<const N: usize>(&mut self) -> Result<[u8; N]> {
        let at = self.pos;
        let s = self.take(N)?;
        if let Some(i) = s.iter().position(|b| !(b.is_ascii_graphic() || *b == b' ')) {
            return Err(Error::BadText { offset: at + i });
        }
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    pub(crate) fn end(&self) -> Result<()> {
        if self.is_empty() {
            Ok(())
        } else {
            Err(Error::BadLength {
                declared: self.text.len(),
                actual: self.pos,
            })
        }
    }
}

/// A fixed-width text field from `s`: truncated, or padded with spaces, to `N` bytes; characters that
/// are not printable ASCII become `?`.
pub fn fixed_text<const N: usize>(s: &str) -> [u8; N] {
    let mut a = [b' '; N];
    for (slot, b) in a.iter_mut().zip(s.bytes()) {
        *slot = if b.is_ascii_graphic() || b == b' ' {
            b
        } else {
            b'?'
        };
    }
    a
}

/// The text of a fixed-width field (always ASCII by construction).
pub fn fixed_str(a: &[u8]) -> &str {
    std::str::from_utf8(a).unwrap_or("")
}
