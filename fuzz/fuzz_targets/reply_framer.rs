//! Reply framer: no panics, and every input byte is accounted for by exactly one Complete or
//! Unframed event, in order, whatever the chunking and the expectations set in between.
#![no_main]

use emcal_ndi::{
    FramerOptions, ReplyEvent, ReplyExpectation, ReplyFramer, ReplyKind, ascii_crc_ok, crc16,
};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut f = ReplyFramer::with_options(
        FramerOptions::default()
            .with_max_ascii_len(128)
            .with_max_binary_body(512),
    );
    let mut input = Vec::new();
    let mut output = Vec::new();
    let mut rest = data;
    // Each step: one control byte (low 2 bits: expect ascii / expect binary / cancel / nothing;
    // the rest: chunk length), then that many bytes.
    while let Some((&ctl, tail)) = rest.split_first() {
        match ctl & 3 {
            0 => f.expect(ReplyExpectation::Ascii),
            1 => f.expect(ReplyExpectation::Binary),
            2 => f.cancel(),
            _ => {}
        }
        let n = usize::from(ctl >> 2).min(tail.len());
        let (chunk, tail) = tail.split_at(n);
        rest = tail;
        input.extend_from_slice(chunk);
        f.push(chunk);
        loop {
            match f.next_event() {
                ReplyEvent::NeedMore => break,
                ReplyEvent::Invalid(_) => {}
                ReplyEvent::Unframed(n) => {
                    assert!(n > 0);
                    assert_eq!(f.frame().len(), n);
                    output.extend_from_slice(f.frame());
                }
                ReplyEvent::Complete { kind, len, crc_ok } => {
                    let frame = f.frame();
                    assert_eq!(frame.len(), len);
                    match kind {
                        ReplyKind::Reset => assert_eq!(frame, b"RESETBE6F\r"),
                        ReplyKind::Ascii => {
                            assert_eq!(frame.last(), Some(&b'\r'));
                            assert_eq!(crc_ok, ascii_crc_ok(frame));
                        }
                        ReplyKind::Binary => {
                            assert_eq!(&frame[..2], &[0xC4, 0xA5]);
                            assert_eq!(
                                usize::from(u16::from_le_bytes([frame[2], frame[3]])) + 8,
                                len
                            );
                            assert_eq!(crc16(&frame[..6]), 0);
                            let body_crc = u16::from_le_bytes([frame[len - 2], frame[len - 1]]);
                            assert_eq!(crc_ok, crc16(&frame[6..len - 2]) == body_crc);
                        }
                    }
                    output.extend_from_slice(frame);
                }
            }
        }
    }
    assert_eq!(output.len() + f.pending(), input.len());
    assert_eq!(&input[..output.len()], &output[..]);
});
