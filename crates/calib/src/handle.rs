//! Port handles as the device prints them: two upper-case hex digits.

use std::fmt;

/// Formats a handle as the device reports it: two upper-case hex digits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Handle(pub u8);

impl fmt::Display for Handle {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:02X}", self.0)
    }
}

/// Parses a port handle: hex digits as the device prints them (`0A`, `a`, optional `0x`). The
/// error is a sentence for a command-line parser.
pub fn parse_handle(s: &str) -> Result<u8, String> {
    let digits = s
        .strip_prefix("0x")
        .or_else(|| s.strip_prefix("0X"))
        .unwrap_or(s);
    if digits.is_empty() || digits.len() > 2 {
        return Err(format!(
            "`{s}` is not a port handle (one or two hex digits, e.g. 0A)"
        ));
    }
    u8::from_str_radix(digits, 16)
        .map_err(|_| format!("`{s}` is not a port handle (one or two hex digits, e.g. 0A)"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn handles_parse_as_hex() {
        assert_eq!(parse_handle("0A"), Ok(10));
        assert_eq!(parse_handle("0x1f"), Ok(31));
        assert_eq!(parse_handle("a"), Ok(10));
        assert!(parse_handle("").is_err());
        assert!(parse_handle("100").is_err());
        assert!(parse_handle("zz").is_err());
        assert_eq!(Handle(10).to_string(), "0A");
    }
}
