//! A bounds check of an MCAP record's length prefixes before the `mcap` crate parses it.
//!
//! `mcap::parse_record` reads strings, maps and byte arrays with their declared lengths and
//! reserves that much memory before it reads: a 30-byte metadata record declaring a 4 GiB string
//! asked for 4 GiB (found by the `mcap_reader` fuzz target, `fuzz/seeds/mcap_reader/oom-*`). This
//! walks the fixed layout of every record kind of the MCAP specification and refuses a record
//! whose strings, maps or byte arrays claim more bytes than the record holds, so no allocation
//! exceeds the record's own size (itself bounded by the reader's record limit). Record kinds
//! without length prefixes (message, footer, summary offset, data end) and unknown opcodes pass.

/// Walks a record body field by field.
struct Fields<'a> {
    rest: &'a [u8],
}

impl<'a> Fields<'a> {
    fn skip(&mut self, n: u64, what: &str) -> Result<(), String> {
        let len = self.rest.len() as u64;
        if n > len {
            return Err(format!(
                "{what} claims {n} bytes, {len} remain in the record"
            ));
        }
        // n ≤ len ≤ usize::MAX here.
        self.rest = &self.rest[n as usize..];
        Ok(())
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        let head = self.rest;
        self.skip(n as u64, what)?;
        Ok(&head[..n])
    }

    fn u32(&mut self, what: &str) -> Result<u64, String> {
        let b = self.take(4, what)?;
        Ok(u64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])))
    }

    fn u64(&mut self, what: &str) -> Result<u64, String> {
        let b = self.take(8, what)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    /// A `u32`-length-prefixed string or byte array.
    fn prefixed32(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.u32(what)?;
        let head = self.rest;
        self.skip(n, what)?;
        Ok(&head[..n as usize])
    }

    /// A `u64`-length-prefixed byte array.
    fn prefixed64(&mut self, what: &str) -> Result<(), String> {
        let n = self.u64(what)?;
        self.skip(n, what)
    }

    /// A `Map<String, String>`: its byte length, then strings that stay inside it.
    fn string_map(&mut self, what: &str) -> Result<(), String> {
        let mut inner = Fields {
            rest: self.prefixed32(what)?,
        };
        while !inner.rest.is_empty() {
            inner.prefixed32(what)?;
            inner.prefixed32(what)?;
        }
        Ok(())
    }
}

/// `Ok` if every length prefix of the record `opcode` fits in `body`; else what overflows.
pub(crate) fn check_lengths(opcode: u8, body: &[u8]) -> Result<(), String> {
    let mut f = Fields { rest: body };
    match opcode {
        // Header: profile, library.
        0x01 => {
            f.prefixed32("header profile")?;
            f.prefixed32("header library")?;
        }
        // Schema: id, name, encoding, data.
        0x03 => {
            f.skip(2, "schema id")?;
            f.prefixed32("schema name")?;
            f.prefixed32("schema encoding")?;
            f.prefixed32("schema data")?;
        }
        // Channel: id, schema id, topic, message encoding, metadata.
        0x04 => {
            f.skip(4, "channel ids")?;
            f.prefixed32("channel topic")?;
            f.prefixed32("channel message encoding")?;
            f.string_map("channel metadata")?;
        }
        // Chunk: start, end, uncompressed size, crc, compression, records.
        0x06 => {
            f.skip(28, "chunk header")?;
            f.prefixed32("chunk compression")?;
            f.prefixed64("chunk records")?;
        }
        // Message index: channel id, (time, offset) array.
        0x07 => {
            f.skip(2, "message index channel")?;
            f.prefixed32("message index records")?;
        }
        // Chunk index: four u64, offsets map, index length, compression, two sizes.
        0x08 => {
            f.skip(32, "chunk index header")?;
            f.prefixed32("chunk index message index offsets")?;
            f.skip(8, "chunk index message index length")?;
            f.prefixed32("chunk index compression")?;
        }
        // Attachment: two times, name, media type, data, crc.
        0x09 => {
            f.skip(16, "attachment times")?;
            f.prefixed32("attachment name")?;
            f.prefixed32("attachment media type")?;
            f.prefixed64("attachment data")?;
        }
        // Attachment index: offset, length, two times, data size, name, media type.
        0x0A => {
            f.skip(40, "attachment index header")?;
            f.prefixed32("attachment index name")?;
            f.prefixed32("attachment index media type")?;
        }
        // Statistics: counts and times, then the per-channel message counts map.
        0x0B => {
            f.skip(42, "statistics counts")?;
            f.prefixed32("statistics channel message counts")?;
        }
        // Metadata: name, map.
        0x0C => {
            f.prefixed32("metadata name")?;
            f.string_map("metadata")?;
        }
        // Metadata index: offset, length, name.
        0x0D => {
            f.skip(16, "metadata index header")?;
            f.prefixed32("metadata index name")?;
        }
        _ => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn string(s: &[u8]) -> Vec<u8> {
        let mut v = (s.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(s);
        v
    }

    fn metadata(name: &[u8], pairs: &[(&[u8], &[u8])]) -> Vec<u8> {
        let mut map = Vec::new();
        for (k, v) in pairs {
            map.extend(string(k));
            map.extend(string(v));
        }
        let mut body = string(name);
        body.extend(string(&map));
        body
    }

    #[test]
    fn well_formed_records_pass() {
        let body = metadata(
            b"emcal.session",
            &[(b"phase", b"calibration"), (b"seed", b"3")],
        );
        assert_eq!(check_lengths(0x0C, &body), Ok(()));
        let mut header = string(b"emcal-log/0.1.0");
        header.extend(string(b"emcal"));
        assert_eq!(check_lengths(0x01, &header), Ok(()));
        // Kinds without length prefixes and unknown opcodes are not examined.
        assert_eq!(check_lengths(0x05, &[1, 2, 3]), Ok(()));
        assert_eq!(check_lengths(0x80, &[]), Ok(()));
    }

    #[test]
    fn a_length_beyond_the_record_is_refused_naming_the_field() {
        // The fuzz finding: a metadata value declaring 0xFFFF_FFF2 bytes.
        let mut body = metadata(b"emcal.session", &[(b"em_handles", b"0A")]);
        let at = body.len() - 2 - 4;
        body[at..at + 4].copy_from_slice(&0xFFFF_FFF2u32.to_le_bytes());
        let err = check_lengths(0x0C, &body).unwrap_err();
        assert!(err.contains("metadata claims 4294967282 bytes"), "{err}");
        // Cut anywhere, every record kind with prefixes is refused rather than over-read.
        for op in [
            0x01u8, 0x03, 0x04, 0x06, 0x07, 0x08, 0x09, 0x0A, 0x0B, 0x0C, 0x0D,
        ] {
            assert!(check_lengths(op, &[0xFF; 3]).is_err(), "opcode {op:#04x}");
        }
        let ok = metadata(b"m", &[(b"k", b"v")]);
        for cut in 0..ok.len() {
            assert!(check_lengths(0x0C, &ok[..cut]).is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn the_fuzz_finding_is_a_clear_error_from_the_reader() {
        // fuzz/seeds/mcap_reader/oom-metadata-string-4gib: selector byte, then the file.
        let input = include_bytes!("../../../fuzz/seeds/mcap_reader/oom-metadata-string-4gib");
        let reader = crate::reader::LogReader::new(&input[1..], Default::default());
        let errors: Vec<_> = reader.filter_map(|r| r.err()).collect();
        assert!(
            matches!(
                errors.as_slice(),
                [crate::Error::BadRecord { opcode: 0x0C, .. }]
            ),
            "{errors:?}"
        );
    }
}
