//! `APIREV`: `<family>.<major 3 digits>.<minor 3 digits>`, e.g. `D.001.004`.

use super::{Cursor, Reply, ascii_text, finish_ascii};
use crate::error::{Error, Result};

/// An API revision.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ApiRev {
    /// The command-set family letter (`D` on an Aurora).
    pub family: u8,
    /// Major revision (0–999).
    pub major: u16,
    /// Minor revision (0–999).
    pub minor: u16,
}

fn digits3(c: &mut Cursor<'_>) -> Result<u16> {
    let at = c.pos();
    let s = c.take(3)?;
    s.iter().try_fold(0u16, |acc, &d| {
        d.is_ascii_digit()
            .then(|| acc * 10 + u16::from(d - b'0'))
            .ok_or(Error::BadDecimal { offset: at })
    })
}

impl Reply for ApiRev {
    fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        if !self.family.is_ascii_alphanumeric() || self.major > 999 || self.minor > 999 {
            return Err(Error::BadParameter {
                what: "APIREV fields",
                value: format!("{self:?}"),
            });
        }
        let start = out.len();
        out.push(self.family);
        out.extend_from_slice(format!(".{:03}.{:03}", self.major, self.minor).as_bytes());
        finish_ascii(out, start);
        Ok(())
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        let text = ascii_text(bytes)?;
        let mut c = Cursor::new(text);
        let family = c.take(1)?[0];
        if !family.is_ascii_alphanumeric() {
            return Err(Error::BadText { offset: 0 });
        }
        let dot = |c: &mut Cursor<'_>| {
            if c.eat(b".") {
                Ok(())
            } else {
                Err(Error::BadText { offset: c.pos() })
            }
        };
        dot(&mut c)?;
        let major = digits3(&mut c)?;
        dot(&mut c)?;
        let minor = digits3(&mut c)?;
        c.end()?;
        Ok(ApiRev {
            family,
            major,
            minor,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn worked_example() {
        let a = ApiRev {
            family: b'D',
            major: 1,
            minor: 4,
        };
        assert_eq!(a.to_bytes().unwrap(), b"D.001.00450D4\r");
        assert_eq!(ApiRev::decode(b"D.001.00450D4\r"), Ok(a));
        assert!(ApiRev::decode(b"D.0x1.004\r").is_err());
    }

    proptest! {
        #[test]
        fn round_trip(family in "[A-Z]", major in 0u16..1000, minor in 0u16..1000) {
            let a = ApiRev { family: family.as_bytes()[0], major, minor };
            let bytes = a.to_bytes().unwrap();
            prop_assert_eq!(ApiRev::decode(&bytes), Ok(a));
        }
    }
}
