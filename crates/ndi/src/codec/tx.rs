//! `TX` text replies (ndi-protocol.md §4.2), reply options 0x0001 and 0x0801.
//!
//! ```text
//! <nn 2 hex> then per handle: <hh 2 hex> and one of
//!   q0 qx qy qz (sign + 5 digits, ×10⁴) tx ty tz (sign + 6 digits, ×100 mm) err (sign + 5 digits, ×10⁴)
//!   port status (8 hex) frame (8 hex)
//!   MISSING port status (8 hex) frame (8 hex)
//!   DISABLED
//!   UNOCCUPIED
//! and <LF>; then system status (4 hex), CRC (4 hex), CR.
//! ```
//! Values are kept as `f64` on the TX grid; [`quantize_pose`] maps any pose onto it the way a device
//! does (quaternion renormalised before rounding, positions clamped to ±9999.99 mm).

use super::{Cursor, Reply, ascii_text, finish_ascii, push_hex};
use crate::error::{Error, Result};

/// Width of a quaternion component field.
pub const Q_WIDTH: usize = 6;
/// Width of a position field.
pub const T_WIDTH: usize = 7;
/// Width of the error field.
pub const ERR_WIDTH: usize = 6;
/// Length of the seven pose fields (4 quaternion + 3 position).
pub const POSE_TEXT_LEN: usize = 4 * Q_WIDTH + 3 * T_WIDTH;
/// Length of a transform after the handle: pose, error, port status, frame.
pub const TRANSFORM_LEN: usize = POSE_TEXT_LEN + ERR_WIDTH + 16;
/// Largest position magnitude, mm.
pub const MAX_POSITION_MM: f64 = 9999.99;
/// Quaternion and error scale.
pub const Q_SCALE: f64 = 1e4;
/// Position scale.
pub const T_SCALE: f64 = 1e2;

/// What a TX reply says about one handle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TxData {
    /// A transform.
    Valid {
        /// Quaternion, scalar first, on the 10⁻⁴ grid.
        q: [f64; 4],
        /// Position, mm, on the 0.01 mm grid.
        t: [f64; 3],
        /// Indicator / RMS error, on the 10⁻⁴ grid.
        err: f64,
        /// Port status bits.
        port_status: u32,
        /// Frame number.
        frame: u32,
    },
    /// `MISSING` + port status + frame.
    Missing {
        /// Port status bits.
        port_status: u32,
        /// Frame number.
        frame: u32,
    },
    /// `DISABLED`.
    Disabled,
    /// `UNOCCUPIED`.
    Unoccupied,
}

/// One handle of a TX reply.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TxHandle {
    /// Port handle.
    pub handle: u8,
    /// Its data.
    pub data: TxData,
}

/// A TX reply.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TxReply {
    /// The handles, in reply order.
    pub handles: Vec<TxHandle>,
    /// System status bits.
    pub system_status: u16,
}

/// Write `value × scale`, rounded and clamped, as sign + digits filling `out` (width ≥ 2). A zero
/// keeps the sign of `value` (so `-00000` survives a round trip); NaN is written as `+0…0`.
pub fn write_fixed(out: &mut [u8], value: f64, scale: f64) {
    let Some((sign, digits)) = out.split_first_mut() else {
        return;
    };
    let max = 10f64.powi(i32::try_from(digits.len()).unwrap_or(0)) - 1.0;
    let r = (value * scale).round();
    let (neg, mag) = if r.is_nan() {
        (false, 0.0)
    } else {
        (r.is_sign_negative(), r.abs().min(max))
    };
    *sign = if neg { b'-' } else { b'+' };
    // mag is an integer in [0, 10^width - 1] and width ≤ 15 here, so it converts exactly.
    let mut m = mag as u64;
    for d in digits.iter_mut().rev() {
        *d = b'0' + (m % 10) as u8;
        m /= 10;
    }
}

/// Parse sign + digits as written by [`write_fixed`], divided by `scale`.
pub fn parse_fixed(field: &[u8], scale: f64) -> Option<f64> {
    let (&sign, digits) = field.split_first()?;
    let s = match sign {
        b'+' => 1.0,
        b'-' => -1.0,
        _ => return None,
    };
    if digits.is_empty() || digits.len() > 15 {
        return None;
    }
    let mut v: u64 = 0;
    for &d in digits {
        if !d.is_ascii_digit() {
            return None;
        }
        v = v * 10 + u64::from(d - b'0');
    }
    // v < 10^15 converts exactly.
    Some(s * (v as f64) / scale)
}

/// Map a pose onto the TX grid as a device would: renormalise the quaternion (when its norm is finite
/// and non-zero), clamp positions to ±[`MAX_POSITION_MM`], round; zeros are positive.
pub fn quantize_pose(q: [f64; 4], t: [f64; 3]) -> ([f64; 4], [f64; 3]) {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let q = if norm.is_finite() && norm > 0.0 {
        q.map(|v| v / norm)
    } else {
        q
    };
    let grid = |v: f64, scale: f64, max: f64| {
        let v = if v.is_nan() { 0.0 } else { v.clamp(-max, max) };
        (v * scale).round() / scale + 0.0
    };
    (
        q.map(|v| grid(v, Q_SCALE, 9.9999)),
        t.map(|v| grid(v, T_SCALE, MAX_POSITION_MM)),
    )
}

/// Write the seven pose fields of a transform (quaternion, then position) after [`quantize_pose`].
pub fn write_pose_text(out: &mut [u8; POSE_TEXT_LEN], q: [f64; 4], t: [f64; 3]) {
    let (q, t) = quantize_pose(q, t);
    let (qs, ts) = out.split_at_mut(4 * Q_WIDTH);
    for (chunk, v) in qs.chunks_exact_mut(Q_WIDTH).zip(q) {
        write_fixed(chunk, v, Q_SCALE);
    }
    for (chunk, v) in ts.chunks_exact_mut(T_WIDTH).zip(t) {
        write_fixed(chunk, v, T_SCALE);
    }
}

/// Parse the seven pose fields of a transform.
pub fn parse_pose_text(text: &[u8; POSE_TEXT_LEN]) -> Option<([f64; 4], [f64; 3])> {
    let (qs, ts) = text.split_at(4 * Q_WIDTH);
    let mut q = [0.0; 4];
    for (v, chunk) in q.iter_mut().zip(qs.chunks_exact(Q_WIDTH)) {
        *v = parse_fixed(chunk, Q_SCALE)?;
    }
    let mut t = [0.0; 3];
    for (v, chunk) in t.iter_mut().zip(ts.chunks_exact(T_WIDTH)) {
        *v = parse_fixed(chunk, T_SCALE)?;
    }
    Some((q, t))
}

impl Reply for TxReply {
    fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        let n = u8::try_from(self.handles.len())
            .map_err(|_| Error::TooManyHandles(self.handles.len()))?;
        let start = out.len();
        push_hex(out, u32::from(n), 2);
        for h in &self.handles {
            push_hex(out, u32::from(h.handle), 2);
            match h.data {
                TxData::Valid {
                    q,
                    t,
                    err,
                    port_status,
                    frame,
                } => {
                    let mut f = [0u8; TRANSFORM_LEN - 16];
                    let (qs, rest) = f.split_at_mut(4 * Q_WIDTH);
                    let (ts, es) = rest.split_at_mut(3 * T_WIDTH);
                    for (chunk, v) in qs.chunks_exact_mut(Q_WIDTH).zip(q) {
                        write_fixed(chunk, v, Q_SCALE);
                    }
                    for (chunk, v) in ts.chunks_exact_mut(T_WIDTH).zip(t) {
                        write_fixed(chunk, v, T_SCALE);
                    }
                    write_fixed(es, err, Q_SCALE);
                    out.extend_from_slice(&f);
                    push_hex(out, port_status, 8);
                    push_hex(out, frame, 8);
                }
                TxData::Missing { port_status, frame } => {
                    out.extend_from_slice(b"MISSING");
                    push_hex(out, port_status, 8);
                    push_hex(out, frame, 8);
                }
                TxData::Disabled => out.extend_from_slice(b"DISABLED"),
                TxData::Unoccupied => out.extend_from_slice(b"UNOCCUPIED"),
            }
            out.push(b'\n');
        }
        push_hex(out, u32::from(self.system_status), 4);
        finish_ascii(out, start);
        Ok(())
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        let mut handles = Vec::new();
        let system_status = visit_with(bytes, false, |h| handles.push(h))?;
        Ok(TxReply {
            handles,
            system_status,
        })
    }
}

/// A complete TX reply (text, CRC, optional CR) checked and decoded without allocating: `each` sees
/// every handle in order; returns the system status. The one TX decoder: [`TxReply::decode`] is
/// built on it. On an error `each` may already have seen the handles before it.
///
/// Unlike [`TxReply::decode`] (which must re-encode byte for byte), it accepts what devices and
/// clients are known to put after `DISABLED` and `UNOCCUPIED` (ndicapi reads a port status and a
/// frame there, SAW skips 8 characters): any printable characters up to the handle's LF.
pub fn visit<F: FnMut(TxHandle)>(bytes: &[u8], each: F) -> Result<u16> {
    visit_with(bytes, true, each)
}

/// After `DISABLED` / `UNOCCUPIED`: with `lenient`, skip printable characters up to the LF.
fn skip_to_lf(c: &mut Cursor<'_>, lenient: bool) {
    if lenient {
        let n = c
            .remaining()
            .iter()
            .take_while(|b| **b != b'\n' && b.is_ascii_graphic())
            .count();
        let _ = c.take(n);
    }
}

fn visit_with<F: FnMut(TxHandle)>(bytes: &[u8], lenient: bool, mut each: F) -> Result<u16> {
    let mut c = Cursor::new(ascii_text(bytes)?);
    let n = c.hex(2)?;
    for _ in 0..n {
        // Two hex digits fit a u8.
        let handle = c.hex(2)? as u8;
        let data = if c.eat(b"MISSING") {
            TxData::Missing {
                port_status: c.hex(8)?,
                frame: c.hex(8)?,
            }
        } else if c.eat(b"DISABLED") {
            skip_to_lf(&mut c, lenient);
            TxData::Disabled
        } else if c.eat(b"UNOCCUPIED") {
            skip_to_lf(&mut c, lenient);
            TxData::Unoccupied
        } else {
            let mut q = [0.0; 4];
            let mut t = [0.0; 3];
            for v in &mut q {
                *v = fixed(&mut c, Q_WIDTH, Q_SCALE)?;
            }
            for v in &mut t {
                *v = fixed(&mut c, T_WIDTH, T_SCALE)?;
            }
            let err = fixed(&mut c, ERR_WIDTH, Q_SCALE)?;
            TxData::Valid {
                q,
                t,
                err,
                port_status: c.hex(8)?,
                frame: c.hex(8)?,
            }
        };
        if !c.eat(b"\n") {
            return Err(Error::BadText { offset: c.pos() });
        }
        each(TxHandle { handle, data });
    }
    // Four hex digits fit a u16.
    let system_status = c.hex(4)? as u16;
    c.end()?;
    Ok(system_status)
}

fn fixed(c: &mut Cursor<'_>, width: usize, scale: f64) -> Result<f64> {
    let at = c.pos();
    parse_fixed(c.take(width)?, scale).ok_or(Error::BadDecimal { offset: at })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Accepted by ndicapi (ndi-protocol.md §4.2).
    pub(crate) const OBSERVED: &[u8] = b"020A+10000+00000+00000+00000+001050-002025-015000+012300000003100001235\n0BMISSING0000003100001235\n0000B74E\r";

    #[test]
    fn observed_reply() {
        let r = TxReply::decode(OBSERVED).unwrap();
        assert_eq!(r.handles.len(), 2);
        assert_eq!(
            r.handles[0],
            TxHandle {
                handle: 0x0A,
                data: TxData::Valid {
                    q: [1.0, 0.0, 0.0, 0.0],
                    t: [10.5, -20.25, -150.0],
                    err: 0.123,
                    port_status: 0x31,
                    frame: 0x1235
                }
            }
        );
        assert_eq!(
            r.handles[1].data,
            TxData::Missing {
                port_status: 0x31,
                frame: 0x1235
            }
        );
        assert_eq!(r.system_status, 0);
        assert_eq!(r.to_bytes().unwrap(), OBSERVED);
    }

    #[test]
    fn wrong_crc_is_reported_with_both_values() {
        // (GUIDE4's own TX example carries a wrong CRC, ndi-protocol.md §1.2, so it is not a vector.)
        let mut bad = OBSERVED.to_vec();
        let n = bad.len();
        bad[n - 2] = b'F';
        assert_eq!(
            TxReply::decode(&bad),
            Err(Error::BadCrc {
                expected: 0xB74F,
                computed: 0xB74E
            })
        );
    }

    #[test]
    fn rounding_and_clamping() {
        let mut f = [0u8; 7];
        write_fixed(&mut f, 12345.678, T_SCALE);
        assert_eq!(&f, b"+999999");
        write_fixed(&mut f, -0.004, T_SCALE);
        assert_eq!(&f, b"-000000");
        write_fixed(&mut f, f64::NAN, T_SCALE);
        assert_eq!(&f, b"+000000");
        write_fixed(&mut f, -20.255, T_SCALE);
        assert!(
            &f == b"-002025" || &f == b"-002026",
            "{:?}",
            std::str::from_utf8(&f)
        );
        let (q, t) = quantize_pose([2.0, 0.0, 0.0, 0.0], [10000.0, -0.001, 1.234567]);
        assert_eq!(q, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(t, [9999.99, 0.0, 1.23]);
        assert!(t[1].is_sign_positive());
        let mut p = [0u8; POSE_TEXT_LEN];
        write_pose_text(&mut p, [0.0, 0.0, 0.0, -3.0], [-10000.0, 0.0, 5.5]);
        assert_eq!(&p, b"+00000+00000+00000-10000-999999+000000+000550");
        assert_eq!(
            parse_pose_text(&p),
            Some(([0.0, 0.0, 0.0, -1.0], [-9999.99, 0.0, 5.5]))
        );
        assert_eq!(parse_fixed(b"1000000", T_SCALE), None);
        assert_eq!(parse_fixed(b"+00a000", T_SCALE), None);
    }

    #[test]
    fn malformed() {
        let text = b"010A+10000\n0000";
        let bytes = [
            &text[..],
            format!("{:04X}\r", crate::crc16(text)).as_bytes(),
        ]
        .concat();
        assert!(matches!(
            TxReply::decode(&bytes),
            Err(Error::Truncated { .. }) | Err(Error::BadDecimal { .. })
        ));
        let text = b"010ADISABLED0000";
        let bytes = [
            &text[..],
            format!("{:04X}\r", crate::crc16(text)).as_bytes(),
        ]
        .concat();
        assert_eq!(TxReply::decode(&bytes), Err(Error::BadText { offset: 12 }));
    }

    #[test]
    fn visit_reads_what_follows_disabled_and_unoccupied_up_to_lf() {
        let text =
            b"030ADISABLED000000310000007B\n0BUNOCCUPIED00000000\n0CMISSING0000003100001235\n0000";
        let bytes = [
            &text[..],
            format!("{:04X}\r", crate::crc16(text)).as_bytes(),
        ]
        .concat();
        let mut seen = Vec::new();
        assert_eq!(visit(&bytes, |h| seen.push(h.data)), Ok(0));
        assert_eq!(seen.len(), 3);
        assert_eq!(seen[0], TxData::Disabled);
        assert_eq!(seen[1], TxData::Unoccupied);
        // The strict decoder (it must re-encode byte for byte) still refuses it.
        assert!(TxReply::decode(&bytes).is_err());
    }

    fn grid(max: i64, scale: f64) -> impl Strategy<Value = f64> {
        (-max..=max).prop_map(move |i| i as f64 / scale)
    }

    fn tx_data() -> impl Strategy<Value = TxData> {
        prop_oneof![
            (
                proptest::array::uniform4(grid(99_999, Q_SCALE)),
                proptest::array::uniform3(grid(999_999, T_SCALE)),
                grid(99_999, Q_SCALE),
                any::<u32>(),
                any::<u32>()
            )
                .prop_map(|(q, t, err, port_status, frame)| TxData::Valid {
                    q,
                    t,
                    err,
                    port_status,
                    frame
                }),
            (any::<u32>(), any::<u32>())
                .prop_map(|(port_status, frame)| TxData::Missing { port_status, frame }),
            Just(TxData::Disabled),
            Just(TxData::Unoccupied),
        ]
    }

    pub(crate) fn tx_reply() -> impl Strategy<Value = TxReply> {
        (
            proptest::collection::vec((any::<u8>(), tx_data()), 0..6),
            any::<u16>(),
        )
            .prop_map(|(h, system_status)| TxReply {
                handles: h
                    .into_iter()
                    .map(|(handle, data)| TxHandle { handle, data })
                    .collect(),
                system_status,
            })
    }

    proptest! {
        #[test]
        fn round_trip(r in tx_reply()) {
            let bytes = r.to_bytes().unwrap();
            let back = TxReply::decode(&bytes).unwrap();
            prop_assert_eq!(&back, &r);
            prop_assert_eq!(back.to_bytes().unwrap(), bytes);
        }

        #[test]
        fn quantize_is_idempotent_and_close(
            q in proptest::array::uniform4(-1.0f64..1.0),
            t in proptest::array::uniform3(-12000.0f64..12000.0),
        ) {
            let (q1, t1) = quantize_pose(q, t);
            let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            prop_assume!(norm > 1e-3);
            for (a, b) in q1.iter().zip(q) {
                prop_assert!((a - b / norm).abs() <= 0.5e-4 + 1e-12);
            }
            for (a, b) in t1.iter().zip(t) {
                prop_assert!((a - b.clamp(-MAX_POSITION_MM, MAX_POSITION_MM)).abs() <= 0.005 + 1e-9);
            }
            let mut p = [0u8; POSE_TEXT_LEN];
            write_pose_text(&mut p, q, t);
            let (q2, t2) = parse_pose_text(&p).unwrap();
            prop_assert_eq!((q2, t2), (q1, t1));
        }

        #[test]
        fn decode_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..160)) {
            let _ = TxReply::decode(&bytes);
        }
    }
}
