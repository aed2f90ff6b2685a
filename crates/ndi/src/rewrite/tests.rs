use super::*;
use crate::codec::Reply;
use crate::codec::bx::tests::{bx_reply, guide_example_bytes};
use crate::codec::bx::{BxHandle, BxReply, HandleData};
use crate::codec::tx::tests::{OBSERVED, tx_reply};
use crate::codec::tx::{TxData, TxReply};
use proptest::prelude::*;

/// Run `input` through a fresh rewriter in chunks cut at `cuts`, then flush.
fn run<F>(format: RewriteFormat, input: &[u8], cuts: &[usize], mut corrector: F) -> (Vec<u8>, bool)
where
    F: FnMut(u8, f64, &mut [f64; 4], &mut [f64; 3]) -> bool,
{
    let mut rw = PoseRewriter::new();
    rw.start(format);
    let mut cuts: Vec<usize> = cuts.iter().map(|&c| c.min(input.len())).collect();
    cuts.sort_unstable();
    let mut out = Vec::new();
    let mut buf = [0u8; 512 + MAX_HELD];
    let mut last = 0;
    for c in cuts.into_iter().chain([input.len()]) {
        for piece in input[last..c].chunks(512) {
            let n = rw.push(piece, &mut buf, &mut corrector).unwrap();
            out.extend_from_slice(&buf[..n]);
        }
        last = c;
    }
    let complete = rw.is_complete();
    let n = rw.flush(&mut buf).unwrap();
    out.extend_from_slice(&buf[..n]);
    (out, complete)
}

fn identity(_: u8, _: f64, _: &mut [f64; 4], _: &mut [f64; 3]) -> bool {
    false
}

/// Adds (1, -2, 0.5) mm and flips the quaternion's sign convention-free part slightly.
fn shift(_: u8, _: f64, q: &mut [f64; 4], t: &mut [f64; 3]) -> bool {
    t[0] += 1.0;
    t[1] -= 2.0;
    t[2] += 0.5;
    q[1] += 0.01;
    true
}

#[test]
fn bx_correction_keeps_length_and_fixes_crc() {
    let input = guide_example_bytes();
    let mut seen = Vec::new();
    let (out, complete) = run(RewriteFormat::Bx, &input, &[3, 17, 40], |h, _, q, t| {
        seen.push((h, *q, *t));
        shift(h, 0.0, q, t)
    });
    assert!(complete);
    assert_eq!(out.len(), input.len());
    assert_eq!(&out[..6], &input[..6]);
    assert_eq!(seen.len(), 2);
    assert_eq!(seen[0].0, 0x01);
    assert_eq!(seen[1].0, 0x02);
    let before = BxReply::decode(&input).unwrap();
    let after = BxReply::decode(&out).unwrap(); // body CRC right
    for (b, a) in before.handles.iter().zip(&after.handles) {
        let (
            HandleData::Valid {
                q: qb,
                t: tb,
                rms: rb,
                port_status: pb,
                frame: fb,
            },
            HandleData::Valid {
                q: qa,
                t: ta,
                rms: ra,
                port_status: pa,
                frame: fa,
            },
        ) = (b.data, a.data)
        else {
            panic!("not valid");
        };
        assert_eq!(ta[0], (f64::from(tb[0]) + 1.0) as f32);
        assert_eq!(ta[1], (f64::from(tb[1]) - 2.0) as f32);
        assert_eq!(ta[2], (f64::from(tb[2]) + 0.5) as f32);
        assert_eq!(qa[1], (f64::from(qb[1]) + 0.01) as f32);
        assert_eq!((qa[0], qa[2], qa[3]), (qb[0], qb[2], qb[3]));
        assert_eq!((ra, pa, fa), (rb, pb, fb));
    }
    assert_eq!(after.system_status, before.system_status);
}

/// A reply whose body CRC turns out wrong goes out as the device sent it (nothing rewritten from
/// corrupted bytes), though the corrector saw its poses.
#[test]
fn bx_with_a_wrong_crc_goes_out_byte_exact() {
    let mut input = guide_example_bytes();
    let n = input.len();
    input[n - 2] ^= 0x5A;
    for cuts in [&[][..], &[7, 40, 93], &[n - 1]] {
        let mut calls = 0;
        let (out, complete) = run(RewriteFormat::Bx, &input, cuts, |h, _, q, t| {
            calls += 1;
            shift(h, 0.0, q, t)
        });
        assert!(complete);
        assert_eq!(calls, 2);
        assert_eq!(out, input);
    }
    // A byte flipped inside a pose (the body CRC then wrong): byte-exact too.
    let mut input = guide_example_bytes();
    input[20] ^= 0x01;
    let mut rw = PoseRewriter::new();
    rw.start(RewriteFormat::Bx);
    let mut out = [0u8; 256];
    let k = rw.push(&input, &mut out, &mut shift).unwrap();
    assert_eq!(&out[..k], &input[..]);
    assert!(rw.is_complete() && !rw.crc_ok() && !rw.changed());
}

/// The same for TX: a wrong CRC, or a character flipped inside a pose, reaches the client as sent.
#[test]
fn tx_with_a_wrong_crc_goes_out_byte_exact() {
    let good = OBSERVED.to_vec();
    let n = good.len();
    let mut bad_crc = good.clone();
    bad_crc[n - 2] = if bad_crc[n - 2] == b'0' { b'1' } else { b'0' };
    let mut bad_pose = good.clone();
    bad_pose[10] = if bad_pose[10] == b'3' { b'4' } else { b'3' };
    for input in [bad_crc, bad_pose] {
        for cuts in [&[][..], &[5, 30, n - 1]] {
            let (out, complete) = run(RewriteFormat::Tx, &input, cuts, shift);
            assert!(complete);
            assert_eq!(out, input);
        }
    }
    let (out, _) = run(RewriteFormat::Tx, &good, &[], shift);
    assert_ne!(out, good);
    assert!(crate::reply::ascii_crc_ok(&out));
}

#[test]
fn bx_is_held_whole_until_its_crc() {
    let input = guide_example_bytes();
    let len = input.len();
    let mut rw = PoseRewriter::new();
    rw.start(RewriteFormat::Bx);
    let mut out = [0u8; 256];
    let mut calls = 0;
    let mut c = |h: u8, _: f64, q: &mut [f64; 4], t: &mut [f64; 3]| {
        calls += 1;
        shift(h, 0.0, q, t)
    };
    // Header, count, handle, status and the first pose: nothing goes out, all is held.
    let n = rw.push(&input[..40], &mut out, &mut c).unwrap();
    assert_eq!((n, rw.held()), (0, 40));
    let n = rw.push(&input[40..len - 1], &mut out, &mut c).unwrap();
    assert_eq!((n, rw.held()), (0, len - 1));
    assert!(!rw.is_complete());
    // The last CRC byte releases the whole (rewritten) reply, CRC right.
    let n = rw.push(&input[len - 1..], &mut out, &mut c).unwrap();
    assert_eq!((n, rw.held()), (len, 0));
    assert!(rw.is_complete() && rw.crc_ok() && rw.changed());
    assert!(BxReply::decode(&out[..n]).is_ok());
    assert_ne!(&out[..n], &input[..]);
    assert_eq!(calls, 2);
    // A reply cut short: flush lets the held bytes out as they came; what follows passes through.
    rw.start(RewriteFormat::Bx);
    assert_eq!(rw.push(&input[..50], &mut out, &mut shift).unwrap(), 0);
    let n = rw.flush(&mut out).unwrap();
    assert_eq!(&out[..n], &input[..50]);
    let n = rw.push(&input[50..], &mut out, &mut shift).unwrap();
    assert_eq!(&out[..n], &input[50..]);
    // Held bytes of an unfinished reply go out first, unchanged, after the next start.
    rw.start(RewriteFormat::Bx);
    assert_eq!(rw.push(&input[..30], &mut out, &mut shift).unwrap(), 0);
    rw.start(RewriteFormat::Bx);
    assert_eq!(rw.held(), 30);
    let n = rw.push(&input, &mut out, &mut shift).unwrap();
    assert_eq!(n, 30 + len);
    assert_eq!(&out[..30], &input[..30]);
    assert!(BxReply::decode(&out[30..n]).is_ok());
    // `discard` drops them.
    rw.start(RewriteFormat::Bx);
    assert_eq!(rw.push(&input[..30], &mut out, &mut shift).unwrap(), 0);
    rw.discard();
    assert_eq!(rw.held(), 0);
    assert_eq!(rw.flush(&mut out).unwrap(), 0);
}

#[test]
fn invalid_replies_pass_through_untouched() {
    let good = guide_example_bytes();
    let mut bad_header = good.clone();
    bad_header[4] ^= 1;
    let mut bad_len = good.clone();
    bad_len[2] = 2; // length 2 with a matching header CRC below
    let c = crc16(&bad_len[..4]).to_le_bytes();
    bad_len[4..6].copy_from_slice(&c);
    let inputs: [&[u8]; 4] = [&bad_header, &bad_len, b"ERROR0C4E42\r", b"RESETBE6F\r"];
    for input in inputs {
        for format in [
            RewriteFormat::Bx,
            RewriteFormat::Tx,
            RewriteFormat::Passthrough,
        ] {
            let mut calls = 0;
            let (out, _) = run(format, input, &[1, 5], |h, _, q, t| {
                calls += 1;
                shift(h, 0.0, q, t)
            });
            assert_eq!(out, input, "{format:?}");
            assert_eq!(calls, 0);
        }
    }
    // Missing and disabled handles are never handed to the corrector.
    let r = BxReply {
        handles: vec![
            BxHandle {
                handle: 0x0A,
                data: HandleData::Missing {
                    port_status: 0x31,
                    frame: 1,
                },
            },
            BxHandle {
                handle: 0x0B,
                data: HandleData::Disabled,
            },
        ],
        system_status: 0,
    };
    let input = r.to_bytes().unwrap();
    let (out, complete) = run(RewriteFormat::Bx, &input, &[], |_, _, _, _| {
        panic!("called")
    });
    assert_eq!(out, input);
    assert!(complete);
}

#[test]
fn tx_correction_reencodes_fixed_width_and_fixes_crc() {
    let (out, complete) = run(RewriteFormat::Tx, OBSERVED, &[10, 30, 60], shift);
    assert!(complete);
    assert_eq!(out.len(), OBSERVED.len());
    let r = TxReply::decode(&out).unwrap(); // CRC right
    let TxData::Valid {
        q,
        t,
        err,
        port_status,
        frame,
    } = r.handles[0].data
    else {
        panic!()
    };
    assert_eq!(t, [11.5, -22.25, -149.5]);
    // (1, 0.01, 0, 0) renormalised is (0.9999500, 0.0099995, 0, 0): ×10⁴ rounds to 10000 and 100.
    assert_eq!(q, [1.0, 0.01, 0.0, 0.0]);
    assert_eq!((err, port_status, frame), (0.123, 0x31, 0x1235));
    assert_eq!(
        r.handles[1].data,
        TxData::Missing {
            port_status: 0x31,
            frame: 0x1235
        }
    );
    // A wrong TX CRC stays exactly as wrong.
    let mut bad = OBSERVED.to_vec();
    let n = bad.len();
    bad[n - 2] = b'F'; // B74E -> B74F
    let (out, _) = run(RewriteFormat::Tx, &bad, &[], shift);
    let text = &out[..n - 5];
    let carried =
        u16::from_str_radix(std::str::from_utf8(&out[n - 5..n - 1]).unwrap(), 16).unwrap();
    assert_eq!(carried ^ crc16(text), 0x0001);
}

#[test]
fn tx_is_held_whole_until_its_cr() {
    let mut rw = PoseRewriter::new();
    rw.start(RewriteFormat::Tx);
    let mut out = [0u8; 256];
    let n = OBSERVED.len();
    assert_eq!(
        rw.push(&OBSERVED[..n - 1], &mut out, &mut identity)
            .unwrap(),
        0
    );
    assert_eq!(rw.held(), n - 1);
    // The CR releases it; the output room must cover the held bytes.
    assert!(
        rw.push(&OBSERVED[n - 1..], &mut [0u8; 10], &mut identity)
            .is_err()
    );
    let k = rw
        .push(&OBSERVED[n - 1..], &mut out, &mut identity)
        .unwrap();
    assert_eq!(&out[..k], OBSERVED);
    assert!(rw.is_complete() && rw.crc_ok());
}

/// A reply longer than the hold passes through as it came, from the byte that does not fit.
#[test]
fn a_reply_longer_than_the_hold_passes_through() {
    let mut rw = PoseRewriter::new();
    rw.start(RewriteFormat::Tx);
    let mut out = vec![0u8; 2 * MAX_HELD];
    let junk = vec![b'A'; MAX_HELD + 10];
    let n = rw.push(&junk, &mut out, &mut shift).unwrap();
    assert_eq!(n, junk.len());
    assert_eq!(&out[..n], &junk[..]);
    assert_eq!(rw.held(), 0);
}

fn mutate(mut bytes: Vec<u8>, edits: &[(usize, u8)]) -> Vec<u8> {
    if !bytes.is_empty() {
        for &(i, v) in edits {
            let n = bytes.len();
            bytes[i % n] = v;
        }
    }
    bytes
}

proptest! {
    #[test]
    fn identity_is_byte_exact_bx(
        r in bx_reply(),
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..3),
        cuts in proptest::collection::vec(0usize..400, 0..6),
        extra in proptest::collection::vec(any::<u8>(), 0..8),
    ) {
        let mut input = mutate(r.to_bytes().unwrap(), &edits);
        input.extend_from_slice(&extra);
        for format in [RewriteFormat::Bx, RewriteFormat::Tx] {
            let (out, _) = run(format, &input, &cuts, identity);
            prop_assert_eq!(&out, &input);
        }
    }

    #[test]
    fn identity_is_byte_exact_tx(
        r in tx_reply(),
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..3),
        cuts in proptest::collection::vec(0usize..400, 0..6),
    ) {
        let input = mutate(r.to_bytes().unwrap(), &edits);
        for format in [RewriteFormat::Tx, RewriteFormat::Bx] {
            let (out, _) = run(format, &input, &cuts, identity);
            prop_assert_eq!(&out, &input);
        }
    }

    #[test]
    fn identity_is_byte_exact_random(
        input in proptest::collection::vec(any::<u8>(), 0..300),
        cuts in proptest::collection::vec(0usize..300, 0..6),
    ) {
        for format in [RewriteFormat::Bx, RewriteFormat::Tx, RewriteFormat::Passthrough] {
            let (out, _) = run(format, &input, &cuts, identity);
            prop_assert_eq!(&out, &input);
            // Any corrector: same length, no panic.
            let (out, _) = run(format, &input, &cuts, shift);
            prop_assert_eq!(out.len(), input.len());
        }
    }

    /// A rewritten valid reply is a valid reply with the corrected poses; chunking does not matter.
    #[test]
    fn correction_is_valid_and_chunk_independent(
        r in bx_reply(),
        t in tx_reply(),
        cuts in proptest::collection::vec(0usize..400, 0..6),
    ) {
        let input = r.to_bytes().unwrap();
        let (whole, done) = run(RewriteFormat::Bx, &input, &[], shift);
        let (chunked, _) = run(RewriteFormat::Bx, &input, &cuts, shift);
        prop_assert!(done);
        prop_assert_eq!(&whole, &chunked);
        prop_assert!(BxReply::decode(&whole).is_ok());
        let input = t.to_bytes().unwrap();
        let (whole, done) = run(RewriteFormat::Tx, &input, &[], shift);
        let (chunked, _) = run(RewriteFormat::Tx, &input, &cuts, shift);
        prop_assert!(done);
        prop_assert_eq!(&whole, &chunked);
        let back = TxReply::decode(&whole).unwrap();
        prop_assert_eq!(back.handles.len(), t.handles.len());
    }
}

/// Found by the `rewriter` fuzz target: a TX reply cut inside a pose came out of `flush` with the
/// delay-line bytes after the held pose bytes.
#[test]
fn regression_flush_keeps_order_of_delay_line_and_held_pose() {
    for cut in 1..OBSERVED.len() {
        let (out, _) = run(RewriteFormat::Tx, &OBSERVED[..cut], &[cut / 2], shift);
        if cut < 4 + POSE_TEXT_LEN {
            assert_eq!(out, &OBSERVED[..cut], "cut {cut}");
        }
        let (out, _) = run(RewriteFormat::Tx, &OBSERVED[..cut], &[cut / 3], identity);
        assert_eq!(out, &OBSERVED[..cut], "cut {cut}");
    }
}

/// [`run`] with status flags set, in one chunk.
fn run_flagged<F>(format: RewriteFormat, input: &[u8], bits: u32, mut corrector: F) -> Vec<u8>
where
    F: FnMut(u8, f64, &mut [f64; 4], &mut [f64; 3]) -> bool,
{
    let mut rw = PoseRewriter::new();
    rw.set_status_flags(bits);
    rw.start(format);
    let mut buf = [0u8; 512 + MAX_HELD];
    let n = rw.push(input, &mut buf, &mut corrector).unwrap();
    assert!(rw.is_complete());
    buf[..n].to_vec()
}

#[test]
fn status_flags_mark_only_changed_tools_and_keep_the_crc_right() {
    // BX: handle 01 corrected, 02 passed: only 01's port status takes 0x80.
    let input = guide_example_bytes();
    let only_first =
        |h: u8, _: f64, q: &mut [f64; 4], t: &mut [f64; 3]| h == 0x01 && shift(h, 0.0, q, t);
    let plain = run(RewriteFormat::Bx, &input, &[], only_first).0;
    let flagged = run_flagged(RewriteFormat::Bx, &input, 0x80, only_first);
    let before = BxReply::decode(&plain).unwrap();
    let after = BxReply::decode(&flagged).unwrap(); // CRC right
    let status = |r: &BxReply, i: usize| match r.handles[i].data {
        HandleData::Valid { port_status, .. } | HandleData::Missing { port_status, .. } => {
            port_status
        }
        HandleData::Disabled => 0,
    };
    assert_eq!(status(&after, 0), status(&before, 0) | 0x80);
    assert_eq!(status(&after, 1), status(&before, 1));
    let differ: Vec<usize> = (0..plain.len() - 2)
        .filter(|&i| plain[i] != flagged[i])
        .collect();
    assert!(
        differ.len() <= 1,
        "only the status byte changes: {differ:?}"
    );
    // TX: the valid tool's status 31 -> B1; the missing one keeps 31.
    let flagged = run_flagged(RewriteFormat::Tx, OBSERVED, 0x80, shift);
    let plain = run(RewriteFormat::Tx, OBSERVED, &[], shift).0;
    let r = TxReply::decode(&flagged).unwrap(); // CRC right
    assert!(matches!(
        r.handles[0].data,
        TxData::Valid {
            port_status: 0xB1,
            ..
        }
    ));
    assert!(matches!(
        r.handles[1].data,
        TxData::Missing {
            port_status: 0x31,
            ..
        }
    ));
    let differ = (0..plain.len() - 5)
        .filter(|&i| plain[i] != flagged[i])
        .count();
    assert_eq!(differ, 1);
    // No change, no flag: a tool the callback leaves alone keeps its bytes.
    assert_eq!(
        run_flagged(RewriteFormat::Tx, OBSERVED, 0x80, identity),
        OBSERVED
    );
}

/// The valid tools' (handle, indicator) of a decoded reply, in order.
fn valid_indicators_bx(r: &BxReply) -> Vec<(u8, f64)> {
    r.handles
        .iter()
        .filter_map(|h| match h.data {
            HandleData::Valid { rms, .. } => Some((h.handle, f64::from(rms))),
            _ => None,
        })
        .collect()
}

fn valid_indicators_tx(r: &TxReply) -> Vec<(u8, f64)> {
    r.handles
        .iter()
        .filter_map(|h| match h.data {
            TxData::Valid { err, .. } => Some((h.handle, err)),
            _ => None,
        })
        .collect()
}

proptest! {
    /// The callback is given each valid tool's indicator value exactly as the codecs decode it
    /// (a 5DOF sensor reports 0), whatever the chunking.
    #[test]
    fn the_callback_sees_the_decoded_indicator(
        bx in bx_reply(),
        tx in tx_reply(),
        cut in 0usize..400,
    ) {
        for (format, bytes, want) in [
            (RewriteFormat::Bx, bx.to_bytes().unwrap(), valid_indicators_bx(&bx)),
            (RewriteFormat::Tx, tx.to_bytes().unwrap(), valid_indicators_tx(&tx)),
        ] {
            let mut seen = Vec::new();
            let (out, _) = run(format, &bytes, &[cut], |h, ind, _, _| {
                seen.push((h, ind));
                false
            });
            prop_assert_eq!(out, bytes);
            // Bits, so that a NaN indicator compares equal to itself.
            let bits = |v: &[(u8, f64)]| v.iter().map(|&(h, x)| (h, x.to_bits())).collect::<Vec<_>>();
            prop_assert_eq!(bits(&seen), bits(&want));
        }
    }
}

/// A TX pose whose position alone the callback changes keeps its quaternion characters as they
/// came, even when the 4-decimal quaternion is not of unit norm (the writer would renormalise it).
#[test]
fn tx_position_only_correction_keeps_the_quaternion_text() {
    let input: &[u8] =
        b"010A+05000+05000+05000+05003+001050-002025-015000+012300000003100001235\n0000";
    // Then the CRC of everything before it, as four hex digits, and CR.
    let mut body = input.to_vec();
    body.extend_from_slice(format!("{:04X}\r", crate::crc::crc16(input)).as_bytes());
    TxReply::decode(&body).expect("a valid reply");
    let (out, complete) = run(RewriteFormat::Tx, &body, &[7], |_, _, _, t| {
        t[0] += 1.0;
        true
    });
    assert!(complete);
    let r = TxReply::decode(&out).expect("CRC right");
    let TxData::Valid { t, .. } = r.handles[0].data else {
        panic!("{r:?}")
    };
    assert_eq!(t[0], 11.5);
    assert_eq!(&out[4..28], &body[4..28], "the quaternion text as it came");
}

/// Runs `input` through a fresh rewriter (status flags `bits`) in one push, or one byte per push
/// (`bytewise`: a BX body's fields are then parsed as their last byte arrives, the reference the
/// whole-reply push must equal), then flushes; the bytes out and what the rewriter said of the
/// reply.
fn run_pushes<F>(
    format: RewriteFormat,
    input: &[u8],
    bits: u32,
    bytewise: bool,
    mut corrector: F,
) -> (Vec<u8>, [bool; 3])
where
    F: FnMut(u8, f64, &mut [f64; 4], &mut [f64; 3]) -> bool,
{
    let mut rw = PoseRewriter::new();
    rw.set_status_flags(bits);
    rw.start(format);
    let mut out = Vec::new();
    let mut buf = vec![0u8; input.len() + MAX_HELD];
    let pieces: Vec<&[u8]> = if bytewise {
        input.chunks(1).collect()
    } else {
        vec![input]
    };
    for piece in pieces {
        let n = rw.push(piece, &mut buf, &mut corrector).unwrap();
        out.extend_from_slice(&buf[..n]);
    }
    let said = [rw.is_complete(), rw.crc_ok(), rw.changed()];
    let n = rw.flush(&mut buf).unwrap();
    out.extend_from_slice(&buf[..n]);
    (out, said)
}

proptest! {
    /// A BX reply held in one push gives the same bytes, the same callback calls and the same
    /// verdict as one byte per push, for valid,
    /// corrupted, truncated and over-long replies, with and without status flags.
    #[test]
    fn runs_equal_the_bytewise_path(
        r in bx_reply(),
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..3),
        cut in any::<usize>(),
        extra in proptest::collection::vec(any::<u8>(), 0..8),
        bits in prop_oneof![Just(0u32), Just(0x80u32), any::<u32>()],
    ) {
        let whole = r.to_bytes().unwrap();
        let mut input = mutate(whole.clone(), &edits);
        input.truncate(1 + cut % input.len().max(1));
        input.extend_from_slice(&extra);
        for bytes in [&whole, &input] {
            let mut calls = [Vec::new(), Vec::new()];
            let mut outs = Vec::new();
            for (bytewise, seen) in [false, true].into_iter().zip(calls.iter_mut()) {
                let fix = |h: u8, ind: f64, q: &mut [f64; 4], t: &mut [f64; 3]| {
                    seen.push((h, ind.to_bits(), q.map(f64::to_bits), t.map(f64::to_bits)));
                    shift(h, ind, q, t)
                };
                outs.push(run_pushes(RewriteFormat::Bx, bytes, bits, bytewise, fix));
            }
            prop_assert_eq!(&outs[0], &outs[1]);
            prop_assert_eq!(&calls[0], &calls[1]);
        }
    }
}

/// Records what the rewriter hands a [`ToolVisitor`]: the BX handles in order and how many
/// poses it was asked to correct (shifting them when `shift` is set).
#[derive(Default)]
struct Seen {
    handles: Vec<BxHandle>,
    corrected: usize,
    shift: bool,
}

impl ToolVisitor for Seen {
    fn correct(&mut self, h: u8, ind: f64, q: &mut [f64; 4], t: &mut [f64; 3]) -> bool {
        self.corrected += 1;
        self.shift && shift(h, ind, q, t)
    }
    fn bx_handle(&mut self, handle: &BxHandle) {
        self.handles.push(*handle);
    }
}

/// The handles' wire bytes (NaN poses compare by their bits).
fn handle_bytes(handles: &[BxHandle]) -> Vec<u8> {
    let mut out = Vec::new();
    let r = BxReply {
        handles: handles.to_vec(),
        system_status: 0,
    };
    r.encode_body(&mut out).unwrap();
    out
}

proptest! {
    /// The rewriter's parse is the BX decoder of the proxy's log: holding (with or without a
    /// correction) or observing, cut anywhere, it hands over the handles `visit_body` decodes
    /// from the same body (the poses as they came) and says the body decoded exactly when
    /// `visit_body` does, for valid replies and for bodies edited anywhere (their CRC refitted).
    /// Observing, the bytes go out as they come and nothing is corrected.
    #[test]
    fn the_handles_seen_are_the_decoders(
        r in bx_reply(),
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..3),
        cuts in proptest::collection::vec(0usize..400, 0..6),
    ) {
        let mut input = r.to_bytes().unwrap();
        let n = input.len() - HEADER_LEN - 2;
        for &(i, v) in &edits {
            input[HEADER_LEN + i % n] = v;
        }
        let crc = crc16(&input[HEADER_LEN..HEADER_LEN + n]).to_le_bytes();
        input[HEADER_LEN + n..].copy_from_slice(&crc);
        let mut decoded = Vec::new();
        let ok = crate::codec::bx::visit_body(&input[HEADER_LEN..HEADER_LEN + n], |h| {
            decoded.push(h);
        })
        .is_ok();
        let mut cuts: Vec<usize> = cuts.iter().map(|&c| c.min(input.len())).collect();
        cuts.sort_unstable();
        for (observe, shifting) in [(false, false), (false, true), (true, true)] {
            let mut rw = PoseRewriter::new();
            if observe {
                rw.observe(RewriteFormat::Bx);
            } else {
                rw.start(RewriteFormat::Bx);
            }
            let mut seen = Seen { shift: shifting, ..Seen::default() };
            let mut out = Vec::new();
            let mut buf = vec![0u8; input.len() + MAX_HELD];
            let mut last = 0;
            for c in cuts.iter().copied().chain([input.len()]) {
                let k = rw.push(&input[last..c], &mut buf, &mut seen).unwrap();
                prop_assert!(!observe || k == c - last, "observing holds nothing");
                out.extend_from_slice(&buf[..k]);
                last = c;
            }
            prop_assert!(rw.is_complete() && rw.crc_ok());
            prop_assert_eq!(rw.bx_decoded(), ok);
            if ok {
                prop_assert_eq!(handle_bytes(&seen.handles), handle_bytes(&decoded));
            }
            if observe {
                prop_assert_eq!(&out, &input);
                prop_assert_eq!(seen.corrected, 0);
            }
        }
    }
}
