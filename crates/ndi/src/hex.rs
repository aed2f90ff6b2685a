//! Fixed-width hexadecimal fields, as the protocol writes them (upper case out, either case in).

/// Parse 1 to 8 hex digits (either case). `None` for any other byte or length.
pub(crate) fn parse_hex(digits: &[u8]) -> Option<u32> {
    if digits.is_empty() || digits.len() > 8 {
        return None;
    }
    let mut v: u32 = 0;
    for &d in digits {
        let n = char::from(d).to_digit(16)?;
        v = (v << 4) | n;
    }
    Some(v)
}

/// Parse upper-case-only hex digits (the form devices send, so that re-encoding gives the same bytes).
pub(crate) fn parse_hex_upper(digits: &[u8]) -> Option<u32> {
    if digits.iter().any(|d| d.is_ascii_lowercase()) {
        return None;
    }
    parse_hex(digits)
}

/// Write the low `out.len()` hex digits of `value`, upper case, most significant first.
pub(crate) fn write_hex(out: &mut [u8], value: u32) {
    const DIGITS: &[u8; 16] = b"0123456789ABCDEF";
    let mut v = value;
    for slot in out.iter_mut().rev() {
        *slot = DIGITS[(v & 0xF) as usize];
        v >>= 4;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_fields() {
        assert_eq!(parse_hex(b"0a"), Some(10));
        assert_eq!(parse_hex(b"FFFFFFFF"), Some(u32::MAX));
        assert_eq!(parse_hex(b"123456789"), None);
        assert_eq!(parse_hex(b""), None);
        assert_eq!(parse_hex(b"+1"), None);
        assert_eq!(parse_hex_upper(b"0a"), None);
        assert_eq!(parse_hex_upper(b"0A"), Some(10));
        let mut b = [0u8; 4];
        write_hex(&mut b, 0xE3A5);
        assert_eq!(&b, b"E3A5");
        let mut b = [0u8; 2];
        write_hex(&mut b, 0x1FF);
        assert_eq!(&b, b"FF");
    }
}
