//! `BEEP <n>`: `1` if the beep started, `0` if the system was busy.

use super::{Reply, ascii_text, finish_ascii};
use crate::error::{Error, Result};

/// The BEEP reply digit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Beep(pub u8);

impl Reply for Beep {
    fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        if self.0 > 9 {
            return Err(Error::BadParameter {
                what: "BEEP reply digit",
                value: self.0.to_string(),
            });
        }
        let start = out.len();
        out.push(b'0' + self.0);
        finish_ascii(out, start);
        Ok(())
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        match ascii_text(bytes)? {
            [d] if d.is_ascii_digit() => Ok(Beep(d - b'0')),
            other => Err(Error::UnexpectedReply(
                String::from_utf8_lossy(other).into_owned(),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worked_example_and_round_trip() {
        assert_eq!(Beep(1).to_bytes().unwrap(), b"1D4C1\r");
        assert_eq!(Beep::decode(b"1D4C1\r"), Ok(Beep(1)));
        for d in 0..10 {
            let b = Beep(d).to_bytes().unwrap();
            assert_eq!(Beep::decode(&b), Ok(Beep(d)));
        }
        assert!(Beep(10).to_bytes().is_err());
        assert!(Beep::decode(b"OKAYA896\r").is_err());
    }
}
