//! `PHSR <opt>`: `<nn>` handle count (2 hex), then per handle 2-hex handle + 3-hex status.

use super::{Cursor, Reply, ascii_text, finish_ascii, push_hex};
use crate::error::{Error, Result};

/// One PHSR entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PhsrEntry {
    /// Port handle.
    pub handle: u8,
    /// Port status, 12 bits: b0 occupied, b1–3 GPIO/switches, b4 initialized, b5 enabled.
    pub status: u16,
}

/// A PHSR reply.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Phsr(pub Vec<PhsrEntry>);

impl Reply for Phsr {
    fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        let n = u8::try_from(self.0.len()).map_err(|_| Error::TooManyHandles(self.0.len()))?;
        if let Some(e) = self.0.iter().find(|e| e.status > 0xFFF) {
            return Err(Error::BadParameter {
                what: "PHSR status (12 bits)",
                value: format!("{:#X}", e.status),
            });
        }
        let start = out.len();
        push_hex(out, u32::from(n), 2);
        for e in &self.0 {
            push_hex(out, u32::from(e.handle), 2);
            push_hex(out, u32::from(e.status), 3);
        }
        finish_ascii(out, start);
        Ok(())
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        let mut c = Cursor::new(ascii_text(bytes)?);
        let n = c.hex(2)?;
        let mut entries = Vec::with_capacity(n as usize);
        for _ in 0..n {
            // Two hex digits fit a u8, three a u16.
            let handle = c.hex(2)? as u8;
            let status = c.hex(3)? as u16;
            entries.push(PhsrEntry { handle, status });
        }
        c.end()?;
        Ok(Phsr(entries))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn worked_examples() {
        assert_eq!(Phsr::decode(b"001414\r"), Ok(Phsr(vec![])));
        assert_eq!(Phsr(vec![]).to_bytes().unwrap(), b"001414\r");
        let one = Phsr(vec![PhsrEntry {
            handle: 0x0A,
            status: 0x001,
        }]);
        assert_eq!(one.to_bytes().unwrap(), b"010A001C1B5\r");
        let four = Phsr::decode(b"040A01F0B01F0C01F0D01F2DDB\r").unwrap();
        assert_eq!(four.0.len(), 4);
        assert_eq!(
            four.0[3],
            PhsrEntry {
                handle: 0x0D,
                status: 0x01F
            }
        );
        assert_eq!(four.to_bytes().unwrap(), b"040A01F0B01F0C01F0D01F2DDB\r");
        // The count must match the entries.
        assert!(
            Phsr::decode(&[&b"020A001"[..], &crate::crc16(b"020A001").to_be_bytes()].concat())
                .is_err()
        );
        let short = format!("020A001{:04X}\r", crate::crc16(b"020A001"));
        assert_eq!(
            Phsr::decode(short.as_bytes()),
            Err(Error::Truncated { need: 9, have: 7 })
        );
    }

    proptest! {
        #[test]
        fn round_trip(entries in proptest::collection::vec((any::<u8>(), 0u16..0x1000), 0..30)) {
            let p = Phsr(entries.into_iter().map(|(handle, status)| PhsrEntry { handle, status }).collect());
            let bytes = p.to_bytes().unwrap();
            let back = Phsr::decode(&bytes).unwrap();
            prop_assert_eq!(&back, &p);
            prop_assert_eq!(back.to_bytes().unwrap(), bytes);
        }
    }
}
