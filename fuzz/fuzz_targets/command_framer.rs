//! Command framer and parser: no panics; every command comes out whole, ends in CR and respects the
//! bound; nothing but over-long commands is lost; a parsed command re-encodes to the same bytes when it
//! was written canonically.
#![no_main]

use emcal_ndi::{CommandForm, CommandFramer, encode_command, parse_command};
use libfuzzer_sys::fuzz_target;

const MAX: usize = 64;

fuzz_target!(|data: &[u8]| {
    let Some((&chunk, stream)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(chunk % 16) + 1;
    let mut f = CommandFramer::with_max_len(MAX);
    let mut out = Vec::new();
    let mut errors = 0usize;
    for piece in stream.chunks(chunk) {
        f.push(piece);
        while let Some(r) = f.next() {
            match r {
                Ok(cmd) => {
                    assert!(cmd.len() <= MAX);
                    assert_eq!(cmd.last(), Some(&b'\r'));
                    assert_eq!(cmd.iter().filter(|&&b| b == b'\r').count(), 1);
                    out.extend_from_slice(&cmd);
                    if let Ok(c) = parse_command(&cmd) {
                        let _ = c.check_crc();
                        let _ = c.comm_settings();
                        let _ = c.param_hex_u8(0..2);
                        // Canonical: upper-case name, and upper-case CRC digits (either case is accepted).
                        let crc_digits = &cmd[cmd.len().saturating_sub(5)..cmd.len() - 1];
                        let canonical_name = cmd.starts_with(c.name.as_bytes())
                            && !(matches!(c.form, CommandForm::Colon { .. })
                                && crc_digits.iter().any(u8::is_ascii_lowercase));
                        let again = match c.form {
                            CommandForm::Colon { crc_ok: true, .. } => {
                                Some(encode_command(&c.name, &c.params, true))
                            }
                            CommandForm::Space => Some(encode_command(&c.name, &c.params, false)),
                            _ => None,
                        };
                        if let (true, Some(again)) = (canonical_name, again) {
                            assert_eq!(again, cmd);
                        }
                    }
                }
                Err(_) => errors += 1,
            }
        }
    }
    // Without an over-long command, the framed commands are exactly the stream up to its last CR.
    if errors == 0 {
        let end = stream
            .iter()
            .rposition(|&b| b == b'\r')
            .map_or(0, |i| i + 1);
        assert_eq!(&out[..], &stream[..end]);
        assert_eq!(f.pending(), stream.len() - end);
    }
});
