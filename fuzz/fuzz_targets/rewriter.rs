//! Pose rewriter: no panics; the identity corrector reproduces the input byte for byte for any input
//! and chunking; any corrector keeps the length; a valid BX/TX reply stays a valid reply with the same
//! handles when rewritten (a TX reply: when it ends in its CR).
#![no_main]

use emcal_ndi::codec::Reply;
use emcal_ndi::codec::bx::BxReply;
use emcal_ndi::codec::tx::TxReply;
use emcal_ndi::rewrite::MAX_HELD;
use emcal_ndi::{PoseRewriter, RewriteFormat};
use libfuzzer_sys::fuzz_target;

fn run<F>(format: RewriteFormat, input: &[u8], chunk: usize, mut corrector: F) -> Vec<u8>
where
    F: FnMut(u8, f64, &mut [f64; 4], &mut [f64; 3]) -> bool,
{
    let mut rw = PoseRewriter::new();
    rw.start(format);
    let mut out = Vec::new();
    let mut buf = [0u8; 64 + MAX_HELD];
    for piece in input.chunks(chunk) {
        let n = rw
            .push(piece, &mut buf, &mut corrector)
            .expect("room for the chunk");
        out.extend_from_slice(&buf[..n]);
    }
    let n = rw.flush(&mut buf).expect("room for held bytes");
    out.extend_from_slice(&buf[..n]);
    out
}

fuzz_target!(|data: &[u8]| {
    let Some((&ctl, input)) = data.split_first() else {
        return;
    };
    let format = match ctl & 3 {
        0 | 3 => RewriteFormat::Bx,
        1 => RewriteFormat::Tx,
        _ => RewriteFormat::Passthrough,
    };
    let chunk = usize::from(ctl >> 2) + 1;
    assert_eq!(run(format, input, chunk, |_, _, _, _| false), input);
    let shifted = run(format, input, chunk, |_, _, q, t| {
        t[0] += 1.25;
        t[2] -= 1e6;
        q[0] = -q[0];
        true
    });
    assert_eq!(shifted.len(), input.len());
    if format == RewriteFormat::Bx
        && let Ok(before) = BxReply::decode(input)
    {
        let after = BxReply::decode(&shifted).expect("rewritten BX stays valid");
        assert_eq!(after.handles.len(), before.handles.len());
    }
    // A TX reply ends at its CR (the decoder also accepts one without, the rewriter cannot know).
    if format == RewriteFormat::Tx
        && input.last() == Some(&b'\r')
        && let Ok(before) = TxReply::decode(input)
    {
        let after = TxReply::decode(&shifted).expect("rewritten TX stays valid");
        assert_eq!(after.handles.len(), before.handles.len());
    }
});
