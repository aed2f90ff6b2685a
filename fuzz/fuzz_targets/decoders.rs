//! Every decoder: no panics on any input, and a reply that decodes re-encodes to the same bytes when it
//! was written canonically (final CR present, upper-case CRC digits).
#![no_main]

use emcal_ndi::codec::Reply;
use emcal_ndi::codec::apirev::ApiRev;
use emcal_ndi::codec::beep::Beep;
use emcal_ndi::codec::bx::BxReply;
use emcal_ndi::codec::okay::{ErrorReply, Okay, Warning};
use emcal_ndi::codec::phinf::PhinfReply;
use emcal_ndi::codec::phsr::Phsr;
use emcal_ndi::codec::tx::TxReply;
use emcal_ndi::codec::ver::Ver;
use libfuzzer_sys::fuzz_target;

fn canonical_ascii(bytes: &[u8]) -> bool {
    bytes.len() >= 5
        && bytes.last() == Some(&b'\r')
        && !bytes[bytes.len() - 5..bytes.len() - 1]
            .iter()
            .any(u8::is_ascii_lowercase)
}

fn check<R: Reply>(bytes: &[u8], binary: bool) {
    if let Ok(r) = R::decode(bytes) {
        let again = r.to_bytes().expect("a decoded reply encodes");
        if binary || canonical_ascii(bytes) {
            assert_eq!(again, bytes);
        }
        assert!(R::decode(&again).is_ok());
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&which, bytes)) = data.split_first() else {
        return;
    };
    match which % 10 {
        0 => check::<Okay>(bytes, false),
        1 => check::<ErrorReply>(bytes, false),
        2 => check::<Warning>(bytes, false),
        3 => check::<Ver>(bytes, false),
        4 => check::<ApiRev>(bytes, false),
        5 => check::<Phsr>(bytes, false),
        6 => check::<Beep>(bytes, false),
        7 => check::<BxReply>(bytes, true),
        8 => check::<TxReply>(bytes, false),
        _ => {
            let Some((opt, bytes)) = bytes.split_first_chunk::<2>() else {
                return;
            };
            let options = u16::from_le_bytes(*opt);
            if let Ok(r) = PhinfReply::decode(bytes, options) {
                let again = r.to_bytes().expect("a decoded reply encodes");
                if canonical_ascii(bytes) {
                    assert_eq!(again, bytes);
                }
            }
        }
    }
    let _ = BxReply::decode_body(bytes);
});
