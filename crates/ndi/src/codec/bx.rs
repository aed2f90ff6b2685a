//! `BX` binary replies (ndi-protocol.md §1.3, §4.1), reply options 0x0001 and 0x0801.
//!
//! ```text
//! C4 A5 | u16 body length N | u16 header CRC | body (N bytes) | u16 body CRC      (all little-endian)
//! body: u8 handle count, per handle: u8 handle, u8 status (01 valid, 02 missing, 04 disabled),
//!       valid: 7 × f32 pose (q0 qx qy qz tx ty tz) + f32 RMS, then (valid and missing) u32 port status,
//!       u32 frame; finally u16 system status.
//! ```

use super::Reply;
use crate::crc::crc16;
use crate::error::{Error, Result};

/// First two bytes of a binary reply on the wire.
pub const START: [u8; 2] = [0xC4, 0xA5];
/// Header length (start, length, header CRC).
pub const HEADER_LEN: usize = 6;
/// Handle status: valid transform.
pub const STATUS_VALID: u8 = 0x01;
/// Handle status: missing.
pub const STATUS_MISSING: u8 = 0x02;
/// Handle status: disabled.
pub const STATUS_DISABLED: u8 = 0x04;
/// Bytes after handle and status for a valid handle (8 floats, port status, frame).
pub const VALID_DATA_LEN: usize = 40;
/// Bytes after handle and status for a missing handle (port status, frame).
pub const MISSING_DATA_LEN: usize = 8;

/// What a BX reply says about one handle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HandleData {
    /// Status 0x01: a transform.
    Valid {
        /// Unit quaternion, scalar first.
        q: [f32; 4],
        /// Position in mm.
        t: [f32; 3],
        /// Indicator / RMS error (0 for 5DOF).
        rms: f32,
        /// Port status bits (0x40 out of volume, 0x80 partially out).
        port_status: u32,
        /// Frame number.
        frame: u32,
    },
    /// Status 0x02: no transform.
    Missing {
        /// Port status bits.
        port_status: u32,
        /// Frame number.
        frame: u32,
    },
    /// Status 0x04: nothing more.
    Disabled,
}

/// One handle of a BX reply.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BxHandle {
    /// Port handle.
    pub handle: u8,
    /// Its data.
    pub data: HandleData,
}

/// A BX reply.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BxReply {
    /// The handles, in reply order.
    pub handles: Vec<BxHandle>,
    /// System status bits.
    pub system_status: u16,
}

impl HandleData {
    /// The status byte.
    pub fn status(&self) -> u8 {
        match self {
            HandleData::Valid { .. } => STATUS_VALID,
            HandleData::Missing { .. } => STATUS_MISSING,
            HandleData::Disabled => STATUS_DISABLED,
        }
    }

    fn wire_len(&self) -> usize {
        2 + match self {
            HandleData::Valid { .. } => VALID_DATA_LEN,
            HandleData::Missing { .. } => MISSING_DATA_LEN,
            HandleData::Disabled => 0,
        }
    }
}

impl BxReply {
    /// The body length N.
    pub fn body_len(&self) -> usize {
        1 + self
            .handles
            .iter()
            .map(|h| h.data.wire_len())
            .sum::<usize>()
            + 2
    }

    /// Append the body only (no header, no CRC).
    pub fn encode_body(&self, out: &mut Vec<u8>) -> Result<()> {
        let n = u8::try_from(self.handles.len())
            .map_err(|_| Error::TooManyHandles(self.handles.len()))?;
        out.push(n);
        for h in &self.handles {
            out.push(h.handle);
            out.push(h.data.status());
            match h.data {
                HandleData::Valid {
                    q,
                    t,
                    rms,
                    port_status,
                    frame,
                } => {
                    for v in q.iter().chain(&t).chain([&rms]) {
                        out.extend_from_slice(&v.to_le_bytes());
                    }
                    out.extend_from_slice(&port_status.to_le_bytes());
                    out.extend_from_slice(&frame.to_le_bytes());
                }
                HandleData::Missing { port_status, frame } => {
                    out.extend_from_slice(&port_status.to_le_bytes());
                    out.extend_from_slice(&frame.to_le_bytes());
                }
                HandleData::Disabled => {}
            }
        }
        out.extend_from_slice(&self.system_status.to_le_bytes());
        Ok(())
    }

    /// Decode a body (no header, no CRC) that must be exactly consumed.
    pub fn decode_body(body: &[u8]) -> Result<Self> {
        let mut handles = Vec::new();
        let system_status = visit_body(body, |h| handles.push(h))?;
        Ok(BxReply {
            handles,
            system_status,
        })
    }
}

/// The one BX body decoder, without allocating: calls `each` with every handle in reply order and
/// returns the system status. The body (no header, no CRC) must be exactly consumed; on an error
/// `each` may already have seen the handles before it. [`BxReply::decode_body`] and
/// [`visit`] are built on it.
pub fn visit_body<F: FnMut(BxHandle)>(body: &[u8], mut each: F) -> Result<u16> {
    let mut r = Le { b: body, pos: 0 };
    let n = r.u8()?;
    for _ in 0..n {
        let handle = r.u8()?;
        let data = match r.u8()? {
            STATUS_VALID => {
                let mut f = [0f32; 8];
                for v in &mut f {
                    *v = f32::from_le_bytes(r.array()?);
                }
                let port_status = r.u32()?;
                let frame = r.u32()?;
                HandleData::Valid {
                    q: [f[0], f[1], f[2], f[3]],
                    t: [f[4], f[5], f[6]],
                    rms: f[7],
                    port_status,
                    frame,
                }
            }
            STATUS_MISSING => HandleData::Missing {
                port_status: r.u32()?,
                frame: r.u32()?,
            },
            STATUS_DISABLED => HandleData::Disabled,
            other => return Err(Error::UnknownStatus(other)),
        };
        each(BxHandle { handle, data });
    }
    let system_status = u16::from_le_bytes(r.array()?);
    if r.pos != body.len() {
        return Err(Error::BadLength {
            declared: body.len(),
            actual: r.pos,
        });
    }
    Ok(system_status)
}

/// A complete BX reply (header, body, CRC) checked and decoded without allocating: `each` sees every
/// handle in order (see [`visit_body`]); returns the system status. [`BxReply::decode`] is built on it.
pub fn visit<F: FnMut(BxHandle)>(bytes: &[u8], each: F) -> Result<u16> {
    visit_body(checked_body(bytes)?, each)
}

/// The body of a complete BX reply after checking its start, header CRC, length and body CRC.
fn checked_body(bytes: &[u8]) -> Result<&[u8]> {
    let h = bytes.get(..HEADER_LEN).ok_or(Error::Truncated {
        need: HEADER_LEN,
        have: bytes.len(),
    })?;
    if h[..2] != START {
        return Err(Error::BadStart(u16::from_le_bytes([h[0], h[1]])));
    }
    let expected = u16::from_le_bytes([h[4], h[5]]);
    let computed = crc16(&h[..4]);
    if expected != computed {
        return Err(Error::BadHeaderCrc { expected, computed });
    }
    let n = usize::from(u16::from_le_bytes([h[2], h[3]]));
    let total = n + HEADER_LEN + 2;
    if bytes.len() < total {
        return Err(Error::Truncated {
            need: total,
            have: bytes.len(),
        });
    }
    if bytes.len() > total {
        return Err(Error::BadLength {
            declared: total,
            actual: bytes.len(),
        });
    }
    let body = &bytes[HEADER_LEN..HEADER_LEN + n];
    let expected = u16::from_le_bytes([bytes[total - 2], bytes[total - 1]]);
    let computed = crc16(body);
    if expected != computed {
        return Err(Error::BadCrc { expected, computed });
    }
    Ok(body)
}

struct Le<'a> {
    b: &'a [u8],
    pos: usize,
}

impl Le<'_> {
    fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
        let s = self.b.get(self.pos..self.pos + N).ok_or(Error::BadLength {
            declared: self.b.len(),
            actual: self.pos + N,
        })?;
        self.pos += N;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.array::<1>()?[0])
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array()?))
    }
}

/// Build a binary header for a body of `n` bytes.
pub fn header(n: u16) -> [u8; HEADER_LEN] {
    let len = n.to_le_bytes();
    let first = [START[0], START[1], len[0], len[1]];
    let crc = crc16(&first).to_le_bytes();
    [first[0], first[1], first[2], first[3], crc[0], crc[1]]
}

impl Reply for BxReply {
    fn encode(&self, out: &mut Vec<u8>) -> Result<()> {
        let n = self.body_len();
        let n16 = u16::try_from(n).map_err(|_| Error::BadLength {
            declared: usize::from(u16::MAX),
            actual: n,
        })?;
        if self.handles.len() > 255 {
            return Err(Error::TooManyHandles(self.handles.len()));
        }
        out.extend_from_slice(&header(n16));
        let start = out.len();
        self.encode_body(out)?;
        let crc = crc16(&out[start..]);
        out.extend_from_slice(&crc.to_le_bytes());
        Ok(())
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        BxReply::decode_body(checked_body(bytes)?)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A reply shaped like the GUIDE4 p.15 example (two valid handles 0x01 and 0x02, q0 bits
    /// 0x3F3AF3CA = 0.7303, port status 0x31, frames 716 and 717): body length 0x57 = 87, so the
    /// header is the guide's `C4 A5 57 00 13 23`. The guide's remaining float values were not
    /// available here, so the other floats are made up and the body CRC is not the guide's 59C9.
    pub(crate) fn guide_example() -> BxReply {
        let q0 = f32::from_bits(0x3F3A_F3CA);
        let valid = |frame, t: [f32; 3]| HandleData::Valid {
            q: [q0, 0.0, 0.683_13, 0.0],
            t,
            rms: 0.0,
            port_status: 0x31,
            frame,
        };
        BxReply {
            handles: vec![
                // 13.0 = 0x41500000; the 0x0D byte appears in other floats below.
                BxHandle {
                    handle: 0x01,
                    data: valid(716, [f32::from_bits(0x4150_000D), -12.5, -150.25]),
                },
                BxHandle {
                    handle: 0x02,
                    data: valid(717, [101.0, 0.0, f32::from_bits(0x0D0D_0D0D)]),
                },
            ],
            system_status: 0,
        }
    }

    pub(crate) fn guide_example_bytes() -> Vec<u8> {
        guide_example().to_bytes().unwrap()
    }

    #[test]
    fn guide_example_header_and_layout() {
        let r = guide_example();
        assert!((f64::from(f32::from_bits(0x3F3A_F3CA)) - 0.7303).abs() < 1e-4);
        let b = r.to_bytes().unwrap();
        assert_eq!(r.body_len(), 87);
        assert_eq!(b.len(), 95);
        assert_eq!(&b[..6], &[0xC4, 0xA5, 0x57, 0x00, 0x13, 0x23]);
        // Body starts 02 01 01 then q0 in little-endian (the guide prints 3F3AF3CA, MSB first).
        assert_eq!(&b[6..13], &[0x02, 0x01, 0x01, 0xCA, 0xF3, 0x3A, 0x3F]);
        assert!(b[6..93].contains(&0x0D));
        assert_eq!(BxReply::decode(&b).unwrap(), r);
        // The residue property lets one CRC run over header, header CRC and body (as ndicapi does).
        assert_eq!(crc16(&b[..6]), 0);
        assert_eq!(crc16(&b[..93]), crc16(&b[6..93]));
    }

    #[test]
    fn decode_errors_carry_data() {
        let b = guide_example_bytes();
        assert_eq!(
            BxReply::decode(&b[..4]),
            Err(Error::Truncated { need: 6, have: 4 })
        );
        assert_eq!(
            BxReply::decode(&b[..50]),
            Err(Error::Truncated { need: 95, have: 50 })
        );
        let mut long = b.clone();
        long.push(0);
        assert_eq!(
            BxReply::decode(&long),
            Err(Error::BadLength {
                declared: 95,
                actual: 96
            })
        );
        let mut bad = b.clone();
        bad[0] = 0xC8;
        assert_eq!(BxReply::decode(&bad), Err(Error::BadStart(0xA5C8)));
        let mut bad = b.clone();
        bad[5] ^= 0x40;
        assert_eq!(
            BxReply::decode(&bad),
            Err(Error::BadHeaderCrc {
                expected: 0x6313,
                computed: 0x2313
            })
        );
        let mut bad = b.clone();
        bad[20] ^= 1;
        assert!(matches!(BxReply::decode(&bad), Err(Error::BadCrc { .. })));
        // A status of 0x03 in a body with a right CRC.
        let mut body = vec![1, 0x0A, 0x03, 0, 0];
        let mut wire = header(body.len() as u16).to_vec();
        wire.append(&mut body);
        let crc = crc16(&wire[6..]);
        wire.extend_from_slice(&crc.to_le_bytes());
        assert_eq!(BxReply::decode(&wire), Err(Error::UnknownStatus(0x03)));
    }

    #[test]
    fn missing_disabled_and_empty() {
        let r = BxReply {
            handles: vec![
                BxHandle {
                    handle: 0x0A,
                    data: HandleData::Missing {
                        port_status: 0x71,
                        frame: 9,
                    },
                },
                BxHandle {
                    handle: 0x0B,
                    data: HandleData::Disabled,
                },
            ],
            system_status: 0x0080,
        };
        let b = r.to_bytes().unwrap();
        assert_eq!(b.len(), 8 + 1 + 10 + 2 + 2);
        assert_eq!(BxReply::decode(&b).unwrap(), r);
        let empty = BxReply::default().to_bytes().unwrap();
        assert_eq!(empty.len(), 11);
        assert_eq!(BxReply::decode(&empty).unwrap(), BxReply::default());
    }

    fn handle_data() -> impl Strategy<Value = HandleData> {
        // Arbitrary bit patterns: NaNs, infinities and 0x0D bytes included.
        let f = any::<u32>().prop_map(f32::from_bits);
        prop_oneof![
            (
                proptest::array::uniform4(f.clone()),
                proptest::array::uniform3(f.clone()),
                f,
                any::<u32>(),
                any::<u32>()
            )
                .prop_map(|(q, t, rms, port_status, frame)| HandleData::Valid {
                    q,
                    t,
                    rms,
                    port_status,
                    frame
                }),
            (any::<u32>(), any::<u32>())
                .prop_map(|(port_status, frame)| HandleData::Missing { port_status, frame }),
            Just(HandleData::Disabled),
        ]
    }

    pub(crate) fn bx_reply() -> impl Strategy<Value = BxReply> {
        (
            proptest::collection::vec((any::<u8>(), handle_data()), 0..8),
            any::<u16>(),
        )
            .prop_map(|(h, system_status)| BxReply {
                handles: h
                    .into_iter()
                    .map(|(handle, data)| BxHandle { handle, data })
                    .collect(),
                system_status,
            })
    }

    proptest! {
        #[test]
        fn round_trip(r in bx_reply()) {
            let bytes = r.to_bytes().unwrap();
            let back = BxReply::decode(&bytes).unwrap();
            prop_assert_eq!(back.to_bytes().unwrap(), bytes);
        }

        #[test]
        fn decode_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..120)) {
            let _ = BxReply::decode(&bytes);
            let _ = BxReply::decode_body(&bytes);
        }
    }
}
