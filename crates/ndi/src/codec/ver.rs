//! `VER <n>`: free text in lines separated by LF, then the CRC (ndi-protocol.md §3).

use super::{Reply, ascii_text, finish_ascii};
use crate::error::{Error, Result};

/// The text of a VER reply (LFs included, CRC and CR excluded).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ver(pub String);

impl Ver {
    /// The text after `Freeze Tag:` (leading space kept, as SKS compares it), if present.
    pub fn freeze_tag(&self) -> Option<&str> {
        self.field("Freeze Tag:")
    }

    /// The text after `NDI S/N:` with surrounding blanks removed, if present.
    pub fn serial_number(&self) -> Option<&str> {
        self.field("NDI S/N:").map(str::trim)
    }

    fn field(&self, key: &str) -> Option<&str> {
        self.0.split('\n').find_map(|line| line.strip_prefix(key))
    }
}

impl Reply for Ver {
    fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        if let Some(i) = self.0.bytes().position(|b| b == b'\r') {
            return Err(Error::BadText { offset: i });
        }
        let start = out.len();
        out.extend_from_slice(self.0.as_bytes());
        finish_ascii(out, start);
        Ok(())
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        let text = ascii_text(bytes)?;
        let s = std::str::from_utf8(text).map_err(|e| Error::BadText {
            offset: e.valid_up_to(),
        })?;
        Ok(Ver(s.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// VER 0 of a real Aurora (sawNDITracker issue #6).
    const AURORA_VER0: &str = "Aurora Control Firmware\nNDI S/N: D4-04652\nCharacterization Date: 2016-12-21\nFreeze Tag: AURORA Rev 008\nFreeze Date: 2013-07-25\n(C) Northern Digital Inc.\n";

    #[test]
    fn worked_examples() {
        assert_eq!(Ver("006".into()).to_bytes().unwrap(), b"0061994\r");
        assert_eq!(Ver::decode(b"0061994\r"), Ok(Ver("006".into())));
        let v = Ver(AURORA_VER0.into());
        let bytes = v.to_bytes().unwrap();
        assert_eq!(&bytes[bytes.len() - 1..], b"\r");
        let back = Ver::decode(&bytes).unwrap();
        assert_eq!(back, v);
        assert_eq!(back.freeze_tag(), Some(" AURORA Rev 008"));
        assert_eq!(back.serial_number(), Some("D4-04652"));
        assert_eq!(
            Ver("a\rb".into()).to_bytes(),
            Err(Error::BadText { offset: 1 })
        );
    }

    proptest! {
        #[test]
        fn round_trip(text in "[ -~\n]{0,200}") {
            let bytes = Ver(text.clone()).to_bytes().unwrap();
            let v = Ver::decode(&bytes).unwrap();
            prop_assert_eq!(&v.0, &text);
            prop_assert_eq!(v.to_bytes().unwrap(), bytes);
        }
    }
}
